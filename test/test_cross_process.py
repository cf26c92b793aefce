"""The deployment the issue describes: the installed predictor (`ros2 run`) in its own process, the
real KITTI sample published at 10 Hz from another process with the shipped Fast DDS profile, and
the predictions received in a third (this one)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from pcpnet_ros.benchmarks.processes import FUTURE_STEPS, StreamRun, run_stream
from pcpnet_ros.ros.scan_player import dropped
from pcpnet_ros.ros.transport import large_data_profile, profile_environment

from ros2_cli import ROS2, ros2, start

SCANS = 100
PAST = 5


def _predictor(model: Path, *extra: str) -> list[str]:
    return [str(ROS2), "run", "pcpnet_ros", "predictor", "--ros-args",
            "-p", f"model_path:={model}", "-p", "diagnostics_period:=0.5", *extra]  # fmt: skip


@pytest.fixture(scope="module")
def sequence(shared_dir: Path) -> Path:
    return shared_dir / "data" / "kitti_sample" / "sequences" / "91"


STEPS = (1, FUTURE_STEPS)
"""The first and last predicted steps: the node builds only what is subscribed, so the stream
test leaves CPU for the three processes on two cores."""


def _stream(fast_model, ros2_environment, sequence, drop_every: int = 0) -> StreamRun:
    environment = profile_environment(large_data_profile(), ros2_environment)
    return run_stream(
        _predictor(fast_model), environment, sequence, SCANS, drop_every=drop_every, steps=STEPS
    )


def _assert_exact_stamps(run: StreamRun) -> None:
    """Step k of every window is stamped last + k * period, to the nanosecond."""
    stamps = {k: sorted(o.stamp_ns for o in run.clouds[k]) for k in run.clouds}
    lasts = run.windows()
    for k in STEPS:
        assert stamps[k] == [last + k * run.period_ns for last in lasts], f"step {k}"
    assert all(last in run.sent for last in lasts), "a window ends on a scan never sent"


def test_the_sample_at_10_hz_from_another_process_arrives_and_every_window_is_predicted(
    fast_model, ros2_environment, sequence
):
    run = _stream(fast_model, ros2_environment, sequence)
    assert len(run.sent) == SCANS
    received = run.value("scans_received")
    assert received >= 0.99 * SCANS, run.log
    assert run.value("scans_lost") == SCANS - received
    assert run.value("windows_dropped") == 0, run.diagnostics  # the model is faster than 10 Hz
    assert run.value("windows_predicted") >= SCANS - PAST + 1 - PAST * (SCANS - received)
    assert len(run.windows()) == run.value("windows_predicted")
    assert all(o.size > 100_000 for o in run.clouds[1])  # predictions, not empty clouds
    assert run.diagnostics["scan_period_s"] == "0.1"
    _assert_exact_stamps(run)


@pytest.mark.parametrize("drop_every", [3, 7])
def test_a_lossy_stream_never_yields_a_window_of_non_consecutive_scans(
    fast_model, ros2_environment, sequence, drop_every
):
    run = _stream(fast_model, ros2_environment, sequence, drop_every)
    missing = sum(dropped(i, drop_every) for i in range(SCANS))
    assert len(run.sent) == SCANS - missing
    assert run.value("scans_received") == len(run.sent), run.log
    assert run.value("scans_lost") == missing  # found from the stamps alone
    assert run.value("reset_scans_lost") == missing
    assert run.diagnostics["scan_period_s"] == "0.1"  # not inflated by the losses
    for last in run.windows():
        index = (last - min(run.sent)) // run.period_ns
        assert all(
            i * run.period_ns + min(run.sent) in run.sent for i in range(index - 4, index + 1)
        )
    consecutive = [
        i
        for i in range(PAST - 1, SCANS)
        if not any(dropped(j, drop_every) for j in range(i - 4, i + 1))
    ]
    assert len(run.windows()) == len(consecutive)  # and every consecutive window was predicted
    _assert_exact_stamps(run)
    assert run.diagnostics["level"] == "1"  # WARN
    assert "Large clouds across processes" in run.diagnostics["message"]
    assert "window reset: scans missing" in run.log


def test_ros2_topic_echo_and_hz_see_the_predictions(fast_model, ros2_environment, sequence):
    """What a user types to check the node: `ros2 topic echo` and `ros2 topic hz`."""
    node = start(
        ["run", "pcpnet_ros", "predictor", "--ros-args", "-p", f"model_path:={fast_model}"],
        ros2_environment,
    )  # fmt: skip
    player = None
    try:
        assert node.wait_for_line("listening on", 60), node.output()
        player = subprocess.Popen(
            [sys.executable, "-m", "pcpnet_ros.ros.scan_player", str(sequence), "--scans", "300"],
            env=ros2_environment, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        echo = ros2(["topic", "echo", "--once", "--no-arr", "/pcpnet/future_cloud_t1",
                     "sensor_msgs/msg/PointCloud2"], ros2_environment, timeout=60)  # fmt: skip
        assert "frame_id: velo_link" in echo.stdout, echo.stdout + echo.stderr
        assert "height: 1" in echo.stdout
        with start(
            ["topic", "hz", "/pcpnet/future_cloud_t5", "--window", "10"], ros2_environment
        ) as hz:
            assert hz.wait_for_line("average rate:", 30), hz.output()
    finally:
        if player is not None:
            player.kill()
            player.wait()
        node.interrupt()
        node.kill()
