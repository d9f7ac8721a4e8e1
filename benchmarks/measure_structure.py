"""The measures of a tree's layout: rooms (modules), packages, import layers, longest functions.

    python benchmarks/measure_structure.py --tree /tmp/before --tree .

A layer is a module's depth in the import graph (imports inside functions count): a module that
imports nothing of the package is on layer 1, one that imports only layer-1 modules on layer 2.
"""

from __future__ import annotations

import argparse
import ast
from functools import cache
from pathlib import Path


def measure(tree: Path) -> dict:
    root = tree / "nncert_cli"
    modules: dict[str, ast.Module] = {}
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(tree).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        modules[name] = ast.parse(path.read_text())
    deps: dict[str, set[str]] = {}
    for name, body in modules.items():
        found = set()
        for node in ast.walk(body):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add(node.module)
                found.update(f"{node.module}.{a.name}" for a in node.names)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
        deps[name] = {d for d in found if d in modules and d != name}

    @cache
    def layer(name: str, seen: frozenset = frozenset()) -> int:
        below = [layer(d, seen | {name}) for d in deps[name] if d not in seen]
        return 1 + max(below, default=0)

    functions = []
    for name, body in modules.items():
        for node in ast.walk(body):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                functions.append((node.end_lineno - node.lineno + 1, f"{name}.{node.name}"))
    functions.sort(reverse=True)
    packages = {n.rsplit(".", 1)[0] for n in modules if n.count(".") >= 2}
    files = [n for n in modules if not n.endswith("__init__")]
    top = list(root.glob("*.py"))
    return {
        "modules": len(files),
        "modules on the top floor": len(top),
        "sub-packages": len(packages),
        "import layers": max(layer(n) for n in modules),
        "longest functions (lines)": ", ".join(f"{f} {n}" for n, f in functions[:5]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", type=Path, action="append", required=True)
    args = parser.parse_args()
    results = {str(t): measure(t.resolve()) for t in args.tree}
    keys = next(iter(results.values())).keys()
    for key in keys:
        print(f"{key}:")
        for tree, m in results.items():
            print(f"    {tree}: {m[key]}")


if __name__ == "__main__":
    main()
