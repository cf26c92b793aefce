"""The colcon / apt-Jazzy path: `colcon build` installs what the real `ros2 run pcpnet_ros EXE`
runs, found through the ament index as on an apt-installed Jazzy."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ros2_cli import ros2, start

REPO = Path(__file__).resolve().parents[1]
EXECUTABLES = (
    "predictor", "export_model", "benchmark", "simulate", "demo", "kitti_to_bag", "replay",
    "evaluate", "evaluate_semantic", "train", "train_semantic",
)  # fmt: skip


def test_colcon_install_layout(colcon_install: Path):
    prefix = colcon_install / "pcpnet_ros"
    assert (
        prefix / "share" / "ament_index" / "resource_index" / "packages" / "pcpnet_ros"
    ).is_file()
    assert (prefix / "share" / "pcpnet_ros" / "package.xml").is_file()
    assert (prefix / "share" / "pcpnet_ros" / "config" / "predictor.yaml").is_file()
    assert (prefix / "share" / "pcpnet_ros" / "launch" / "predictor.launch.py").is_file()
    assert (prefix / "share" / "pcpnet_ros" / "config" / "fastdds_large_data.xml").is_file()
    assert (prefix / "share" / "pcpnet_ros" / "rviz" / "pcpnet.rviz").is_file()


def test_ros2_pkg_lists_every_executable(ros2_environment):
    result = ros2(["pkg", "executables", "pcpnet_ros"], ros2_environment)
    assert result.returncode == 0, result.stderr
    listed = {line.split()[1] for line in result.stdout.splitlines() if line.strip()}
    assert listed == set(EXECUTABLES)


@pytest.mark.parametrize("executable", [e for e in EXECUTABLES if e != "predictor"])
def test_ros2_run_starts_every_tool_from_the_install_space(ros2_environment, executable):
    result = ros2(["run", "pcpnet_ros", executable, "--help"], ros2_environment)
    assert result.returncode == 0, result.stderr
    assert f"usage: {executable}" in result.stdout


def test_the_installed_package_is_the_one_imported(colcon_install: Path, ros2_environment):
    check = subprocess.run(
        [sys.executable, "-c", "import pcpnet_ros; print(pcpnet_ros.__file__)"],
        env=ros2_environment, cwd=colcon_install, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert check.stdout.startswith(str(colcon_install))


def test_ros2_run_predictor_with_the_installed_parameter_file(
    colcon_install: Path, ros2_environment
):
    """`ros2 run pcpnet_ros predictor --ros-args --params-file ...` from the install space loads
    the installed model, applies the file, and stops cleanly on Ctrl-C."""
    share = colcon_install / "pcpnet_ros" / "share" / "pcpnet_ros"
    params_file = share / "config" / "predictor.yaml"
    node = start(
        ["run", "pcpnet_ros", "predictor", "--ros-args", "--params-file", str(params_file),
         "-p", "stamp_mode:=input"],
        ros2_environment,
    )  # fmt: skip
    try:
        assert node.wait_for_line("listening on /kitti/velo/pointcloud", 60), node.output()
        node.interrupt()
    finally:
        node.kill()
    log = node.output()
    assert node.process.returncode == 0, log
    assert str(colcon_install / "pcpnet_ros") in log  # the installed model, not the source tree's
    assert "pcpnet_default.pt" in log and "UNTRAINED" not in log
    assert "Fast DDS profile: " in log and "fastdds_large_data.xml" in log


# System keys checked against ros/rosdistro's rosdep/python.yaml (December 2026); the ROS ones are
# Jazzy packages. torch, rosbags and kiss-icp have no key (python3-pytorch-pip is retired).
ROSDEP_KEYS = {"python3-numpy", "python3-scipy", "python3-yaml", "python3-pil", "python3-tqdm",
               "python3-matplotlib", "python3-psutil", "python3-pytest"}  # fmt: skip
JAZZY_PACKAGES = {"rclpy", "std_msgs", "sensor_msgs", "diagnostic_msgs", "nav_msgs",
                  "geometry_msgs", "builtin_interfaces", "rcl_interfaces", "ament_index_python",
                  "launch", "launch_ros"}  # fmt: skip


def test_package_xml_depends_only_on_what_rosdep_resolves():
    from xml.etree import ElementTree

    root = ElementTree.parse(REPO / "package.xml").getroot()
    depends = {e.text for e in root if e.tag.endswith("depend")}
    assert depends <= ROSDEP_KEYS | JAZZY_PACKAGES, depends - ROSDEP_KEYS - JAZZY_PACKAGES
    assert root.find("export/build_type").text == "ament_python"
