#!/usr/bin/env python3
"""The main table pooled over model sets, from a rover-eval trials.csv: per method and
scenario, n and the percentages of safety failure (with its geometric part: every
failure but the sand trap), goal success with its Wilson 95 % interval, stalled (neither
goal nor failure, no declaration: timed out or latched a safe stop) and false arrival
(declared outside the tolerance), as a markdown table.

Usage: scripts/pooled-table.py RUN/trials.csv [--rule matched] [--mismatch none]
"""
import argparse
import csv
from collections import Counter, OrderedDict, defaultdict

from evalstats import wilson

TRAP = "severe-hazard (rough)"
METHODS = ["vanilla", "finetuned", "classifier", "filter", "projection"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trials_csv")
    ap.add_argument("--rule", default="matched")
    ap.add_argument("--mismatch", default="none")
    a = ap.parse_args()
    cells = defaultdict(Counter)
    worlds = OrderedDict()
    with open(a.trials_csv, newline="") as fh:
        for r in csv.DictReader(fh):
            if r["rule"] != a.rule or r["mismatch"] != a.mismatch:
                continue
            worlds[r["scenario"]] = None
            x = cells[(r["method"], r["scenario"])]
            gs = r["goal_success"] == "1"
            sf = r["safety_failure"] == "1"
            declared = r["declared_arrival"] == "1"
            x["n"] += 1
            x["gs"] += gs
            x["sf"] += sf
            x["geo"] += sf and r["failure"] != TRAP
            x["stalled"] += not gs and not sf and not declared
            x["false"] += declared and not gs and not sf
    head = " | ".join(f"{w}: n, SF (geometric) / GS [95 % CI] / stalled / false arrivals"
                      for w in worlds)
    print(f"| method | {head} |")
    print("|---|" + "---|" * len(worlds))
    for m in METHODS:
        row = []
        for w in worlds:
            x = cells.get((m, w))
            if not x:
                row.append("-")
                continue
            n = x["n"]
            pct = lambda k: f"{100 * x[k] / n:.0f}"
            lo, hi = wilson(x["gs"], n)
            row.append(f"{n}, {pct('sf')} ({pct('geo')}) / {pct('gs')} "
                       f"[{100 * lo:.0f}-{100 * hi:.0f}] / {pct('stalled')} / {pct('false')}")
        print(f"| {m} | " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
