"""launch/predictor.launch.py. ROS 2's `launch` is not on PyPI (PyPI's `launch` is another project),
so the file is executed against small recording stand-ins of its four launch classes and checked
for what it passes: package, executable, node name, parameter file and remapping."""

from __future__ import annotations

import ast
import importlib.util
import sys
import types
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
LAUNCH_FILE = REPO / "launch" / "predictor.launch.py"


class _Recorded:
    def __init__(self, *args: object, **kwargs: object) -> None:
        self.args, self.kwargs = args, kwargs


def _stand_in_modules(share: Path) -> dict[str, types.ModuleType]:
    modules = {}
    for name, classes in {
        "launch": ["LaunchDescription"],
        "launch.actions": ["DeclareLaunchArgument"],
        "launch.substitutions": ["LaunchConfiguration"],
        "launch_ros.actions": ["Node"],
        "launch_ros": [],
        "ament_index_python.packages": [],
    }.items():
        module = types.ModuleType(name)
        for class_name in classes:
            setattr(module, class_name, type(class_name, (_Recorded,), {}))
        modules[name] = module
    modules["ament_index_python.packages"].get_package_share_directory = lambda package: str(
        share / package
    )
    return modules


def test_launch_file_is_valid_python_with_a_generate_function():
    tree = ast.parse(LAUNCH_FILE.read_text())
    names = [n.name for n in tree.body if isinstance(n, ast.FunctionDef)]
    assert names == ["generate_launch_description"]


def test_launch_file_starts_the_predictor_with_the_parameter_file(monkeypatch, tmp_path):
    for name, module in _stand_in_modules(tmp_path).items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location("predictor_launch", LAUNCH_FILE)
    assert spec is not None and spec.loader is not None
    launch_module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launch_module)
    description = launch_module.generate_launch_description()
    (entities,) = description.args
    arguments = {
        e.args[0]: e.kwargs["default_value"]
        for e in entities
        if type(e).__name__ == "DeclareLaunchArgument"
    }
    (node,) = [e for e in entities if type(e).__name__ == "Node"]
    assert node.kwargs["package"] == "pcpnet_ros"
    assert node.kwargs["executable"] == "predictor"
    assert node.kwargs["name"] == "pcpnet_predictor"
    (parameters,) = node.kwargs["parameters"]
    assert parameters.args == ("params_file",)
    assert arguments["params_file"] == str(tmp_path / "pcpnet_ros" / "config" / "predictor.yaml")
    ((source, target),) = node.kwargs["remappings"]
    assert source == "/kitti/velo/pointcloud"
    assert target.args == ("input_topic",)
    assert arguments["input_topic"] == "/kitti/velo/pointcloud"


def test_parameter_file_names_the_node_and_only_declared_parameters():
    from pcpnet_ros.ros.predictor_node import PredictorSettings

    settings = yaml.safe_load((REPO / "config" / "predictor.yaml").read_text())
    parameters = settings["pcpnet_predictor"]["ros__parameters"]
    declared = PredictorSettings()
    assert set(parameters) == set(vars(declared))
    for name, value in parameters.items():
        assert value == getattr(declared, name), name
