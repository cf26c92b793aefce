"""The real `ros2` command line (ros2cli from the Jazzy sources) against the colcon install of this
package, with its processes started as a user's shell would: each in a process group of its own, so
Ctrl-C (SIGINT to the group) reaches `ros2 run` and the node it started alike."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import sysconfig
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn

import pytest

ROS2 = Path(sys.executable).with_name("ros2")
COLCON = Path(sys.executable).with_name("colcon")


def unavailable(reason: str) -> NoReturn:
    """What a test needs is missing: it fails in CI and is skipped elsewhere."""
    if os.environ.get("CI", "").lower() in {"1", "true", "yes"}:
        pytest.fail(f"CI needs {reason}")
    pytest.skip(reason)


def require(tool: Path, what: str) -> Path:
    """`tool`, which a test needs (see `unavailable`)."""
    if not tool.exists():
        unavailable(f"{tool} is not installed ({what})")
    return tool


def colcon_build(repository: Path, workspace: Path) -> Path:
    """`colcon build` of the package into `workspace`; returns the install base."""
    colcon = require(COLCON, "requirements-dev.txt")
    result = subprocess.run(
        [str(colcon), "--log-base", "log", "build", "--base-paths", str(repository),
         "--build-base", "build", "--install-base", "install"],
        cwd=workspace, capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    return workspace / "install"


def install_environment(install_base: Path) -> dict[str, str]:
    """What sourcing install/setup.bash sets: the ament prefixes (this package's, and the virtual
    environment's where the ROS 2 wheels keep their index) and the install's Python path."""
    prefix = install_base / "pcpnet_ros"
    version = sysconfig.get_python_version()
    environment = dict(os.environ)
    environment["AMENT_PREFIX_PATH"] = os.pathsep.join([str(prefix), sys.prefix])
    environment["PYTHONPATH"] = str(prefix / "lib" / f"python{version}" / "site-packages")
    environment["PYTHONUNBUFFERED"] = "1"
    environment["RCUTILS_COLORIZED_OUTPUT"] = "0"
    return environment


def ros2(
    arguments: Sequence[str], environment: dict[str, str], timeout: float = 60
) -> subprocess.CompletedProcess[str]:
    """Run `ros2 ARGUMENTS` to completion."""
    executable = require(ROS2, "../shared/wheels/ros2cli, installed by make")
    return subprocess.run(
        [str(executable), *arguments], env=environment, capture_output=True, text=True,
        timeout=timeout, check=False,
    )  # fmt: skip


PARAM_DISCOVERY_SECONDS = 20


def ros2_param(
    verb: str, arguments: Sequence[str], environment: dict[str, str]
) -> subprocess.CompletedProcess[str]:
    """`ros2 param VERB ARGUMENTS` given time to discover the node: each call is a new process
    whose discovery starts afresh, and the CLI's own 1 s wait ends in 'Node not found' on a
    loaded machine even after `ros2 node list` showed the node."""
    timeout = ["--timeout", str(PARAM_DISCOVERY_SECONDS)]
    return ros2(
        ["param", verb, *arguments, *timeout], environment, timeout=60 + PARAM_DISCOVERY_SECONDS
    )


def wait_for_node(name: str, environment: dict[str, str], timeout: float = 30) -> bool:
    """Whether `ros2 node list` shows `name` within `timeout` s (discovery takes a moment, more
    on a loaded machine: a user would look before `ros2 param`)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if name in ros2(["node", "list"], environment).stdout.split():
            return True
        time.sleep(0.5)
    return False


@dataclass
class Started:
    """A long-running `ros2 ...` process whose output is collected line by line."""

    process: subprocess.Popen[str]
    lines: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def output(self) -> str:
        with self.lock:
            return "".join(self.lines)

    def wait_for_line(self, text: str, timeout: float) -> bool:
        """Whether a line containing `text` was printed within `timeout` s."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.output():
                return True
            if self.process.poll() is not None:
                time.sleep(0.2)  # the reader thread may still be draining the pipe
                return text in self.output()
            time.sleep(0.05)
        return text in self.output()

    def interrupt(self, timeout: float = 10) -> float:
        """Ctrl-C: SIGINT to the process group; returns the seconds it took to exit."""
        start = time.monotonic()
        os.killpg(self.process.pid, signal.SIGINT)
        self.process.wait(timeout)
        return time.monotonic() - start

    def kill(self) -> None:
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(10)

    def __enter__(self) -> Started:
        return self

    def __exit__(self, *_: object) -> None:
        """Ctrl-C if it still runs (SIGKILL if that does not end it)."""
        try:
            if self.process.poll() is None:
                self.interrupt()
        finally:
            self.kill()


def start(arguments: Sequence[str], environment: dict[str, str]) -> Started:
    """Start `ros2 ARGUMENTS` in a process group of its own."""
    executable = require(ROS2, "../shared/wheels/ros2cli, installed by make")
    process = subprocess.Popen(
        [str(executable), *arguments], env=environment, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip
    started = Started(process)

    def read() -> None:
        assert process.stdout is not None
        for line in process.stdout:
            with started.lock:
                started.lines.append(line)

    threading.Thread(target=read, daemon=True).start()
    return started
