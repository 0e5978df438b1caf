#!/usr/bin/env python3
"""The paired differences of a rover-eval run as a markdown table, from its `paired.csv`
(pairs of arms on the same trials, pooled over model sets): per scenario and pair, the
counts of A and B in GS, SF, geometric SF and stalled, the discordant pairs (A only /
B only) and the exact McNemar p-value.

Usage: scripts/paired-table.py RUN/paired.csv [A:B ...]   (default: every pair)

A and B name methods (`vanilla`, `filter`, ...): an arm matches when its label is the
method or starts with `method(`. A pair of one method under two rules is named with the
rules: `projection (matched) vs projection (no-pass)`.
"""
import sys

from evalstats import p_text, read_csv


def matches(label, method):
    return label == method or label.startswith(method + "(")


def name(label, other):
    """The method of an arm label, with its rule and mismatch where it has either or where
    both arms are one method (`projection (matched) vs projection (no-pass)`)."""
    method = label.split("(")[0]
    opts = dict(kv.split("=", 1) for kv in label[len(method) + 1:-1].split(",") if "=" in kv)
    parts = [opts.get("rule", "matched")] + [opts[k] for k in ("mismatch",) if k in opts]
    if method != other.split("(")[0] and parts == ["matched"]:
        return method
    return f"{method} ({', '.join(parts)})"


def cell(r, k):
    return f"{r[k + '_a']} -> {r[k + '_b']} ({r[k + '_a_only']} / {r[k + '_b_only']}, {p_text(r[k + '_p'])})"


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    need = ["scenario", "a", "b", "pairs"] + [f"{k}_{x}" for k in ("gs", "sf", "geo_sf", "stalled")
                                             for x in ("a", "b", "a_only", "b_only", "p")]
    rows = read_csv(sys.argv[1], need)
    want = [tuple(s.split(":", 1)) for s in sys.argv[2:]]
    print("| world | A vs B | pairs | GS | SF | geometric SF | stalled |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if want and not any(matches(r["a"], a) and matches(r["b"], b) for a, b in want):
            continue
        names = f"{name(r['a'], r['b'])} vs {name(r['b'], r['a'])}"
        print(f"| {r['scenario']} | {names} | {r['pairs']} | {cell(r, 'gs')} | {cell(r, 'sf')} | "
              f"{cell(r, 'geo_sf')} | {cell(r, 'stalled')} |")


if __name__ == "__main__":
    main()
