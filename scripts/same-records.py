#!/usr/bin/env python3
"""Checks that two evaluation runs made the same drives: for every record of NEW/trials.jsonl
whose arm, model, scenario, trial and seed are also in OLD/trials.jsonl, every field but the
wall-clock ones (`planner_s`, `sim_s`, `wall_s` and the `*_ms` cycle times) must be equal,
the executed poses included. Prints each difference and a count; exits 1 on any difference
or when no record is shared.

Usage: scripts/same-records.py OLD/trials.jsonl NEW/trials.jsonl
"""
import json
import sys

WALL = {"planner_s", "sim_s", "wall_s"}


def key(r):
    return (r["arm"], r["model"], r["scenario"], r["trial"], r["seed"])


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    old = {}
    with open(sys.argv[1]) as fh:
        for line in fh:
            if line.strip():
                r = json.loads(line)
                old[key(r)] = r
    shared = same = 0
    with open(sys.argv[2]) as fh:
        for line in fh:
            if not line.strip():
                continue
            r = json.loads(line)
            o = old.get(key(r))
            if o is None:
                continue
            shared += 1
            diff = [k for k in sorted(set(r) | set(o))
                    if k not in WALL and not k.endswith("_ms") and r.get(k) != o.get(k)]
            if diff:
                print("differs:", key(r), ", ".join(diff[:8]))
            else:
                same += 1
    print(f"{same} of {shared} shared records identical outside the wall-clock fields")
    sys.exit(0 if shared and same == shared else 1)


if __name__ == "__main__":
    main()
