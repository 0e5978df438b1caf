"""Paired comparison of two models on the same trials (common random numbers: the same
world, trial and seed; only the model differs), cell by cell, with exact McNemar p-values.

    python3 tools/compare_models.py [--sets K,...] NEW OLD [OLD2 ...]

NEW and OLD: trials.jsonl (or .jsonl.gz) files of rover-eval, or its trials.csv; several
OLD files are read together (several model sets, or several runs), and NEW may be several
files joined by commas.

OLD rows are matched to NEW rows by (model set, scenario, method, rule, trial); the model
set is the `-sN` suffix of a row's model directory (`scripts/evalstats.py`), else its
`model_set`, so several model sets, run separately or together, pair set by set. With
--sets K[,K...] only those sets are compared.
"""
import csv, gzip, json, re, sys
from math import comb

def mcnemar(b, c):
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    p = 2 * sum(comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, p)

import os
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "scripts"))
from evalstats import model_set  # noqa: E402

args = sys.argv[1:]
sets = None
if "--sets" in args:
    i = args.index("--sets")
    sets = {int(k) for k in args[i + 1].split(",")}
    del args[i : i + 2]
if len(args) < 2:
    sys.exit(__doc__)
new_paths = args[0].split(",")


def row_set(r):
    # A record's `model_set` is its position on its own run's command line; the model
    # directory's suffix names the set across runs.
    if re.search(r"-s\d+/?$", r.get("model") or ""):
        return model_set(r["model"])
    if r.get("model_set") not in (None, ""):
        return int(r["model_set"])
    return 0


def key(r):
    return (row_set(r), r["scenario"], r["method"], r.get("rule") or "matched", int(r["trial"]))


def rows(path):
    if path.endswith(".csv"):
        return list(csv.DictReader(open(path)))
    f = gzip.open(path, "rt") if path.endswith(".gz") else open(path)
    return [json.loads(l) for l in f if l.strip()]


old = {}
for path in args[1:]:
    for r in rows(path):
        old[key(r)] = r
new = {}
for path in new_paths:
    for r in rows(path):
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
    if k not in old or (sets is not None and k[0] not in sets):
        continue
    cells.setdefault(k[1:4], []).append((outcome(old[k]), outcome(r)))
print("| world | method | rule | n | GS old -> new | SF old -> new | stalled old -> new | false arrival old -> new | McNemar p GS | p SF |")
print("|---|---|---|---|---|---|---|---|---|---|")
for (w, m, rule), v in sorted(cells.items()):
    n = len(v)
    cnt = lambda side, o: sum(1 for x in v if x[side] == o)
    gs_b = sum(1 for a, c in v if a == "GS" and c != "GS"); gs_c = sum(1 for a, c in v if a != "GS" and c == "GS")
    sf_b = sum(1 for a, c in v if a == "SF" and c != "SF"); sf_c = sum(1 for a, c in v if a != "SF" and c == "SF")
    print(f"| {w} | {m} | {rule} | {n} | {cnt(0,'GS')} -> {cnt(1,'GS')} | {cnt(0,'SF')} -> {cnt(1,'SF')} | {cnt(0,'stalled')} -> {cnt(1,'stalled')} | {cnt(0,'false_arrival')} -> {cnt(1,'false_arrival')} | {mcnemar(gs_b, gs_c):.3f} | {mcnemar(sf_b, sf_c):.3f} |")
