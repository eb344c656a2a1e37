"""The imports between sb3_anq's modules run one way: no circle, counting type-only and function-level imports."""

import ast
import pathlib

import sb3_anq

ROOT = pathlib.Path(sb3_anq.__file__).parent


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports() -> dict[str, set[str]]:
    """Each module's imports of sb3_anq modules, wherever they stand in the file (type-only and lazy ones too)."""
    modules = {module_name(path): path for path in ROOT.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sb3_anq"):
                names = [f"{node.module}.{alias.name}" for alias in node.names]
                targets |= {target for target in names if target in modules} or {node.module}
            elif isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names if alias.name.startswith("sb3_anq")}
        # A module's own packages are imported before it in any case: no arrow of its choosing.
        graph[name] = {target for target in targets if target in modules and not name.startswith(f"{target}.") and target != name}
    return graph


def test_no_module_imports_itself_through_others():
    graph = imports()
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(graph[module]):
            if state.get(target) == 1:
                raise AssertionError("import circle: " + " -> ".join(path[path.index(target):] + [module, target]))
            if target not in state:
                visit(target, path + [module])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [])
    assert "sb3_anq.anq.anq" in graph["sb3_anq.anq"] and graph["sb3_anq.anq.checks"] <= {"sb3_anq.common.q_iteration"}
