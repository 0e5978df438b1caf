#!/usr/bin/env python3
"""Safety failures by cause from a rover-eval trials.csv, as a markdown table.

Usage: scripts/sf-by-cause.py logs/eval/trials.csv

Splits each cell's failures into the sand trap (`severe-hazard (rough)`: a hazard whose
danger is its ground-truth severity, with at most 5 cm of relief, so a geometric risk
map cannot see it) and every other cause (falls, rock strikes, slopes, craters, leaving
the world: hazards with a geometric signature).
"""
import sys
from collections import OrderedDict

from evalstats import read_csv


def main(path):
    cells = OrderedDict()
    for r in read_csv(path, ["arm", "scenario", "safety_failure", "failure"]):
        key = (r["arm"], r["scenario"])
        c = cells.setdefault(key, {"n": 0, "trap": 0, "geometric": 0})
        c["n"] += 1
        if r["safety_failure"] in ("1", "true"):
            if r["failure"] == "severe-hazard (rough)":
                c["trap"] += 1
            else:
                c["geometric"] += 1
    print("| arm | scenario | trials | SF, geometric hazards | SF, sand trap |")
    print("|---|---|---|---|---|")
    for (arm, scenario), c in cells.items():
        n = c["n"]
        print(
            f"| {arm} | {scenario} | {n} | {c['geometric']} ({100 * c['geometric'] / n:.0f} %)"
            f" | {c['trap']} ({100 * c['trap'] / n:.0f} %) |"
        )


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: scripts/sf-by-cause.py TRIALS_CSV")
    try:
        main(sys.argv[1])
    except (OSError, KeyError) as e:
        sys.exit(f"sf-by-cause: {sys.argv[1]}: {e}")
