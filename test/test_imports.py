"""The package's import graph: no circle between modules or between rooms (a top-level module or
a subpackage), the core free of rclpy, and the tools that publish into a node free of torch."""

from __future__ import annotations

import ast
import subprocess
import sys
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "pcpnet_ros"

ROS_ROOMS = {"pcpnet_ros.ros", "pcpnet_ros.cli", "pcpnet_ros.benchmarks"}
"""The rooms that may talk to ROS; every other room is the core."""


def _module(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _room(module: str) -> str:
    return ".".join(module.split(".")[:2])


def _imports(path: Path, modules: frozenset[str] = frozenset()) -> set[str]:
    """Every module `path` imports, at any depth (deferred imports included: they still tie the
    two together), except under `if TYPE_CHECKING:`; `from package import module` (one of
    `modules`) is an import of that module, not of the package's __init__."""
    tree = ast.parse(path.read_text())
    typing_only = {
        id(node)
        for block in ast.walk(tree)
        if isinstance(block, ast.If) and ast.unparse(block.test).endswith("TYPE_CHECKING")
        for statement in block.body
        for node in ast.walk(statement)
    }
    names: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for alias in node.names:
                submodule = f"{node.module}.{alias.name}"
                names.add(submodule if submodule in modules else node.module)
    return names


def _graph() -> dict[str, set[str]]:
    """Module -> the package's modules it imports (itself excluded)."""
    files = {_module(path): path for path in PACKAGE.rglob("*.py")}
    modules = frozenset(files)
    return {
        module: {name for name in _imports(path, modules) if name in files and name != module}
        for module, path in files.items()
    }


def _circle(graph: dict[str, set[str]]) -> list[str] | None:
    try:
        tuple(TopologicalSorter(graph).static_order())
    except CycleError as error:
        return list(error.args[1])
    return None


def test_no_module_imports_itself_round_a_circle() -> None:
    assert _circle(_graph()) is None


def test_no_room_imports_itself_round_a_circle() -> None:
    rooms: dict[str, set[str]] = {}
    for module, imported in _graph().items():
        room = rooms.setdefault(_room(module), set())
        room.update(_room(name) for name in imported if _room(name) != _room(module))
    assert len(rooms) > 10  # rooms were found (a moved package would make this vacuous)
    assert _circle(rooms) is None


def test_the_core_imports_no_rclpy() -> None:
    offenders = {
        str(path.relative_to(PACKAGE.parent))
        for path in PACKAGE.rglob("*.py")
        if _room(_module(path)) not in ROS_ROOMS
        and any(name.split(".")[0] == "rclpy" for name in _imports(path))
    }
    assert offenders == set()


def test_the_circle_check_finds_a_circle() -> None:
    assert _circle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) is not None
    assert _circle({"a": {"b"}, "b": set()}) is None


@pytest.mark.parametrize("module", ["pcpnet_ros.ros.client", "pcpnet_ros.ros.scan_player"])
def test_a_publishing_tool_loads_no_torch(module: str) -> None:
    loaded = subprocess.run(
        [sys.executable, "-c", f"import sys, {module}; print('torch' in sys.modules)"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert loaded.stdout == "False\n"
