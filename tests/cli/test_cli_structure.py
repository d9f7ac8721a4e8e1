"""Structure: no import cycle in the package, counting imports inside functions (main.py once
imported the commands inside `register()` and they imported main back; the ONNX and SB3 readers
once reached back into the state-dict reader from inside functions), and the numeric core never
imports the CLI's tools."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGES = [Path(__file__).resolve().parents[2] / "nncert_cli", Path(__file__).resolve().parents[2] / "nncert"]
CLI_ONLY = ("click", "rich")


def _imports(nodes) -> set[str]:
    deps = set()
    for node in nodes:
        for sub in ast.walk(node):
            if isinstance(sub, ast.ImportFrom) and sub.module and sub.level == 0:
                deps.add(sub.module)
                deps.update(f"{sub.module}.{a.name}" for a in sub.names)
            elif isinstance(sub, ast.Import):
                deps.update(a.name for a in sub.names)
    return deps


def module_imports() -> dict[str, set[str]]:
    """What each module imports, wherever the import stands: at module level or inside a function
    (an import inside a function that runs later is lazy, but it still ties the two modules: a
    cycle through it is a knot in the design even when no import fails)."""
    graph = {}
    for root in PACKAGES:
        for path in root.rglob("*.py"):
            rel = path.relative_to(root.parent).with_suffix("")
            name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
            graph[name] = _imports(ast.parse(path.read_text()).body)
    return {k: {d for d in v if d in graph and d != k} for k, v in graph.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                return stack[stack.index(dep) :] + [dep]
            if dep not in state and (found := visit(dep)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_no_import_cycle():
    assert find_cycle(module_imports()) is None, find_cycle(module_imports())


def test_the_cycle_finder_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_numeric_core_never_imports_click_or_rich():
    for root in PACKAGES[:1]:
        for path in root.glob("*.py"):  # the core: everything outside cli/
            tree = ast.parse(path.read_text())
            names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
            names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
            assert not names & set(CLI_ONLY), (path.name, names & set(CLI_ONLY))


def test_every_name_another_package_imports_is_in_its_modules_all():
    """The public surface is written down: a module imported from outside its package lists,
    in `__all__`, every public name imported from it there."""
    trees, packages = {}, {}
    for root in PACKAGES:
        for path in root.rglob("*.py"):
            rel = path.relative_to(root.parent).with_suffix("")
            name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
            trees[name] = ast.parse(path.read_text())
            packages[name] = ".".join(rel.parts[:-1])
    listed = {}
    for name, tree in trees.items():
        for node in tree.body:
            if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
                listed[name] = set(ast.literal_eval(node.value))
    missing = []
    for importer, tree in trees.items():
        for node in ast.walk(tree):
            if not (isinstance(node, ast.ImportFrom) and node.level == 0 and node.module in trees):
                continue
            if packages[node.module] == packages[importer] and importer != "nncert" or node.module.endswith("__init__"):
                continue
            for alias in node.names:
                public = not alias.name.startswith("_") and f"{node.module}.{alias.name}" not in trees
                if (
                    public
                    and alias.name not in listed.get(node.module, set())
                    and packages[node.module] != "nncert_cli"
                ):
                    missing.append(f"{importer} imports {node.module}.{alias.name}")
    assert not missing, missing[:10]
