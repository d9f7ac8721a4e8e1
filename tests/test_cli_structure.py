"""Structure: no import cycle in the package (counting the imports a module runs while
it is imported: main.py once imported the commands inside `register()`, called at its end, and
they imported main back), and the numeric core never imports the CLI's tools. On the tree before
the fix the finder reports ['nncert_cli.cli.main', 'nncert_cli.cli.attack_cmd', 'nncert_cli.cli.main']."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGES = [Path(__file__).resolve().parents[1] / "nncert_cli", Path(__file__).resolve().parents[1] / "nncert"]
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
    """What each module imports while it is being imported: its module-level imports, and the
    imports inside any of its functions that it calls at module level (main.py's old
    `register()`). An import inside a function called later is lazy and cannot make one."""
    graph = {}
    for root in PACKAGES:
        for path in root.rglob("*.py"):
            rel = path.relative_to(root.parent).with_suffix("")
            name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
            body = ast.parse(path.read_text()).body
            functions = {n.name: n for n in body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
            called = {
                c.func.id
                for n in body
                if not isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
                for c in ast.walk(n)
                if isinstance(c, ast.Call) and isinstance(c.func, ast.Name) and c.func.id in functions
            }
            top = [n for n in body if not isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))]
            graph[name] = _imports(top) | _imports(functions[f] for f in called)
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
