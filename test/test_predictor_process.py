"""The `predictor` executable as users start it: parameter files, start-up errors, Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2

from pcpnet_ros.ros import messages
from pcpnet_ros.sources.kitti import KittiSequence

from ros_harness import wait_for

REPO = Path(__file__).resolve().parents[1]
PREDICTOR = [sys.executable, "-m", "pcpnet_ros.ros.predictor_node"]


def _start(arguments: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*PREDICTOR, "--ros-args", *arguments],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip


def _run(arguments: list[str], timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*PREDICTOR, "--ros-args", *arguments],
        capture_output=True, text=True, timeout=timeout, cwd=REPO, check=False,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("arguments", "names"),
    [
        (["-p", "stamp_mode:=tomorrow"], "stamp_mode"),
        (["-p", "scan_period:=7.0"], "scan_period"),
        (["-p", "device:=cuda:3"], "CUDA"),
        (["-p", "model_path:=/nonexistent/model.pt"], "model_path"),
        (["-p", "precision:=fp8"], "precision"),
    ],
)
def test_bad_parameters_stop_the_node_with_a_message_naming_them(visible_model, arguments, names):
    result = _run(["-p", f"model_path:={visible_model}", *arguments])
    assert result.returncode == 1, result.stdout + result.stderr
    assert names in result.stderr
    assert "Traceback" not in result.stderr


def test_params_file_applies_and_ctrl_c_stops_within_two_seconds_during_inference(
    visible_model, shared_dir, tmp_path
):
    settings = yaml.safe_load((REPO / "config" / "predictor.yaml").read_text())
    parameters = settings["pcpnet_predictor"]["ros__parameters"]
    parameters.update(model_path=str(visible_model), stamp_mode="input", input_topic="/fuzz/points")
    params_file = tmp_path / "predictor.yaml"
    params_file.write_text(yaml.safe_dump(settings))
    process = _start(["--params-file", str(params_file)])
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("pcpnet_process_test", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        client = AsyncParameterClient(node, "pcpnet_predictor")
        assert client.wait_for_services(timeout_sec=30.0), process.stdout
        future = client.get_parameters(["stamp_mode", "model_path", "input_topic"])
        assert wait_for(future.done, 10.0)
        values = [value.string_value for value in future.result().values]
        assert values == ["input", str(visible_model), "/fuzz/points"]

        publisher = node.create_publisher(PointCloud2, "/fuzz/points", qos_profile_sensor_data)
        assert wait_for(lambda: publisher.get_subscription_count() > 0, 10.0)
        scans = [s.points[:, :3] for s in KittiSequence(shared_dir / "data/kitti_sample", "91")]
        for number in range(40):  # keep the model busy: a window is due with every scan
            publisher.publish(messages.cloud(messages.header("velodyne", 0.1 * number),
                                             scans[number % 5]))  # fmt: skip
            time.sleep(0.05)
        start = time.monotonic()
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=10)
        elapsed = time.monotonic() - start
    finally:
        if process.poll() is None:
            process.kill()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.shutdown(context=context)
    assert process.returncode == 0, output
    assert elapsed < 2.0, f"took {elapsed:.2f} s to stop"
    assert "Traceback" not in output
