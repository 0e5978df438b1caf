#!/usr/bin/env python3
"""Compares an evaluation run (its trials.jsonl, complete or still running) with a
reference run's cells.csv: per arm and scenario, SF and GS with Wilson 95 % intervals,
whether the new rate lies inside the reference interval, and, for the trials both runs
share (same arm, scenario, trial index and seed), the paired outcome agreement.

Usage: scripts/compare-runs.py NEW/trials.jsonl REF/cells.csv [REF/trials.csv]"""
import json
import sys

from evalstats import mcnemar, read_csv, wilson


def main():
    new = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    ref = {(r["arm"], r["scenario"]): r
           for r in read_csv(sys.argv[2], ["arm", "scenario", "n", "gs_rate", "gs_lo", "gs_hi",
                                           "sf_rate", "sf_lo", "sf_hi"])}
    old_trials = {}
    if len(sys.argv) > 3:
        for r in read_csv(sys.argv[3], ["arm", "scenario", "trial", "goal_success",
                                        "safety_failure"]):
            old_trials[(r["arm"], r["scenario"], int(r["trial"]))] = r
    cells = {}
    for r in new:
        cells.setdefault((r["arm"], r["scenario"]), []).append(r)
    print("| arm | scenario | n | SF new (95 % CI) | SF ref (95 % CI) | in | GS new (95 % CI) | GS ref (95 % CI) | in | same outcome | McNemar p SF / GS |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    outside = 0
    for key in sorted(cells, key=lambda k: (k[1], k[0])):
        rs = cells[key]
        n = len(rs)
        sf = sum(1 for r in rs if r["safety_failure"])
        gs = sum(1 for r in rs if r["goal_success"])
        ref_row = ref.get(key)
        if ref_row is None:
            continue
        def fmt(k, n):
            lo, hi = wilson(k, n)
            return f"{100 * k / n:.0f} % ({100 * lo:.0f}-{100 * hi:.0f})"
        sf_ref = (float(ref_row["sf_rate"]), float(ref_row["sf_lo"]), float(ref_row["sf_hi"]))
        gs_ref = (float(ref_row["gs_rate"]), float(ref_row["gs_lo"]), float(ref_row["gs_hi"]))
        sf_in = sf_ref[1] <= sf / n <= sf_ref[2]
        gs_in = gs_ref[1] <= gs / n <= gs_ref[2]
        outside += (not sf_in) + (not gs_in)
        same = [
            (r["goal_success"] == (old_trials[(r["arm"], r["scenario"], r["trial"])]["goal_success"] == "1"))
            and (bool(r["safety_failure"]) == (old_trials[(r["arm"], r["scenario"], r["trial"])]["safety_failure"] == "1"))
            for r in rs
            if (r["arm"], r["scenario"], r["trial"]) in old_trials
        ]
        paired = f"{sum(same)}/{len(same)}" if same else "-"
        shared = [
            (old_trials[(r["arm"], r["scenario"], r["trial"])], r)
            for r in rs
            if (r["arm"], r["scenario"], r["trial"]) in old_trials
        ]
        p_sf = mcnemar([(o["safety_failure"] == "1", bool(r["safety_failure"])) for o, r in shared])
        p_gs = mcnemar([(o["goal_success"] == "1", bool(r["goal_success"])) for o, r in shared])
        print(
            f"| {key[0]} | {key[1]} | {n} | {fmt(sf, n)} | {100 * sf_ref[0]:.0f} % ({100 * sf_ref[1]:.0f}-{100 * sf_ref[2]:.0f}) | {'yes' if sf_in else 'NO'} "
            f"| {fmt(gs, n)} | {100 * gs_ref[0]:.0f} % ({100 * gs_ref[1]:.0f}-{100 * gs_ref[2]:.0f}) | {'yes' if gs_in else 'NO'} | {paired} | {p_sf:.2f} / {p_gs:.2f} |"
        )
    print(f"\n{len(new)} trials; {outside} rate(s) outside the reference interval")


if __name__ == "__main__":
    main()
