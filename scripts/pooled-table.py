#!/usr/bin/env python3
"""The main table pooled over model sets, from a rover-eval trials.csv: one markdown table
per scenario, one row per method (and, with --per-set, one per method and model set),
with n, safety failure with its Wilson 95 % interval and its geometric part (every
failure but the sand trap), goal success and stalled (neither goal nor failure, no
declaration: timed out or latched a safe stop) with their intervals, false arrivals
(declared outside the tolerance), mean SPL and the median time to goal of the
successful drives.

Usage: scripts/pooled-table.py RUN/trials.csv [--rule matched] [--mismatch none] [--per-set]

The model set of a row is read from its model directory's `-sN` suffix (the committed
models are named so); a directory without one is set 0.
"""
import argparse
import statistics
from collections import OrderedDict, defaultdict

from evalstats import model_set, outcome, pct_ci as ci, read_csv

METHODS = ["vanilla", "finetuned", "classifier", "filter", "projection"]


def row(label, rs):
    n = len(rs)
    o = [outcome(r) for r in rs]
    gs, sf, geo, stalled, false = (sum(x[k] for x in o)
                                   for k in ("gs", "sf", "geo", "stalled", "false_arrival"))
    spl = statistics.fmean(float(r["spl"]) for r in rs)
    ttg = [float(r["time_to_goal_s"]) for r in rs if r["time_to_goal_s"]]
    med = f"{statistics.median(ttg):.0f}" if ttg else "-"
    return (f"| {label} | {n} | {ci(sf, n)} | {100 * geo / n:.0f} | {ci(gs, n)} | "
            f"{ci(stalled, n)} | {100 * false / n:.0f} | {spl:.2f} | {med} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trials_csv")
    ap.add_argument("--rule", default="matched")
    ap.add_argument("--mismatch", default="none")
    ap.add_argument("--per-set", action="store_true", help="a row per model set too")
    a = ap.parse_args()
    cells = defaultdict(list)
    worlds = OrderedDict()
    need = ["rule", "mismatch", "scenario", "method", "model", "goal_success", "safety_failure",
            "failure", "declared_arrival", "spl", "time_to_goal_s"]
    for r in read_csv(a.trials_csv, need):
        if r["rule"] != a.rule or r["mismatch"] != a.mismatch:
            continue
        worlds[r["scenario"]] = None
        cells[(r["scenario"], r["method"])].append(r)
    for w in worlds:
        print(f"\n**{w}** (percent of n; SF, GS and stalled with Wilson 95 % intervals)\n")
        print("| method | n | SF | geometric SF | GS | stalled | false arrivals | SPL | "
              "median time to goal, s |")
        print("|---|---|---|---|---|---|---|---|---|")
        for m in METHODS:
            rs = cells.get((w, m))
            if not rs:
                continue
            print(row(m if not a.per_set else f"{m}, pooled", rs))
            if a.per_set:
                by_set = defaultdict(list)
                for r in rs:
                    by_set[model_set(r["model"])].append(r)
                for s in sorted(by_set):
                    print(row(f"{m}, set {s}", by_set[s]))


if __name__ == "__main__":
    main()
