"""The package's shape stays readable: module, function and class sizes, module purposes, and no
import cycle among wvp modules (issue 11). Static (ast only): nothing is imported or run."""

from __future__ import annotations

import ast
from pathlib import Path

WVP = Path(__file__).resolve().parent.parent / "wvp"
MAX_MODULE_LINES = 700
MAX_FUNCTION_LINES = 120
MAX_CLASS_LINES = 350


def _modules() -> dict[str, tuple[Path, ast.Module]]:
    """``{dotted name: (path, tree)}`` for every ``.py`` file under wvp/."""
    out = {}
    for path in sorted(WVP.rglob("*.py")):
        parts = list(path.relative_to(WVP.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = (path, ast.parse(path.read_text(encoding="utf-8"), str(path)))
    return out


def _imports(name: str, path: Path, tree: ast.Module, known) -> set[str]:
    """wvp modules that ``name`` imports anywhere (top level or inside functions)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for alias in node.names:  # `from pkg import module` names a module, `from mod import x` does not
                found.add(f"{target}.{alias.name}" if f"{target}.{alias.name}" in known else target)
    return {m for m in found if m in known and m != name}


def test_no_import_cycle_among_wvp_modules():
    modules = _modules()
    graph = {name: _imports(name, path, tree, modules) for name, (path, tree) in modules.items()}
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles = []

    def visit(node, stack):
        state[node] = 1
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                cycles.append(" -> ".join([*stack[stack.index(dep):], dep]))
            elif dep not in state:
                visit(dep, [*stack, dep])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_modules_stay_small_and_state_their_purpose():
    problems = []
    for name, (path, tree) in _modules().items():
        lines = len(path.read_text(encoding="utf-8").splitlines())
        if lines > MAX_MODULE_LINES:
            problems.append(f"{name}: {lines} lines > {MAX_MODULE_LINES}")
        doc = ast.get_docstring(tree)
        if not doc or not doc.strip():
            problems.append(f"{name}: no module docstring stating its responsibility")
    assert not problems, "\n".join(problems)


def test_functions_and_classes_stay_small():
    problems = []
    for name, (_, tree) in _modules().items():
        for node in ast.walk(tree):
            limit = {ast.FunctionDef: MAX_FUNCTION_LINES, ast.AsyncFunctionDef: MAX_FUNCTION_LINES,
                     ast.ClassDef: MAX_CLASS_LINES}.get(type(node))
            if limit is not None and node.end_lineno - node.lineno + 1 > limit:
                problems.append(f"{name}.{node.name}: {node.end_lineno - node.lineno + 1} lines > {limit}")
    assert not problems, "\n".join(problems)
