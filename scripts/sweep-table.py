#!/usr/bin/env python3
"""A rover-eval sweep as a markdown table, from its `sweep-PARAM.csv` (gamma, eta or
steps): one row per value, per scenario n and the percentages of SF, GS and stalled drives
with their Wilson 95 % intervals (the CSV's own).

Usage: scripts/sweep-table.py RUN/sweep-gamma.csv
"""
import sys
from collections import OrderedDict

from evalstats import read_csv


def pct(r, k):
    return (f"{100 * float(r[k + '_rate']):.0f} "
            f"[{100 * float(r[k + '_lo']):.0f}-{100 * float(r[k + '_hi']):.0f}]")


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    rows = read_csv(sys.argv[1], ["scenario", "n"] + [f"{k}_{x}" for k in ("gs", "sf", "stalled")
                                                      for x in ("rate", "lo", "hi")])
    param = next(iter(rows[0])) if rows else sys.exit(f"{sys.argv[1]}: no rows")
    worlds = list(OrderedDict.fromkeys(r["scenario"] for r in rows))
    values = list(OrderedDict.fromkeys(r[param] for r in rows))
    cell = {(r[param], r["scenario"]): r for r in rows}
    print(f"| {param} | " + " | ".join(f"{w}: n, SF / GS / stalled" for w in worlds) + " |")
    print("|---|" + "---|" * len(worlds))
    for v in values:
        out = []
        for w in worlds:
            r = cell.get((v, w))
            out.append("-" if r is None else
                       f"{r['n']}, {pct(r, 'sf')} / {pct(r, 'gs')} / {pct(r, 'stalled')}")
        print(f"| {v} | " + " | ".join(out) + " |")


if __name__ == "__main__":
    main()
