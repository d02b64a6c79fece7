"""The import graph of the checkout, between its units, and the layering rules it must obey.

    python3 -m tools.import_graph [--json]

Units: the packages ``cyclic``, ``safeio``, ``models``, ``sim``, and the leaves ``train.py``,
``eval.py``, ``bench``, ``experiments``, ``tools``, ``tests``.  An arrow A -> B means a file of A
imports B (``import B...`` / ``from B... import``, at any depth of the file, lazily or not).
Rules checked (exit status 1 when one is broken):

* no circles between units;
* ``cyclic`` and ``safeio`` import no other unit; ``sim`` imports only ``safeio``; ``models``
  imports only ``cyclic`` and ``safeio``;
* nothing imports ``train``, ``eval``, ``bench``, ``experiments`` or ``tools`` (tests load the
  two scripts by path with :func:`runpy.run_path` to drive their ``main`` in-process; that is a
  test running a script, not a module depending on it, and it is listed separately);
* no ``sys.path`` manipulation (insert / append) anywhere.
"""
from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cyclic", "safeio", "models", "sim")
LEAVES = ("train", "eval", "bench", "experiments", "tools")
PATH_HACKS = tuple("sys.path." + verb for verb in ("insert", "append"))  # spelt apart: this file is clean too
ALLOWED = {"cyclic": set(), "safeio": set(), "sim": {"safeio"}, "models": {"cyclic", "safeio"}}


def unit_of(path: Path) -> str | None:
    rel = path.relative_to(ROOT)
    top = rel.parts[0]
    if top in ("train.py", "eval.py"):
        return top[:-3]
    if top in PACKAGES + ("bench", "experiments", "tools", "tests"):
        return top
    return None


def scan() -> tuple[dict, list, list]:
    edges: dict[str, set] = {}
    script_loads, path_hacks = [], []
    units = set(PACKAGES) | set(LEAVES)
    for path in sorted(ROOT.rglob("*.py")):
        if any(p.startswith(".") for p in path.relative_to(ROOT).parts):
            continue
        src = unit_of(path)
        if src is None:
            continue
        text = path.read_text()
        if any(needle in text for needle in PATH_HACKS):
            path_hacks.append(str(path.relative_to(ROOT)))
        for node in ast.walk(ast.parse(text)):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif isinstance(node, ast.Call) and "run_path" in (getattr(node.func, "attr", ""), getattr(node.func, "id", "")):
                script_loads.append(str(path.relative_to(ROOT)))
            for n in names:
                dst = n.split(".")[0]
                if dst in units and dst != src:
                    edges.setdefault(src, set()).add(dst)
    return edges, sorted(set(script_loads)), path_hacks


def cycles(edges: dict) -> list:
    found, state = [], {}

    def visit(n, stack):
        state[n] = 1
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                found.append(stack[stack.index(m):] + [m] if m in stack else [n, m])
            elif m not in state:
                visit(m, stack + [m])
        state[n] = 2

    for n in sorted(edges):
        if n not in state:
            visit(n, [n])
    return found


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    edges, script_loads, path_hacks = scan()
    broken = []
    for src, allowed in ALLOWED.items():
        bad = edges.get(src, set()) - allowed
        if bad:
            broken.append(f"{src} imports {sorted(bad)} (allowed: {sorted(allowed) or 'nothing'})")
    for src, dsts in edges.items():
        into = dsts & set(LEAVES)
        if into:
            broken.append(f"{src} imports the leaves {sorted(into)}")
    for c in cycles(edges):
        broken.append("circle: " + " -> ".join(c))
    broken += [f"sys.path manipulation in {p}" for p in path_hacks]
    res = {"edges": {k: sorted(v) for k, v in sorted(edges.items())}, "scripts_run_by_path": script_loads,
           "broken": broken}
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res["edges"].items():
            print(f"{k:<12} -> {', '.join(v)}")
        print(f"scripts run by path (runpy): {', '.join(script_loads) or 'none'}")
        print("rules: " + ("all hold" if not broken else "BROKEN\n  " + "\n  ".join(broken)))
    return 1 if broken else 0


if __name__ == "__main__":
    sys.exit(main())
