"""Paired comparison of two models on the same trials (common random numbers: the same
world, trial and seed; only the model differs), cell by cell, with exact McNemar p-values.

    python3 tools/compare_models.py NEW/trials.jsonl OLD/trials.csv [OLD2/trials.csv ...]

OLD rows of model set 0 are matched to NEW rows by (scenario, method, rule, trial).
"""
import csv, json, sys
from math import comb

def mcnemar(b, c):
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    p = 2 * sum(comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, p)

def key(r):
    return (r["scenario"], r["method"], r.get("rule", "matched"), int(r["trial"]))

old = {}
for path in sys.argv[2:]:
    for r in csv.DictReader(open(path)):
        if r.get("model_set", "0") not in ("0", ""):
            continue
        r["rule"] = r.get("rule") or "matched"
        old[key(r)] = r
new = {}
for l in open(sys.argv[1]):
    r = json.loads(l)
    new[key(r)] = r

def b(v):
    return v in (True, "true", "True", "1")

def outcome(r):
    if b(r["safety_failure"]):
        return "SF"
    if b(r["goal_success"]):
        return "GS"
    if b(r["declared_arrival"]):
        return "false_arrival"
    return "stalled"

cells = {}
for k, r in new.items():
    if k not in old:
        continue
    cells.setdefault(k[:3], []).append((outcome(old[k]), outcome(r)))
print("| world | method | rule | n | GS old -> new | SF old -> new | stalled old -> new | false arrival old -> new | McNemar p GS | p SF |")
print("|---|---|---|---|---|---|---|---|---|---|")
for (w, m, rule), v in sorted(cells.items()):
    n = len(v)
    cnt = lambda side, o: sum(1 for x in v if x[side] == o)
    gs_b = sum(1 for a, c in v if a == "GS" and c != "GS"); gs_c = sum(1 for a, c in v if a != "GS" and c == "GS")
    sf_b = sum(1 for a, c in v if a == "SF" and c != "SF"); sf_c = sum(1 for a, c in v if a != "SF" and c == "SF")
    print(f"| {w} | {m} | {rule} | {n} | {cnt(0,'GS')} -> {cnt(1,'GS')} | {cnt(0,'SF')} -> {cnt(1,'SF')} | {cnt(0,'stalled')} -> {cnt(1,'stalled')} | {cnt(0,'false_arrival')} -> {cnt(1,'false_arrival')} | {mcnemar(gs_b, gs_c):.3f} | {mcnemar(sf_b, sf_c):.3f} |")
