"""The predictor's command line, for the tests that start it in a process of its own."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from ros2_cli import ROS2

AS_MODULE = (sys.executable, "-m", "pcpnet_ros.ros.predictor_node")
"""The node's module in this interpreter (what the `predictor` entry point runs)."""

ROS2_RUN = (str(ROS2), "run", "pcpnet_ros", "predictor")
"""`ros2 run`, as a user starts it (in the colcon install's environment)."""

SLOW_NETWORK = (sys.executable, str(Path(__file__).with_name("slow_predictor.py")))
"""The node with a network that sleeps before every forward pass (slow_predictor.py)."""


def predictor_command(
    model: Path, *parameters: str, launcher: Sequence[str] = AS_MODULE
) -> list[str]:
    """`LAUNCHER --ros-args -p model_path:=MODEL -p PARAMETER ...`, each parameter name:=value."""
    command = [*launcher, "--ros-args", "-p", f"model_path:={model}"]
    for parameter in parameters:
        command += ["-p", parameter]
    return command
