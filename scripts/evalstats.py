"""Statistics shared by the evaluation scripts: Wilson 95 % intervals and the exact
two-sided McNemar test on paired booleans."""
import math
import re

Z = 1.959963984540054


def wilson(k, n):
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + Z * Z / n
    c = (p + Z * Z / (2 * n)) / d
    h = Z / d * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n))
    return (max(0.0, c - h), min(1.0, c + h))


def mcnemar(pairs):
    """Exact two-sided McNemar p-value of paired booleans (old, new)."""
    b = sum(1 for o, n in pairs if o and not n)
    c = sum(1 for o, n in pairs if n and not o)
    m = b + c
    if m == 0:
        return 1.0
    k = min(b, c)
    tail = sum(math.comb(m, i) for i in range(k + 1)) / 2**m
    return min(1.0, 2 * tail)


def discordant(pairs):
    """(old only, new only, exact McNemar p) of paired booleans (old, new)."""
    old_only = sum(1 for o, n in pairs if o and not n)
    new_only = sum(1 for o, n in pairs if n and not o)
    return old_only, new_only, mcnemar(pairs)


def p_text(p):
    """A p-value as the tables print it."""
    p = float(p)
    return "p < 1e-6" if p < 1e-6 else f"p = {p:.2g}"


def pct_ci(k, n):
    """`k` of `n` as a percentage with its Wilson 95 % interval: "12 [5-27]"."""
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.0f} [{100 * lo:.0f}-{100 * hi:.0f}]"


# The failure label of the sand trap: a high-severity rough patch the range sensor sees only
# as mild roughness. Every other failure is geometric ("geometric SF").
TRAP = "severe-hazard (rough)"


def outcome(row):
    """The outcome of one rover-eval trials.csv row: goal success, safety failure,
    geometric safety failure (any but the sand trap), false arrival (declared, neither GS
    nor SF) and stalled (neither GS nor SF, nothing declared: timed out or safe-stopped)."""
    gs = row["goal_success"] == "1"
    sf = row["safety_failure"] == "1"
    declared = row["declared_arrival"] == "1"
    return {
        "gs": gs,
        "sf": sf,
        "geo": sf and row["failure"] != TRAP,
        "false_arrival": declared and not gs and not sf,
        "stalled": not gs and not sf and not declared,
    }


def read_csv(path, required):
    """The rows of a rover-eval CSV as dicts, or an exit with a message that names the file
    and what is wrong with it (missing, unreadable, or lacking a column the script reads)."""
    import csv
    import sys

    try:
        with open(path, newline="") as fh:
            rd = csv.DictReader(fh)
            missing = [c for c in required if c not in (rd.fieldnames or [])]
            if missing:
                sys.exit(
                    f"{path}: not the CSV this script reads (no column {', '.join(missing)}; "
                    f"it has {', '.join(rd.fieldnames or []) or 'no header'})"
                )
            return list(rd)
    except OSError as e:
        sys.exit(f"{path}: cannot be read: {e.strerror}")
    except csv.Error as e:
        sys.exit(f"{path}: not a CSV file: {e}")


def model_set(path):
    """The model set of a row, from its model directory's `-sN` suffix (the committed models
    are named so); a directory without one is set 0."""
    m = re.search(r"-s(\d+)/?$", path)
    return int(m.group(1)) if m else 0
