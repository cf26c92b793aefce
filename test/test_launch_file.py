"""launch/predictor.launch.py. ROS 2's `launch` is not on PyPI (PyPI's `launch` is another project,
and launch_ros needs composition_interfaces, which no wheel provides), so the file is executed
against small recording stand-ins of the launch classes it uses; what they record is then run for
real with `ros2 run`, so the arguments the launch file builds are checked against the real node."""

from __future__ import annotations

import ast
import importlib.util
import sys
import types
from pathlib import Path
from typing import Any

import pytest
import yaml

from ros2_cli import start

REPO = Path(__file__).resolve().parents[1]
LAUNCH_FILE = REPO / "launch" / "predictor.launch.py"
PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


class _Recorded:
    def __init__(self, *args: object, **kwargs: object) -> None:
        self.args, self.kwargs = args, kwargs


def _stand_in_modules(share: Path) -> dict[str, types.ModuleType]:
    modules = {}
    for name, classes in {
        "launch": ["LaunchDescription", "LaunchContext"],
        "launch.actions": ["DeclareLaunchArgument", "OpaqueFunction"],
        "launch_ros": [],
        "launch_ros.actions": ["Node"],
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


def _launch(monkeypatch: pytest.MonkeyPatch, share: Path, **arguments: str) -> dict[str, Any]:
    """What the launch file declares (argument -> default) and the Node it builds for
    `arguments` given on the command line (name:=value)."""
    for name, module in _stand_in_modules(share).items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location("predictor_launch", LAUNCH_FILE)
    assert spec is not None and spec.loader is not None
    launch_module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launch_module)
    (entities,) = launch_module.generate_launch_description().args
    declared = {
        e.args[0]: e.kwargs["default_value"]
        for e in entities
        if type(e).__name__ == "DeclareLaunchArgument"
    }
    (opaque,) = [e for e in entities if type(e).__name__ == "OpaqueFunction"]
    context = types.SimpleNamespace(launch_configurations={**declared, **arguments})
    (node,) = opaque.kwargs["function"](context)
    return {"declared": declared, "node": node.kwargs}


def test_launch_file_is_valid_python_with_a_generate_function():
    tree = ast.parse(LAUNCH_FILE.read_text())
    names = [n.name for n in tree.body if isinstance(n, ast.FunctionDef)]
    assert "generate_launch_description" in names


def test_launch_file_defaults(monkeypatch, tmp_path):
    launched = _launch(monkeypatch, tmp_path)
    share = tmp_path / "pcpnet_ros"
    assert launched["declared"] == {
        "params_file": str(share / "config" / "predictor.yaml"),
        "input_topic": "",
        "model_path": "",
        "dds_profile": str(share / "config" / "fastdds_large_data.xml"),
    }
    node = launched["node"]
    assert (node["package"], node["executable"], node["name"]) == (
        "pcpnet_ros", "predictor", "pcpnet_predictor",
    )  # fmt: skip
    assert node["parameters"] == [str(share / "config" / "predictor.yaml")]
    assert node["ros_arguments"] == []  # nothing overrides the parameter file
    assert node["additional_env"] == dict.fromkeys(
        PROFILE_VARIABLES, str(share / "config" / "fastdds_large_data.xml")
    )


def test_an_empty_dds_profile_leaves_the_environment_alone(monkeypatch, tmp_path):
    assert _launch(monkeypatch, tmp_path, dds_profile="")["node"]["additional_env"] == {}


@pytest.mark.parametrize("node_key", ["pcpnet_predictor", "/**"])
def test_launch_arguments_win_over_the_params_file_in_the_real_node(
    monkeypatch, tmp_path, colcon_install, ros2_environment, visible_model, node_key
):
    params_file = tmp_path / "mine.yaml"
    params_file.write_text(
        yaml.safe_dump({node_key: {"ros__parameters": {"input_topic": "/theirs"}}})
    )
    share = colcon_install / "pcpnet_ros" / "share"
    node = _launch(
        monkeypatch, share, params_file=str(params_file), input_topic="/points",
        model_path=str(visible_model),
    )["node"]  # fmt: skip
    command = ["run", node["package"], node["executable"], "--ros-args", "-r",
               f"__node:={node['name']}", "--params-file", *node["parameters"],
               *node["ros_arguments"]]  # fmt: skip
    with start(command, {**ros2_environment, **node["additional_env"]}) as started:
        assert started.wait_for_line("listening on", 60), started.output()
        assert "listening on /points" in started.output()
        assert str(visible_model) in started.output()
        # logged once the node is built, after "listening on"
        profile = str(share / "pcpnet_ros" / "config" / "fastdds_large_data.xml")
        assert started.wait_for_line(profile, 30), started.output()


def test_parameter_file_names_the_node_and_only_declared_parameters():
    from pcpnet_ros.ros.node_settings import PredictorSettings

    settings = yaml.safe_load((REPO / "config" / "predictor.yaml").read_text())
    parameters = settings["pcpnet_predictor"]["ros__parameters"]
    declared = PredictorSettings()
    assert set(parameters) == set(vars(declared))
    for name, value in parameters.items():
        assert value == getattr(declared, name), name
