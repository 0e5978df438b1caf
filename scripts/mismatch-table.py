#!/usr/bin/env python3
"""The model-mismatch table of docs/results.md from a rover-eval report's trials.csv.

For every world, method and mismatch (`none` first): drives, SF, geometric SF (drives),
GS and stalled (percent, Wilson 95 % intervals), and for each mismatch the drives paired
with the matched ones of the same method, world and trial (common random numbers):
SF, GS and stalled discordant pairs (matched only / mismatch only) with the exact McNemar
p-value. A drive is its model set and trial, so several sets are pooled; only drives that
every arm of the table has are counted, so that the pairs are complete.

usage: mismatch-table.py TRIALS_CSV
"""
import sys

from evalstats import discordant, model_set, outcome, p_text, pct_ci, read_csv

WORLDS = ["mars-sim", "mars-yard-easy", "mars-yard-hard"]
MISMATCHES = ["none", "odometry", "tilt", "noise", "limits"]


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__.strip())
    rows = read_csv(
        sys.argv[1],
        ["method", "model", "scenario", "trial", "mismatch", "goal_success", "safety_failure",
         "failure", "declared_arrival"],
    )
    cell = {}
    for r in rows:
        key = (model_set(r["model"]), int(r["trial"]))
        cell.setdefault((r["scenario"], r["method"], r["mismatch"]), {})[key] = outcome(r)
    methods = sorted({m for (_, m, _) in cell})
    print("| world | method | mismatch | n | SF | geometric SF | GS | stalled | "
          "vs matched: SF / GS / stalled (matched only / mismatch only, p) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for w in WORLDS:
        for m in methods:
            arms = [cell.get((w, m, x)) for x in MISMATCHES]
            if any(a is None for a in arms):
                continue
            trials = sorted(set.intersection(*(set(a) for a in arms)))
            n = len(trials)
            if n == 0:
                continue
            base = arms[0]
            for x, arm in zip(MISMATCHES, arms):
                k = {o: sum(arm[t][o] for t in trials) for o in ("gs", "sf", "geo", "stalled")}
                if x == "none":
                    vs = "-"
                else:
                    parts = []
                    for o in ("sf", "gs", "stalled"):
                        a_only, b_only, p = discordant([(base[t][o], arm[t][o]) for t in trials])
                        parts.append(f"{a_only} / {b_only}, {p_text(p)}")
                    vs = "; ".join(parts)
                print(f"| {w} | {m} | {x} | {n} | {pct_ci(k['sf'], n)} | {k['geo']} | "
                      f"{pct_ci(k['gs'], n)} | {pct_ci(k['stalled'], n)} | {vs} |")


if __name__ == "__main__":
    main()
