#!/usr/bin/env python3
"""No module imports another that imports it back: the graph of each workspace crate's
top-level modules (an edge A -> B when a file of A names `crate::B`) has no cycle.
Exits 1 naming a cycle. Run by scripts/check-deps."""
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CRATES = [
    "shared/core", "shared/transport", "rover/vehicle", "rover/risk", "rover/guidance",
    "rover/policy", "rover/autonomy", "rover/process", "sim/world", "sim/expert",
    "sim/pictures", "sim/evaluation", "ground/station", "ground/link", "tests",
]
REF = re.compile(r"\bcrate::([a-z_][a-z0-9_]*)")
SUPER = re.compile(r"\bsuper::([a-z_][a-z0-9_]*)")


def top_module(src: Path, f: Path) -> str:
    rel = f.relative_to(src)
    if rel.parts[0] == "bin":
        return ""
    name = rel.parts[0]
    if name.endswith(".rs"):
        name = name[:-3]
    return "" if name in ("lib", "main") else name


def strip_comments(text: str) -> str:
    return "\n".join(line.split("//")[0] for line in text.splitlines())


def check(root: Path, crates) -> bool:
    """True when no crate under `root` has a module import cycle (prints each cycle)."""
    bad = False
    for crate in crates:
        src = root / crate / "src"
        if not src.is_dir():
            continue
        mods = {top_module(src, f) for f in src.rglob("*.rs")} - {""}
        edges = {m: set() for m in mods}
        for f in src.rglob("*.rs"):
            a = top_module(src, f)
            if not a:
                continue
            text = strip_comments(f.read_text())
            targets = set(REF.findall(text))
            # `super::x` from a top-level module's own file names a sibling module.
            if len(f.relative_to(src).parts) == 1:
                targets |= set(SUPER.findall(text))
            for b in targets:
                if b in mods and b != a:
                    edges[a].add(b)
        # Depth-first search for a cycle.
        state = {}
        stack = []

        def visit(m):
            state[m] = 1
            stack.append(m)
            for n in sorted(edges[m]):
                if state.get(n) == 1:
                    cyc = stack[stack.index(n):] + [n]
                    raise RuntimeError(" -> ".join(cyc))
                if n not in state:
                    visit(n)
            stack.pop()
            state[m] = 2

        try:
            for m in sorted(mods):
                if m not in state:
                    visit(m)
        except RuntimeError as e:
            print(f"check-modules: RULE BROKEN: import cycle in {crate}: {e}", file=sys.stderr)
            bad = True
    return not bad


def self_test() -> bool:
    """The checker finds a planted cycle (a -> b -> a) and accepts a tree without one."""
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        src = Path(d) / "c" / "src"
        src.mkdir(parents=True)
        (src / "lib.rs").write_text("pub mod a;\npub mod b;\n")
        (src / "a.rs").write_text("use crate::b::B;\npub struct A;\n")
        (src / "b.rs").write_text("pub struct B;\n")
        if not check(Path(d), ["c"]):
            return False
        (src / "b.rs").write_text("use crate::a::A; // the cycle\npub struct B;\n")
        import contextlib, io
        with contextlib.redirect_stderr(io.StringIO()):
            found = not check(Path(d), ["c"])
        return found


def main() -> int:
    if not self_test():
        print("check-modules: the checker's self-test failed", file=sys.stderr)
        return 1
    if not check(ROOT, CRATES):
        return 1
    print(f"check-modules: no import cycles in {len(CRATES)} crates (self-test passed)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
