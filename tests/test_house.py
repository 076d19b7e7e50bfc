"""
The package's import rules, read from the source with ``ast`` (every import counts, also those under
``TYPE_CHECKING`` and inside functions): no import circle between the package's modules, ``common`` never imports
``epr``, and ``wrappers`` imports nothing of the package but itself.
"""

import ast
import pathlib

import sb3_epr

PACKAGE = pathlib.Path(sb3_epr.__file__).parent


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: pathlib.Path, modules: set[str]) -> set[str]:
    """The package modules that ``path`` imports (``from x import y`` counts as x.y when x.y is a module)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names]
        else:
            continue
        found.update(target for target in targets if target in modules and target != name)
    return found


def _graph() -> dict[str, set[str]]:
    paths = sorted(PACKAGE.rglob("*.py"))
    modules = {_module_name(path) for path in paths}
    return {_module_name(path): _imports(path, modules) for path in paths}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every import circle, as the path that closes it (depth-first search)."""
    cycles: list[list[str]] = []
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(graph[module]):
            if target.startswith(module + ".") or module.startswith(target + "."):
                continue  # a package and its own modules
            if state.get(target) == 1:
                cycles.append([*path[path.index(target) :], target])
            elif target not in state:
                visit(target, [*path, target])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    return cycles


def test_the_import_graph_is_read():
    graph = _graph()
    assert "sb3_epr.epr.offline" in graph["sb3_epr.epr.epr"]  # the reader sees plain imports
    assert "sb3_epr.epr.diagnostics" in graph["sb3_epr.epr.epr"]  # and `from package import module`


def test_no_import_circle():
    assert _cycles(_graph()) == []


def test_a_circle_is_found():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]


def test_imports_point_one_way():
    graph = _graph()
    for module, targets in graph.items():
        if module.startswith("sb3_epr.common"):
            assert not [t for t in targets if t.startswith("sb3_epr.epr")], module
        if module.startswith("sb3_epr.wrappers"):
            assert not [t for t in targets if not t.startswith("sb3_epr.wrappers")], module
