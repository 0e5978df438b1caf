#!/usr/bin/env python3
"""The same drives on two machines: the table of docs/results.md ("The drives depend on the
processor") from two rover-eval reports' trials.csv.

Pairs every drive of B with the drive of A of the same method, model, rule, mismatch, world,
trial and seed (the same arm of the same trial: the same seed and so the same random numbers),
and prints per world and method: the pairs, SF, GS and stalled on A and on B (percent of the
pairs, Wilson 95 % intervals; geometric SF in drives), how many pairs ended in the same outcome (GS, SF, false
arrival or stalled), and the discordant pairs of SF, GS and stalled (A only / B only) with the
exact McNemar p-value. Drives of A without a partner in B are left out.

usage: machine-table.py A_TRIALS_CSV B_TRIALS_CSV
"""
import sys

from evalstats import discordant, outcome, p_text, pct_ci, read_csv

WORLDS = ["mars-sim", "mars-yard-easy", "mars-yard-hard"]
KEY = ["method", "model", "rule", "mismatch", "scenario", "trial", "seed"]
COLUMNS = KEY + ["goal_success", "safety_failure", "failure", "declared_arrival"]


def kind(o):
    for k in ("gs", "sf", "false_arrival", "stalled"):
        if o[k]:
            return k
    return "other"


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__.strip())
    a = {tuple(r[k] for k in KEY): outcome(r) for r in read_csv(sys.argv[1], COLUMNS)}
    pairs = {}
    for r in read_csv(sys.argv[2], COLUMNS):
        k = tuple(r[c] for c in KEY)
        if k in a:
            pairs.setdefault((r["scenario"], r["method"]), []).append((a[k], outcome(r)))
    if not pairs:
        sys.exit(f"machine-table: no drive of {sys.argv[2]} has a partner in {sys.argv[1]}")
    methods = sorted({m for (_, m) in pairs})
    print("| world | method | pairs | SF, A / B | geometric SF, A / B | GS, A / B | stalled, A / B | "
          "same outcome | SF / GS / stalled (A only / B only, p) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for w in WORLDS:
        for m in methods:
            ps = pairs.get((w, m))
            if not ps:
                continue
            n = len(ps)
            cols = []
            for o in ("sf", "gs", "stalled"):
                ka = sum(x[o] for x, _ in ps)
                kb = sum(y[o] for _, y in ps)
                cols.append(f"{pct_ci(ka, n)} / {pct_ci(kb, n)}")
                if o == "sf":
                    ga = sum(x["geo"] for x, _ in ps)
                    gb = sum(y["geo"] for _, y in ps)
                    cols.append(f"{ga} / {gb}")
            same = sum(kind(x) == kind(y) for x, y in ps)
            tests = []
            for o in ("sf", "gs", "stalled"):
                a_only, b_only, p = discordant([(x[o], y[o]) for x, y in ps])
                tests.append(f"{a_only} / {b_only}, {p_text(p)}")
            print(f"| {w} | {m} | {n} | {' | '.join(cols)} | {same} | {'; '.join(tests)} |")


if __name__ == "__main__":
    main()
