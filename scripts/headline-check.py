#!/usr/bin/env python3
"""The paper's headline ("up to 4x fewer failures at matched goal reaching") checked
against a gamma sweep: from a rover-eval trials.csv holding the sweep's projection drives
and the reference arm's (default vanilla) on the same model set, per scenario and gamma,
on the trials both drove: the reference's and projection's GS and SF (and geometric SF,
all failures but the sand trap), the SF ratio reference / projection, and whether GS is
matched (the paired McNemar test finds no GS difference at p >= 0.05).

Usage: scripts/headline-check.py SWEEP/trials.csv REFERENCE/trials.csv [--reference vanilla]
"""
import argparse
from collections import defaultdict

from evalstats import TRAP, mcnemar, read_csv



def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sweep_csv")
    ap.add_argument("reference_csv")
    ap.add_argument("--reference", default="vanilla")
    a = ap.parse_args()
    proj = defaultdict(dict)
    need = ["method", "rule", "mismatch", "scenario", "gamma", "trial", "seed", "model",
            "goal_success", "safety_failure", "failure"]
    for r in read_csv(a.sweep_csv, need):
        if r["method"] == "projection" and r["rule"] == "matched" and r["mismatch"] == "none":
            proj[(r["scenario"], float(r["gamma"]))][(r["trial"], r["seed"])] = r
    ref = defaultdict(dict)
    models = {r["model"] for d in proj.values() for r in d.values()}
    for r in read_csv(a.reference_csv, need):
        if (r["method"] == a.reference and r["model"] in models and r["rule"] == "matched"
                and r["mismatch"] == "none"):
            ref[r["scenario"]][(r["trial"], r["seed"])] = r
    print(f"| world | gamma | pairs | GS {a.reference} / projection (p) | SF {a.reference} / "
          f"projection | geometric SF | SF ratio | GS matched |")
    print("|---|---|---|---|---|---|---|---|")
    for (w, g) in sorted(proj):
        common = sorted(set(proj[(w, g)]) & set(ref[w]))
        if not common:
            continue
        P = [proj[(w, g)][k] for k in common]
        R = [ref[w][k] for k in common]
        gs = lambda rs: [x["goal_success"] == "1" for x in rs]
        sf = lambda rs: [x["safety_failure"] == "1" for x in rs]
        geo = lambda rs: sum(x["safety_failure"] == "1" and x["failure"] != TRAP for x in rs)
        p = mcnemar(list(zip(gs(R), gs(P))))
        sr, sp = sum(sf(R)), sum(sf(P))
        ratio = f"{sr / sp:.1f}x" if sp else "inf"
        print(f"| {w} | {g:g} | {len(common)} | {sum(gs(R))} / {sum(gs(P))} (p = {p:.2g}) | "
              f"{sr} / {sp} | {geo(R)} / {geo(P)} | {ratio} | {'yes' if p >= 0.05 else 'no'} |")


if __name__ == "__main__":
    main()
