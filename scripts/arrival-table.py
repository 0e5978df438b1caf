#!/usr/bin/env python3
"""Declared arrival against the true distance to the goal, from rover-eval trials.jsonl
files (issue 14, item 6): per method and model family, pooled over model sets and
scenarios, a markdown table (drives, declarations, goal successes, false arrivals,
distance at declaration, missed arrivals) and, with --png, a histogram of the distance
at which each declaration was made, with the goal tolerance marked.

Usage: scripts/arrival-table.py [--png OUT.png] [--tolerance 1.0] RUN/trials.jsonl[.gz]...

A false arrival is a declaration farther than the tolerance from the goal (the drive
ends there, neither goal success nor safety failure). A missed arrival is a drive whose
body came within the tolerance at a cycle's end and never declared (`missed_arrival`).
Records of the same arm, model, rule, scenario, trial and seed in several files count
once.
"""
import argparse
import gzip
import json
import sys
from collections import OrderedDict


def load(paths):
    seen, out = set(), []
    for p in paths:
        try:
            f = gzip.open(p, "rt") if p.endswith(".gz") else open(p)
            lines = list(f)
        except (OSError, UnicodeDecodeError) as e:
            sys.exit(f"{p}: cannot be read as a trials.jsonl (or .jsonl.gz): {e}")
        with f:
            for n, line in enumerate(lines, 1):
                if not line.strip():
                    continue
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:
                    # A run killed while writing leaves its last line cut short.
                    print(f"{p}:{n}: not a trial record, skipped", file=sys.stderr)
                    continue
                k = (r["arm"], r["model"], r["rule"], r["mismatch"], r["scenario"],
                     r["trial"], r["seed"])
                if k not in seen:
                    seen.add(k)
                    out.append(r)
    return out


def family(model):
    """`rover/models/v3-base-s1` -> `v3-base`."""
    name = model.rstrip("/").split("/")[-1]
    head, _, tail = name.rpartition("-s")
    return head if head and tail.isdigit() else name


def quantile(xs, q):
    return xs[min(len(xs) - 1, int(q * len(xs)))] if xs else float("nan")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("jsonl", nargs="+")
    ap.add_argument("--png")
    ap.add_argument("--tolerance", type=float, default=1.0)
    a = ap.parse_args()
    cells = OrderedDict()
    for r in sorted(load(a.jsonl), key=lambda r: (r["method"], family(r["model"]))):
        if r["rule"] != "matched" or r["mismatch"] != "none":
            continue
        cells.setdefault(f'{r["method"]} ({family(r["model"])})', []).append(r)
    print("| arm | drives | declared | goal successes | false arrivals | "
          "distance at declaration p50 / p90 / max (m) | false arrivals within "
          f"{a.tolerance + 0.1:.1f} m | missed arrivals |")
    print("|---|---|---|---|---|---|---|---|")
    dists = OrderedDict()
    for name, rs in cells.items():
        d = sorted(r["final_distance_m"] for r in rs if r["declared_arrival"])
        dists[name] = d
        false = [x for x in d if x > a.tolerance]
        near = [x for x in false if x <= a.tolerance + 0.1]
        gs = sum(r["goal_success"] for r in rs)
        missed = sum(r["missed_arrival"] for r in rs)
        span = (f"{quantile(d, 0.5):.2f} / {quantile(d, 0.9):.2f} / {d[-1]:.2f}"
                if d else "-")
        print(f"| {name} | {len(rs)} | {len(d)} | {gs} | {len(false)} | {span} | "
              f"{len(near)} | {missed} |")
    if a.png:
        try:
            import matplotlib
        except ImportError:
            sys.exit("arrival-table: --png needs matplotlib, which the training environment has: "
                     "pip install -r rover/training/requirements.txt (or pip install matplotlib)")
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(7, 4))
        top = max((x for d in dists.values() for x in d), default=2.0)
        bins = [i * 0.05 for i in range(int(max(top, a.tolerance + 0.2) / 0.05) + 2)]
        ax.hist(list(dists.values()), bins=bins, label=list(dists.keys()), stacked=True)
        ax.axvline(a.tolerance, color="k", linestyle="--", label="goal tolerance")
        ax.set_xlabel("true distance to the goal when arrival was declared (m)")
        ax.set_ylabel("declarations")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(a.png, dpi=120)


if __name__ == "__main__":
    main()
