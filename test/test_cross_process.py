"""The deployment the issue describes: the installed predictor (`ros2 run`) in its own process, the
real KITTI sample published at 10 Hz from another process with the shipped Fast DDS profile, and
the predictions received in a third (this one). The tests assert what holds however busy the
machine is (a loaded one loses scans and drops windows); the rates are `benchmark node
--processes`'s."""

from __future__ import annotations

import itertools
import subprocess
import sys
from pathlib import Path

import pytest

from pcpnet_ros.benchmarks.processes import FUTURE_STEPS, StreamRun, run_stream
from pcpnet_ros.model.runtime import default_model_path, read_metadata
from pcpnet_ros.ros.scan_player import dropped
from pcpnet_ros.ros.transport import large_data_profile, profile_environment
from pcpnet_ros.sim.simulator import write_dataset

from predictor_command import ROS2_RUN, SLOW_NETWORK, predictor_command
from ros2_cli import ros2, start
from slow_predictor import SLOW_S

SCANS = 60
PAST = 5


STEPS = (1, FUTURE_STEPS)
"""The first and last predicted steps: the node builds only what is subscribed, so the stream
test leaves CPU for the three processes on two cores."""


def _stream(fast_model, ros2_environment, kitti_sample_dir, drop_every: int = 0) -> StreamRun:
    environment = profile_environment(large_data_profile(), ros2_environment)
    return run_stream(
        predictor_command(fast_model, "diagnostics_period:=0.5", launcher=ROS2_RUN),
        environment,
        kitti_sample_dir,
        SCANS,
        drop_every=drop_every,
        steps=STEPS,
    )


def _assert_exact_stamps(run: StreamRun) -> None:
    """Step k of every window is stamped last + k * period, to the nanosecond, each window once."""
    stamps = {k: sorted(o.stamp_ns for o in run.clouds[k]) for k in run.clouds}
    lasts = run.windows()
    assert len(set(lasts)) == len(lasts), "a window published twice"
    for k in STEPS:
        assert stamps[k] == [last + k * run.period_ns for last in lasts], f"step {k}"


def _assert_consecutive(run: StreamRun) -> None:
    """Every window published ends on a scan sent and holds PAST consecutive scans sent."""
    first = min(run.sent)
    for last in run.windows():
        index = (last - first) // run.period_ns
        scans = [first + i * run.period_ns for i in range(index - PAST + 1, index + 1)]
        assert all(stamp in run.sent for stamp in scans), f"window ending at {last}"


def _assert_losses_match_the_stamps(run: StreamRun) -> None:
    """The node counts as lost exactly the scans missing between those it received: known when
    it received every scan sent, else bounded by the scans its windows prove it received."""
    received, lost = run.value("scans_received"), run.value("scans_lost")
    sent = sorted(run.sent)
    gaps = [(b - a) // run.period_ns - 1 for a, b in itertools.pairwise(sent)]
    assert received <= len(sent), run.log
    if received == len(sent):
        assert lost == sum(gaps)
        assert run.value("reset_scans_lost") == sum(gap > 0 for gap in gaps)
        return
    proven = {last - i * run.period_ns for last in run.windows() for i in range(PAST)}
    if proven:  # the node received these, so it counted every gap between them
        inside = [g for a, g in zip(sent, gaps, strict=False) if min(proven) <= a < max(proven)]
        assert lost >= sum(inside)
    span = (sent[-1] - sent[0]) // run.period_ns + 1
    assert received + lost <= span


def _assert_windows_add_up(run: StreamRun, windows: int) -> None:
    """Each of the stream's `windows` was predicted, dropped while the node was busy, or never
    formed because a scan of it did not arrive or was refused (the odometry fails where the
    looped sample jumps back): when every scan arrived, a refused scan un-forms at most the
    PAST windows holding it, and with none refused every window was formed."""
    formed = sum(run.value(f"windows_{k}") for k in ("predicted", "dropped", "failed"))
    assert run.value("windows_failed") == 0
    assert len(run.windows()) <= run.value("windows_predicted") <= formed <= windows
    if run.value("scans_received") == len(run.sent):
        refused = run.value("scans_rejected")
        assert windows - PAST * refused <= formed, run.diagnostics
        assert formed == windows or refused, run.diagnostics


def test_the_sample_at_10_hz_from_another_process_gives_windows_of_consecutive_scans(
    fast_model, ros2_environment, kitti_sample_dir
):
    """What holds however busy the machine is; how many windows are predicted at 10 Hz across
    processes, and how late, is `benchmark node --processes`'s."""
    run = _stream(fast_model, ros2_environment, kitti_sample_dir)
    assert len(run.sent) == SCANS
    assert run.windows(), run.log  # the first window reaches an idle node
    assert all(o.size > 100_000 for k in STEPS for o in run.clouds[k])  # predictions, not empty
    assert run.diagnostics["scan_period_s"] == "0.1"
    _assert_exact_stamps(run)
    _assert_consecutive(run)
    _assert_losses_match_the_stamps(run)
    _assert_windows_add_up(run, SCANS - PAST + 1)


@pytest.mark.parametrize("drop_every", [3, 7])
def test_a_lossy_stream_never_yields_a_window_of_non_consecutive_scans(
    fast_model, ros2_environment, kitti_sample_dir, drop_every
):
    run = _stream(fast_model, ros2_environment, kitti_sample_dir, drop_every)
    missing = sum(dropped(i, drop_every) for i in range(SCANS))
    assert len(run.sent) == SCANS - missing
    assert set(run.sent) == {
        min(run.sent) + i * run.period_ns for i in range(SCANS) if not dropped(i, drop_every)
    }
    assert run.diagnostics["scan_period_s"] == "0.1"  # not inflated by the losses
    _assert_consecutive(run)
    _assert_exact_stamps(run)
    _assert_losses_match_the_stamps(run)
    consecutive = [
        i
        for i in range(PAST - 1, SCANS)
        if not any(dropped(j, drop_every) for j in range(i - PAST + 1, i + 1))
    ]
    _assert_windows_add_up(run, len(consecutive))
    warnings = {message for level, message in run.statuses if level == 1}  # WARN
    assert any("Large clouds across processes" in message for message in warnings), run.statuses
    assert "window reset: scans missing" in run.log
    assert "the publisher did not send them" in run.log  # the cause the node can see


def test_ros2_topic_echo_and_hz_see_the_predictions(fast_model, ros2_environment, kitti_sample_dir):
    """What a user types to check the node: `ros2 topic echo` and `ros2 topic hz`."""
    node = start(
        ["run", "pcpnet_ros", "predictor", "--ros-args", "-p", f"model_path:={fast_model}"],
        ros2_environment,
    )  # fmt: skip
    player = None
    try:
        assert node.wait_for_line("listening on", 60), node.output()
        player = subprocess.Popen(
            [sys.executable, "-m", "pcpnet_ros.ros.scan_player", str(kitti_sample_dir),
             "--scans", "300"],
            env=ros2_environment, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        echo = ros2(["topic", "echo", "--once", "--no-arr", "/pcpnet/future_cloud_t1",
                     "sensor_msgs/msg/PointCloud2"], ros2_environment, timeout=60)  # fmt: skip
        assert "frame_id: velo_link" in echo.stdout, echo.stdout + echo.stderr
        assert "height: 1" in echo.stdout
        with start(
            ["topic", "hz", "/pcpnet/future_cloud_t5", "--window", "10"], ros2_environment
        ) as hz:
            assert hz.wait_for_line("average rate:", 60), hz.output()
    finally:
        if player is not None:
            player.kill()
            player.wait()
        node.interrupt()
        node.kill()


DRIVE_SCANS = 30


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated drive of DRIVE_SCANS scans, played once (no loop: one odometry track)."""
    folder = tmp_path_factory.mktemp("drive")
    write_dataset(folder, 1, DRIVE_SCANS, 304)  # a drive at speed: no window a standing one
    return folder / "sequences" / "00"


def test_a_model_slower_than_the_stream_drops_windows_never_scans(ros2_environment, drive):
    """The packaged default's network sleeps SLOW_S (three scan periods) a window, in the node's
    own process: every scan sent at 10 Hz is received and registered on one KISS-ICP track (a
    pose for each, no restart), the windows the network could not take are dropped, each window
    published once, of consecutive scans; and once a window took longer than a scan period,
    every later one sheds the moving world's tracker (its t+1 would be late anyway)."""
    environment = profile_environment(large_data_profile(), ros2_environment)
    default = default_model_path()
    assert read_metadata(default).prior == "moving_world"
    predictor = predictor_command(
        default, "diagnostics_period:=0.5", "semantics:=false", launcher=SLOW_NETWORK
    )
    run = run_stream(predictor, environment, drive, DRIVE_SCANS, steps=STEPS)
    assert len(run.sent) == DRIVE_SCANS
    assert run.value("scans_received") == DRIVE_SCANS, run.log
    assert run.value("scans_lost") == 0 and run.value("scans_dropped_busy") == 0
    assert run.value("odometry_published") == DRIVE_SCANS
    assert run.value("odometry_restarts") == 0 and run.value("odometry_failures") == 0
    assert float(run.diagnostics["inference_ms"]) >= SLOW_S * 1e3  # the slow network ran
    assert run.windows(), run.log
    _assert_exact_stamps(run)
    _assert_consecutive(run)
    _assert_windows_add_up(run, DRIVE_SCANS - PAST + 1)
    predicted = run.value("windows_predicted")
    assert predicted >= 2, run.diagnostics
    assert run.value("tracking_shed") >= predicted - 1, run.diagnostics
