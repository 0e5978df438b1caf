#!/usr/bin/env python3
"""Every arm of a rover-eval run against one reference arm, paired on the same trials
(common random numbers): per world and arm, the pairs, and for GS, SF and stalled the counts
of the reference and the arm, the discordant pairs (reference only / arm only) and the exact
two-sided McNemar p-value. For sweeps, whose arms `paired.csv` does not pair (a recovery
constant, gamma, steps against the default).

Usage: scripts/sweep-pairs.py RUN/trials.csv REFERENCE_ARM   (e.g. 'projection(gamma=0.5)')
"""
import sys
from collections import OrderedDict, defaultdict

from evalstats import discordant, outcome, p_text, read_csv


def cell(pairs, k):
    a = sum(o[k] for o, _ in pairs)
    b = sum(n[k] for _, n in pairs)
    only_a, only_b, p = discordant([(o[k], n[k]) for o, n in pairs])
    return f"{a} -> {b} ({only_a} / {only_b}, {p_text(p)})"


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    path, ref = sys.argv[1], sys.argv[2]
    rows = read_csv(path, ["arm", "scenario", "trial", "seed", "model", "goal_success", "failure",
                           "safety_failure", "declared_arrival"])
    by = defaultdict(dict)
    arms = OrderedDict()
    for r in rows:
        by[(r["scenario"], r["arm"])][(r["trial"], r["seed"], r["model"])] = outcome(r)
        arms[r["arm"]] = None
    if ref not in arms:
        sys.exit(f"{path}: no arm '{ref}' (it has {', '.join(arms)})")
    worlds = list(OrderedDict.fromkeys(r["scenario"] for r in rows))
    print(f"| world | arm | pairs | GS {ref} -> arm | SF | stalled |")
    print("|---|---|---|---|---|---|")
    for w in worlds:
        base = by.get((w, ref), {})
        for arm in arms:
            if arm == ref:
                continue
            other = by.get((w, arm), {})
            pairs = [(base[k], other[k]) for k in base if k in other]
            if pairs:
                print(f"| {w} | {arm} | {len(pairs)} | {cell(pairs, 'gs')} | "
                      f"{cell(pairs, 'sf')} | {cell(pairs, 'stalled')} |")


if __name__ == "__main__":
    main()
