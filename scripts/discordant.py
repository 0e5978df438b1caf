#!/usr/bin/env python3
"""What the losing arm did in every discordant pair of two methods (issue 14, item 7), from
an evaluation's `boundary.csv` (rover-eval writes it beside `trials.csv`, also with
--report-only: one row per drive, with the time and distance along the dangerous
hazards' boundary by the scorer's clearance).

Usage: scripts/discordant.py RUN/boundary.csv [METHOD_A METHOD_B]   (default: filter projection)

Pairs are the same scenario, trial and model set under the matched rule without
mismatch; discordant means one arm reached the goal and the other did not. The loser's
drive is put in the first class that fits:

- safety failure;
- false arrival: declared arrival outside the goal tolerance;
- went the wrong way: after first meeting a hazard's boundary it got at least 5 m farther
  from the goal than it started (following a barrier round the far side);
- stuck at the boundary: the rest (timed out or latched a safe stop, neither near the
  goal nor gone the wrong way).

For each direction it also gives the medians of both arms' boundary figures, and in how
many pairs the winner moved farther along the boundary than the loser.
"""
import math
import statistics
import sys
from collections import Counter, OrderedDict, defaultdict

from evalstats import read_csv


def f(r, k):
    return float(r[k]) if r[k] != "" else float("nan")


def mechanism(r):
    if r["sf"] == "1":
        return "safety failure"
    if r["declared"] == "1":
        return "false arrival"
    far = f(r, "far_from_goal_m")
    if not math.isnan(far) and far >= f(r, "start_distance_m") + 5.0:
        return "went the wrong way"
    return "stuck at the boundary"


def med(rows, k):
    xs = [f(r, k) for r in rows if not math.isnan(f(r, k))]
    return statistics.median(xs) if xs else float("nan")


def main():
    if len(sys.argv) not in (2, 4):
        raise SystemExit(__doc__)
    path = sys.argv[1]
    a_name, b_name = (sys.argv[2], sys.argv[3]) if len(sys.argv) == 4 else ("filter", "projection")
    pairs = defaultdict(dict)
    need = ["rule", "mismatch", "method", "scenario", "trial", "model_set", "sf", "declared",
            "stalled", "near_s", "near_moving_m", "far_from_goal_m"]
    for r in read_csv(path, need):
        if r["rule"] != "matched" or r["mismatch"] != "none":
            continue
        method = r["method"]
        cell = pairs[(r["scenario"], r["trial"], r["model_set"])]
        if method in cell:
            raise SystemExit(f"{path}: several {method} arms on {r['scenario']} trial "
                             f"{r['trial']}: give a run with one arm per method (no sweep)")
        cell[method] = r
    worlds = OrderedDict()
    for (scenario, _, _), d in sorted(pairs.items()):
        if a_name in d and b_name in d:
            worlds.setdefault(scenario, []).append((d[a_name], d[b_name]))
    classes = ["safety failure", "false arrival", "went the wrong way", "stuck at the boundary"]
    print(f"| world | pairs | winner -> loser | discordant | loser: {' / '.join(classes)} | "
          "along the boundary, winner / loser: time p50 (s), moved p50 (m) | winner moved farther along it |")
    print("|---|---|---|---|---|---|---|")
    for scenario, ps in worlds.items():
        for win, lose in ((0, 1), (1, 0)):
            names = (a_name, b_name)
            d = [(p[win], p[lose]) for p in ps if p[win]["gs"] == "1" and p[lose]["gs"] == "0"]
            if not d:
                print(f"| {scenario} | {len(ps)} | {names[win]} -> {names[lose]} | 0 | - | - | - |")
                continue
            c = Counter(mechanism(lo) for _, lo in d)
            w = [x for x, _ in d]
            lo = [y for _, y in d]
            farther = sum(1 for x, y in d if f(x, "near_moving_m") > f(y, "near_moving_m"))
            print(f"| {scenario} | {len(ps)} | {names[win]} -> {names[lose]} | {len(d)} | "
                  f"{' / '.join(str(c[k]) for k in classes)} | "
                  f"{med(w, 'near_s'):.0f} / {med(lo, 'near_s'):.0f} s, "
                  f"{med(w, 'near_moving_m'):.1f} / {med(lo, 'near_moving_m'):.1f} m | "
                  f"{farther} of {len(d)} |")


if __name__ == "__main__":
    main()
