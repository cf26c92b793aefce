"""The predictor's intake without a node: every decoded scan reaches the window in order, an
intake behind the stream coasts over the registration of older scans instead of queueing it, so
its windows keep every scan, each with a pose, on one odometry track, and once the track has a
guess it hands windows on at their guessed pose, settled by the registration."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from pcpnet_ros.odometry import OdometryError, kiss_icp_poses
from pcpnet_ros.odometry_process import POINT_STRIDE, OdometryProcess
from pcpnet_ros.range_image import KITTI_HDL64
from pcpnet_ros.ros import scan_intake
from pcpnet_ros.ros.diagnostics import Diagnostics
from pcpnet_ros.ros.log_throttle import ReasonThrottle
from pcpnet_ros.ros.node_settings import PredictorSettings
from pcpnet_ros.ros.scan_intake import IntakeHooks, ScanIntake, _core_free
from pcpnet_ros.ros.speculation import Speculation
from pcpnet_ros.scan import Scan
from pcpnet_ros.window import ProjectedScan, ScanWindow, Window

PERIOD_NS = 100_000_000
STAMP0_NS = 1_000_000_000_000
SCANS = 8


class _Recorder:
    """The intake's hooks: the windows (with their speculations) and poses it hands on, its
    warnings and failures."""

    def __init__(self, expected_poses: int) -> None:
        self.windows: list[Window] = []
        self.speculations: list[Speculation | None] = []
        self.poses: list[tuple[int, np.ndarray]] = []
        self.aheads: list[tuple[int, np.ndarray, np.ndarray]] = []
        self.warnings: list[str] = []
        self.failures: list[Exception] = []
        self._expected = expected_poses
        self.done = threading.Event()

    def pose(self, stamp_ns: int, _frame: str, _child: str, pose: np.ndarray) -> None:
        self.poses.append((stamp_ns, pose))
        if len(self.poses) == self._expected:
            self.done.set()

    def window(self, window: Window, _arrival: float, speculation: Speculation | None) -> None:
        self.windows.append(window)
        self.speculations.append(speculation)

    def ahead(self, projected: ProjectedScan, pose: np.ndarray, guess: np.ndarray) -> None:
        self.aheads.append((projected.scan.stamp_ns, pose, guess))

    def hooks(self) -> IntakeHooks:
        return IntakeHooks(
            self.window,
            self.pose,
            self.ahead,
            lambda _message: None,
            self.warnings.append,
            self.failures.append,
            lambda: True,
        )


def _run_until_done(intake: ScanIntake, recorder: _Recorder) -> None:
    """Start the intake, wait until every pose expected was handed on, close it."""
    intake.start()
    try:
        assert recorder.done.wait(60.0), recorder.failures
    finally:
        intake.close()


def _intake(
    recorder: _Recorder, diagnostics: Diagnostics, settings: PredictorSettings | None = None
) -> ScanIntake:
    return ScanIntake(
        ScanWindow(5),
        KITTI_HDL64,
        settings or PredictorSettings(kiss_icp_speculate=False),  # ego_motion: kiss_icp
        diagnostics,
        ReasonThrottle(10.0),
        recorder.hooks(),
    )


def test_an_intake_behind_the_stream_coasts_over_older_scans_and_keeps_every_scan(kitti_sample_xyz):
    """Eight scans that arrived a second ago wait before the intake starts: the first two are
    registered (coasting needs a step), the next five, each with a newer one waiting, coast,
    and the newest is registered from the coasted track, near where KISS-ICP on every scan
    puts it. Every window is handed on: a next scan waiting for KISS-ICP (no speculation)
    supersedes none."""
    recorder, diagnostics = _Recorder(SCANS), Diagnostics(semantics=False)
    intake = _intake(recorder, diagnostics)
    arrived = time.perf_counter() - 1.0
    for number, points in enumerate(kitti_sample_xyz[:SCANS]):
        intake.scan(Scan(STAMP0_NS + number * PERIOD_NS, "velodyne", points), arrived)
    _run_until_done(intake, recorder)
    assert not recorder.failures and not recorder.warnings
    assert diagnostics.counter("odometry_shed") == SCANS - 3
    assert diagnostics.counter("odometry_restarts") == 0
    assert [stamp for stamp, _ in recorder.poses] == [
        STAMP0_NS + number * PERIOD_NS for number in range(SCANS)
    ]
    ends = [window.stamp_ns for window in recorder.windows]
    assert ends == [STAMP0_NS + number * PERIOD_NS for number in range(4, SCANS)]
    for window in recorder.windows:  # five consecutive scans, each with its pose
        assert window.poses is not None and len(window.poses) == 5
    assert diagnostics.counter("superseded") == 0
    registered = kiss_icp_poses(kitti_sample_xyz[:SCANS])
    newest = recorder.poses[-1][1]
    assert np.linalg.norm(newest[:3, 3] - registered[-1][:3, 3]) < 0.5
    moved = np.linalg.norm(registered[-1][:3, 3] - registered[0][:3, 3])
    assert moved > 2.0  # the sample moves: coasting had ground to cover


def test_an_intake_that_keeps_up_registers_every_scan(kitti_sample_xyz):
    """Scans handed one at a time, each after the last was pushed: nothing is shed, and the
    poses are KISS-ICP's on every scan (of the points the node registers)."""
    recorder, diagnostics = _Recorder(SCANS), Diagnostics(semantics=False)
    intake = _intake(recorder, diagnostics)
    intake.start()
    try:
        for number, points in enumerate(kitti_sample_xyz[:SCANS]):
            intake.scan(
                Scan(STAMP0_NS + number * PERIOD_NS, "velodyne", points), time.perf_counter()
            )
            deadline = time.monotonic() + 30.0
            while len(recorder.poses) <= number and time.monotonic() < deadline:
                time.sleep(0.005)
    finally:
        intake.close()
    assert diagnostics.counter("odometry_shed") == 0
    assert len(recorder.poses) == SCANS
    registered = kiss_icp_poses([points[::POINT_STRIDE] for points in kitti_sample_xyz[:SCANS]])
    np.testing.assert_allclose(
        np.stack([pose for _, pose in recorder.poses]), registered, atol=1e-9
    )


def test_clouds_refused_by_the_node_are_skipped_in_turn_and_counted(kitti_sample_xyz):
    """A refused cloud queued between two scans is counted once handled, and the window restarts
    after it (a rejection, not a loss)."""
    recorder, diagnostics = _Recorder(SCANS - 1), Diagnostics(semantics=False)
    intake = _intake(recorder, diagnostics)
    now = time.perf_counter()
    for number, points in enumerate(kitti_sample_xyz[:SCANS]):
        stamp = STAMP0_NS + number * PERIOD_NS
        if number == 3:
            intake.refused(stamp, "velodyne", "empty")
        else:
            intake.scan(Scan(stamp, "velodyne", points), now)
    _run_until_done(intake, recorder)
    values = diagnostics.statistics(PERIOD_NS, 0, True)
    assert values["rejected_empty"] == 1
    assert values["scans_lost"] == 0
    assert values["reset_scan_rejected"] == 1
    assert recorder.windows == []  # four scans after the refused one: no full window yet


def test_only_the_streams_next_scan_waiting_supersedes_a_window(kitti_sample_xyz):
    """Seven scans queued at once, then a refused cloud and a scan of another sensor: the
    first window (the fifth scan's) is handed on, the sixth's is superseded by the scan after
    it, the seventh's is handed on (what waits behind it is no scan of its stream), and so is
    the other sensor's first window once its fifth scan came."""
    recorder, diagnostics = _Recorder(0), Diagnostics(semantics=False)
    intake = _intake(recorder, diagnostics, PredictorSettings(ego_motion="none"))
    now = time.perf_counter()
    stamps = [STAMP0_NS + number * PERIOD_NS for number in range(13)]
    for stamp, points in zip(stamps[:7], kitti_sample_xyz, strict=False):
        intake.scan(Scan(stamp, "velodyne", points), now)
    intake.refused(stamps[7], "velodyne", "empty")
    for stamp, points in zip(stamps[8:], kitti_sample_xyz, strict=False):
        intake.scan(Scan(stamp, "front", points), now)
    intake.start()
    try:
        deadline = time.monotonic() + 60.0
        while len(recorder.windows) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        intake.close()
    assert [(w.frame_id, w.stamp_ns) for w in recorder.windows] == [
        ("velodyne", stamps[4]),
        ("velodyne", stamps[6]),
        ("front", stamps[12]),
    ]
    assert diagnostics.counter("superseded") == 1


def test_a_window_is_superseded_by_a_waiting_scan_predicted_at_its_guess(kitti_sample_xyz):
    """Eight scans queued at once, ten seconds apart (none waits long enough to be shed),
    speculating: the first window is handed on; after it, once the track's guess holds (on
    the sample from its third scan), a window whose next scan waits is superseded by that
    scan's, handed at its guess (counted among the dropped). The newest window is handed on;
    none is lost uncounted."""
    recorder, diagnostics = _Recorder(SCANS), Diagnostics(semantics=False)
    intake = _intake(recorder, diagnostics, PredictorSettings(kiss_icp_speculate=True))
    slow_period_ns = 100 * PERIOD_NS
    now = time.perf_counter()
    stamps = [STAMP0_NS + number * slow_period_ns for number in range(SCANS)]
    for stamp, points in zip(stamps, kitti_sample_xyz, strict=False):
        intake.scan(Scan(stamp, "velodyne", points), now)
    _run_until_done(intake, recorder)
    handed = [window.stamp_ns for window in recorder.windows]
    values = diagnostics.statistics(None, 0, True)
    superseded = values["windows_superseded"]
    assert values["odometry_shed"] == 0 and superseded > 0
    assert values["windows_dropped"] == superseded
    assert handed[0] == stamps[4] and handed[-1] == stamps[-1]
    assert handed == sorted(set(handed))
    assert len(handed) + superseded == SCANS - 4
    assert recorder.speculations[-1] is not None  # the newest came at its guess


def test_the_odometry_process_reports_kiss_icp_errors_and_its_own_end(kitti_sample_xyz):
    """A scan with too few points is refused before it is sent (the track starts over, as
    StreamOdometry's does); once closed, the child is gone and a registration says so instead
    of hanging."""
    odometry = OdometryProcess()
    try:
        odometry.register(kitti_sample_xyz[0])
        odometry.register(kitti_sample_xyz[1])
        assert odometry.can_coast
        with pytest.raises(OdometryError, match="odometry needs 100"):
            odometry.register(np.zeros((50, 3), np.float32))
        assert odometry.scans == 0 and not odometry.can_coast
        np.testing.assert_allclose(odometry.register(kitti_sample_xyz[2]), np.eye(4))  # a new track
    finally:
        odometry.close()
    with pytest.raises(OdometryError, match="odometry process ended"):
        odometry.register(kitti_sample_xyz[3])


def test_a_submitted_scan_registers_as_register_does_while_the_caller_works(kitti_sample_xyz):
    """submit + collect (the intake projects in between) give register's poses; a scan refused
    at submit is never sent and leaves the track as it was; one scan in flight at a time."""
    one = OdometryProcess(point_stride=POINT_STRIDE)
    two = OdometryProcess(point_stride=POINT_STRIDE)
    try:
        registered = [one.register(points) for points in kitti_sample_xyz[:4]]
        submitted = []
        for points in kitti_sample_xyz[:4]:
            two.submit(points)
            with pytest.raises(RuntimeError, match="collect"):
                two.submit(points)
            submitted.append(two.collect())
        np.testing.assert_array_equal(np.stack(submitted), np.stack(registered))
        assert not np.allclose(submitted[-1], np.eye(4))  # the sample moves
        with pytest.raises(OdometryError, match="odometry needs 100"):
            two.submit(np.full((500, 3), 200.0, np.float32))  # every point beyond max_range
        assert two.scans == 4 and two.can_coast
        with pytest.raises(RuntimeError, match="no scan submitted"):
            two.collect()
    finally:
        one.close()
        two.close()


def _feed(intake: ScanIntake, recorder: _Recorder, plan: list[tuple[np.ndarray, int]]) -> None:
    """Hand the scans of `plan` (points, stamp number) one at a time, each once the last one's
    pose or rejection is in."""
    intake.start()
    try:
        for handled, (points, number) in enumerate(plan):
            intake.scan(
                Scan(STAMP0_NS + number * PERIOD_NS, "velodyne", points), time.perf_counter()
            )
            deadline = time.monotonic() + 30.0
            while intake.pending and time.monotonic() < deadline:
                time.sleep(0.005)
            assert not intake.pending, f"scan {handled} still in the intake"
    finally:
        intake.close()


def test_a_held_guess_hands_the_next_window_on_at_its_guess_and_the_registration_settles_it(
    kitti_sample_xyz, monkeypatch
):
    """Where the last scan's guess held, a scan's window is handed on before its registration,
    at the pose guessed from the last step, and its Speculation confirmed by the registered
    pose; the window after it holds the registered pose, not the guess. (A core counted free
    for rendering ahead, whatever else runs on this machine.)"""
    monkeypatch.setattr(scan_intake, "_core_free", lambda: True)
    recorder, diagnostics = _Recorder(10), Diagnostics(semantics=False)
    intake = _intake(recorder, diagnostics, PredictorSettings())
    _feed(intake, recorder, [(points, number) for number, points in enumerate(kitti_sample_xyz)])
    assert not recorder.failures and not recorder.warnings
    registered = kiss_icp_poses([points[::POINT_STRIDE] for points in kitti_sample_xyz])
    np.testing.assert_allclose(np.stack([p for _, p in recorder.poses]), registered, atol=1e-9)
    ends = [(window.stamp_ns - STAMP0_NS) // PERIOD_NS for window in recorder.windows]
    assert ends == [4, 5, 6, 7, 8, 9]  # each window once, every one at a guess
    assert all(s is not None and s.confirmed(0.0) for s in recorder.speculations)
    assert diagnostics.counter("speculated") == 6
    # each registered scan whose guess held (from the third on) told the node the next one's
    assert [(stamp - STAMP0_NS) // PERIOD_NS for stamp, _, _ in recorder.aheads] == [*range(2, 10)]
    for number, window in zip(ends, recorder.windows, strict=True):
        guess = registered[number - 1] @ np.linalg.solve(
            registered[number - 2], registered[number - 1]
        )
        assert window.poses is not None
        np.testing.assert_allclose(window.poses[-1], guess, atol=1e-9)
        assert not np.allclose(window.poses[-1], registered[number], atol=1e-6)
        np.testing.assert_allclose(window.poses[-2], registered[number - 1], atol=1e-9)
        _, pose, told = recorder.aheads[number - 3]  # the look-ahead the window was made at
        np.testing.assert_array_equal(told, window.poses[-1])
        np.testing.assert_array_equal(pose, window.poses[-2])


def test_a_refuted_guess_is_handed_on_again_and_the_next_scan_waits(kitti_sample_xyz):
    """A scan left out of the stream (the sensor moves two steps, stamps go on) refutes the
    guess: the window comes again with the registered pose, and the scans after it wait for
    their registration until a guess holds again."""
    recorder, diagnostics = _Recorder(9), Diagnostics(semantics=False)
    intake = _intake(recorder, diagnostics, PredictorSettings())
    order = [0, 1, 2, 3, 4, 5, 7, 8, 9]  # scan 6 never sent: stamp 6 holds scan 7
    _feed(intake, recorder, [(kitti_sample_xyz[n], number) for number, n in enumerate(order)])
    assert not recorder.failures
    ends = [(window.stamp_ns - STAMP0_NS) // PERIOD_NS for window in recorder.windows]
    assert ends == [4, 5, 6, 6, 7, 8]
    speculations = recorder.speculations
    assert speculations[3:] == [None] * 3  # again, then waiting for the registration
    assert [s is not None and s.confirmed(0.0) for s in speculations[:3]] == [True, True, False]
    registered = dict(recorder.poses)
    again = recorder.windows[3]
    assert again.poses is not None
    np.testing.assert_array_equal(again.poses[-1], registered[STAMP0_NS + 6 * PERIOD_NS])
    assert diagnostics.counter("speculated") == 3


def test_a_guessed_scan_whose_registration_fails_is_withdrawn(kitti_sample_xyz):
    """A jump on a track whose guesses held (the sample looped, stamps going on) fails
    registration: its guessed window is refuted and the scan withdrawn, so the next window
    starts after it, on a new track."""
    recorder, diagnostics = _Recorder(15), Diagnostics(semantics=False)
    intake = _intake(recorder, diagnostics, PredictorSettings())
    plan = [(points, number) for number, points in enumerate(kitti_sample_xyz)]
    plan += [(kitti_sample_xyz[n], 10 + n) for n in range(6)]  # the jump back at stamp 10
    _feed(intake, recorder, plan)
    ends = [(window.stamp_ns - STAMP0_NS) // PERIOD_NS for window in recorder.windows]
    assert ends == [4, 5, 6, 7, 8, 9, 10, 15]
    jumped = recorder.speculations[6]
    assert jumped is not None and jumped.refuted()
    values = diagnostics.statistics(PERIOD_NS, 0, True)
    assert values["odometry_failures"] == 1 and values["reset_odometry_failed"] == 1
    assert [(stamp - STAMP0_NS) // PERIOD_NS for stamp, _ in recorder.poses] == [
        *range(10),
        *range(11, 16),
    ]


def test_rendering_ahead_waits_for_a_free_core(tmp_path):
    """The intake renders ahead only while at most one task more than its cores is runnable
    (Linux's /proc/loadavg), and where the kernel does not say, always."""
    cores = len(os.sched_getaffinity(0))
    loadavg = tmp_path / "loadavg"
    for runnable, free in ((cores + 1, True), (cores + 2, False), (1, True)):
        loadavg.write_text(f"1.06 1.20 1.49 {runnable}/124 22013\n")
        assert _core_free(loadavg) is free
    assert _core_free(tmp_path / "missing")
