"""The colcon / apt-Jazzy path: `colcon build` installs what `ros2 run pcpnet_ros EXE` resolves."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXECUTABLES = ("predictor", "export_model", "benchmark", "simulate", "demo")
COLCON = Path(sys.executable).with_name("colcon")


@pytest.fixture(scope="module")
def install_base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not COLCON.exists():
        pytest.skip(f"colcon is not installed beside {sys.executable} (requirements-dev.txt)")
    workspace = tmp_path_factory.mktemp("colcon")
    result = subprocess.run(
        [
            str(COLCON),
            "--log-base",
            "log",
            "build",
            "--base-paths",
            str(REPO),
            "--build-base",
            "build",
            "--install-base",
            "install",
        ],
        cwd=workspace,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return workspace / "install"


def _ros2_run_environment(install_base: Path) -> dict[str, str]:
    """What sourcing install/setup.sh sets for this package: ament prefix and Python path."""
    prefix = install_base / "pcpnet_ros"
    version = sysconfig.get_python_version()
    environment = dict(os.environ)
    environment["AMENT_PREFIX_PATH"] = str(prefix)
    environment["PYTHONPATH"] = str(prefix / "lib" / f"python{version}" / "site-packages")
    return environment


def _resolve_like_ros2_run(package: str, executable: str, environment: dict[str, str]) -> Path:
    """ros2run's lookup: the package prefix from the ament index, then PREFIX/lib/PACKAGE/EXE."""
    code = (
        "from ament_index_python.packages import get_package_prefix;"
        f"print(get_package_prefix({package!r}))"
    )
    prefix = subprocess.run(
        [sys.executable, "-c", code], env=environment, capture_output=True, text=True, check=True
    ).stdout.strip()
    return Path(prefix) / "lib" / package / executable


def test_colcon_install_layout(install_base: Path):
    prefix = install_base / "pcpnet_ros"
    assert (
        prefix / "share" / "ament_index" / "resource_index" / "packages" / "pcpnet_ros"
    ).is_file()
    assert (prefix / "share" / "pcpnet_ros" / "package.xml").is_file()
    assert (prefix / "share" / "pcpnet_ros" / "config" / "predictor.yaml").is_file()
    assert (prefix / "share" / "pcpnet_ros" / "launch" / "predictor.launch.py").is_file()


@pytest.mark.parametrize("executable", EXECUTABLES)
def test_ros2_run_resolves_every_executable(install_base: Path, executable: str):
    environment = _ros2_run_environment(install_base)
    path = _resolve_like_ros2_run("pcpnet_ros", executable, environment)
    assert path == install_base / "pcpnet_ros" / "lib" / "pcpnet_ros" / executable
    assert path.is_file()
    assert os.access(path, os.X_OK)


def test_installed_executable_runs_from_the_install_space(install_base: Path):
    environment = _ros2_run_environment(install_base)
    path = _resolve_like_ros2_run("pcpnet_ros", "demo", environment)
    result = subprocess.run(
        [str(path), "--help"],
        env=environment,
        cwd=install_base,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert "usage: demo" in result.stdout
    check = subprocess.run(
        [sys.executable, "-c", "import pcpnet_ros; print(pcpnet_ros.__file__)"],
        env=environment,
        cwd=install_base,
        capture_output=True,
        text=True,
        check=True,
    )
    assert check.stdout.startswith(str(install_base))


def test_installed_predictor_starts_with_the_parameter_file(install_base: Path):
    """What `ros2 run pcpnet_ros predictor --ros-args --params-file ...` runs, from the install
    space: it loads the installed model, applies the file and stops cleanly on Ctrl-C."""
    environment = _ros2_run_environment(install_base)
    environment["PYTHONUNBUFFERED"] = "1"
    path = _resolve_like_ros2_run("pcpnet_ros", "predictor", environment)
    params_file = install_base / "pcpnet_ros" / "share" / "pcpnet_ros" / "config" / "predictor.yaml"
    process = subprocess.Popen(
        [str(path), "--ros-args", "--params-file", str(params_file), "-p", "stamp_mode:=input"],
        env=environment, cwd=install_base, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip
    lines = []
    try:
        assert process.stdout is not None
        for line in process.stdout:
            lines.append(line)
            if "listening on /kitti/velo/pointcloud" in line:
                break
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
    log = "".join(lines)
    assert process.returncode == 0, log + output
    assert str(install_base) in log  # the installed placeholder model, not the source tree's
    assert "UNTRAINED placeholder" in log


def test_installed_predictor_rejects_a_bad_parameter_by_name(install_base: Path):
    environment = _ros2_run_environment(install_base)
    path = _resolve_like_ros2_run("pcpnet_ros", "predictor", environment)
    result = subprocess.run(
        [str(path), "--ros-args", "-p", "precision:=fp64"], env=environment, cwd=install_base,
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert result.returncode == 1
    assert "precision" in result.stderr
