"""Statistics shared by the evaluation scripts: Wilson 95 % intervals and the exact
two-sided McNemar test on paired booleans."""
import math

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


# The failure label of the sand trap: a high-severity rough patch the range sensor sees only
# as mild roughness. Every other failure is geometric ("geometric SF").
TRAP = "severe-hazard (rough)"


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
