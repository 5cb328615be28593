"""The dependency rules of DESIGN.md: ``calibration`` is pure and depends on nothing else of ours;
``service`` modules import each other without a circle, and only the serving commands import the app."""

from __future__ import annotations

import ast
import pkgutil
import subprocess
import sys
from pathlib import Path

import calibration
import service

FORBIDDEN = ("pyrealsense2", "fastapi", "uvicorn", "service", "cameras", "sqlite3", "rosbags")


def test_importing_calibration_pulls_in_no_sdk_server_or_io_layer() -> None:
    modules = [f"calibration.{info.name}" for info in pkgutil.iter_modules(calibration.__path__)]
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        f"loaded = sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r})\n"
        "print(','.join(loaded))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "", f"calibration imports {result.stdout.strip()}"
    assert len(modules) >= 5


def test_cameras_imports_without_loading_the_sdk() -> None:
    code = (
        "import sys, cameras.recording, cameras.recording_set, cameras.booth_config\n"
        "print('pyrealsense2' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "False"


def _service_imports() -> dict[str, set[str]]:
    """Every ``service`` module and the ``service`` modules it imports at run time (module level or
    inside functions; ``if TYPE_CHECKING:`` blocks only feed the type checker and are left out)."""
    root = Path(service.__file__).resolve().parent
    modules = {}
    for path in root.rglob("*.py"):
        parts = path.relative_to(root.parent).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    imports: dict[str, set[str]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        type_only = {id(node) for block in ast.walk(tree)
                     if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.unparse(block.test)
                     for node in ast.walk(block)}
        targets: set[str] = set()
        for node in ast.walk(tree):
            if id(node) in type_only:
                continue
            if isinstance(node, ast.Import):
                targets.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets.add(node.module)
                targets.update(f"{node.module}.{alias.name}" for alias in node.names)
        imports[name] = {target for target in targets if target in modules and target != name}
    return imports


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return found


def test_service_modules_import_no_circle() -> None:
    graph = _service_imports()
    assert len(graph) >= 20
    assert _cycles(graph) == []


def test_the_cycle_check_finds_a_circle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert _cycles(graph) == [["a", "b", "c"]]


def test_only_the_serving_commands_import_the_app() -> None:
    importers = sorted(name for name, targets in _service_imports().items() if "service.app" in targets)
    assert importers == ["service.server"], "service.app only composes: nothing but the commands imports it"
