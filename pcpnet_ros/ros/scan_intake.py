"""The predictor's way in: projected scans into the ScanWindow in arrival order, each with its
pose (KISS-ICP registering every scan in a thread of its own, or a nav_msgs/Odometry message
matched by stamp), clouds the node refused skipped in their turn, and every full window handed
to the node. The node decodes and projects; the intake owns the window, its lock and the
odometry, and reports through IntakeHooks, so it holds no publisher of its own."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from nav_msgs.msg import Odometry

from pcpnet_ros.odometry import OdometryError, StreamOdometry, track_breaks
from pcpnet_ros.pipeline import Arrival, ProjectedScan, ResetReason, ScanWindow, Window
from pcpnet_ros.ros.diagnostics import (
    ODOMETRY_FAILED,
    ODOMETRY_MISSING,
    TRANSPORT_HINT,
    Diagnostics,
)
from pcpnet_ros.ros.ego_motion import OdometryMatcher, Released, extrinsic_matrix
from pcpnet_ros.ros.log_throttle import ReasonThrottle
from pcpnet_ros.ros.node_settings import PredictorSettings
from pcpnet_ros.worker import LatestWorker

__all__ = ["ODOMETRY_BACKLOG", "IntakeHooks", "ScanIntake"]

ODOMETRY_BACKLOG = 10
"""Scans waiting for KISS-ICP at most (a second at 10 Hz): the odometry thread registers every
scan in order and catches up after a burst; beyond this the oldest waiting is dropped (counted
as odometry_dropped) rather than the transport losing clouds behind a busy callback."""


@dataclass(frozen=True)
class IntakeHooks:
    """What the intake tells the node: a full window (and its scan's arrival time), a pose to
    publish (stamp, the odometry's frame, the cloud's frame, the pose), log lines, a failure of
    the odometry thread, and whether the node still runs (Ctrl-C ends registering)."""

    window: Callable[[Window, float], None]
    pose: Callable[[int, str, str, npt.NDArray[np.float64]], None]
    info: Callable[[str], None]
    warn: Callable[[str], None]
    failure: Callable[[Exception], None]
    running: Callable[[], bool]


@dataclass(frozen=True)
class _Waiting:
    """A scan waiting for its ego-motion (in the odometry matcher's or KISS-ICP's queue):
    projected (with its arrival time), or a cloud refused while scans waited, skipped in the
    window in its turn."""

    frame_id: str
    projected: ProjectedScan | None = None
    arrival: float = 0.0
    stamp_ns: int = 0


class ScanIntake:
    """The window and the ego-motion of the node with `settings` (`odometry_topic`: the
    resolved name the node subscribed, for messages); `start` before the first scan, `close`
    at the end."""

    def __init__(
        self,
        window: ScanWindow,
        settings: PredictorSettings,
        diagnostics: Diagnostics,
        throttle: ReasonThrottle,
        hooks: IntakeHooks,
    ) -> None:
        self.window = window
        self.settings = settings
        self.diagnostics = diagnostics
        self.throttle = throttle
        self.hooks = hooks
        self.odometry_topic = settings.odometry_topic
        self._lock = threading.Lock()  # the window, and the last scan it saw
        self._last_scan: tuple[str, int] | None = None
        self.odometry: StreamOdometry | None = None
        self.matcher: OdometryMatcher[_Waiting] | None = None
        self._matcher_lock = threading.Lock()  # the matcher; scans leave it in order
        self._worker: LatestWorker[_Waiting] | None = None
        if settings.ego_motion == "kiss_icp":
            self.odometry = StreamOdometry(voxel_size=settings.kiss_icp_voxel_size)
            # a slow registration delays the window instead of stalling the subscription
            # (where DDS would drop clouds)
            self._worker = LatestWorker(
                self._register_and_accept, hooks.failure, "pcpnet-odometry", ODOMETRY_BACKLOG
            )
        elif settings.ego_motion == "odometry_topic":
            self.matcher = OdometryMatcher(
                extrinsic_matrix(settings.odometry_extrinsic),
                round(settings.odometry_stamp_tolerance * 1e9),
            )

    def start(self) -> None:
        """Start the odometry thread (with kiss_icp)."""
        if self._worker is not None:
            self._worker.start()

    def close(self) -> None:
        """Stop the odometry thread, waiting for a scan in progress."""
        if self._worker is not None:
            self._worker.stop()

    @property
    def dropped(self) -> int | None:
        """Scans dropped from KISS-ICP's full queue (None without kiss_icp)."""
        return None if self._worker is None else self._worker.replaced

    def periods(self) -> tuple[int | None, int | None]:
        """The window's scan period and doubted period (ns; None where there is none)."""
        with self._lock:
            return self.window.scan_period_ns, self.window.doubted_period_ns

    def configure(self, settings: PredictorSettings) -> None:
        """Take the settings changeable at run time (period, gap factor, stamp tolerance)."""
        self.settings = settings
        with self._lock:
            self.window.scan_period = settings.scan_period
            self.window.max_gap_factor = settings.max_gap_factor
        if self.matcher is not None:
            with self._matcher_lock:
                self.matcher.tolerance_ns = round(settings.odometry_stamp_tolerance * 1e9)

    def scan(self, projected: ProjectedScan, arrival: float) -> None:
        """A projected scan: to its ego-motion first (KISS-ICP's queue, the matcher), else
        straight into the window."""
        scan = projected.scan
        if self.matcher is not None:
            waiting = _Waiting(scan.frame_id, projected, arrival)
            with self._matcher_lock:
                self._handle_released(self.matcher.add_scan(scan.stamp_ns, waiting))
        elif self._worker is not None:
            self._worker.put(_Waiting(scan.frame_id, projected, arrival, scan.stamp_ns))
        else:
            self._accept(projected, None, arrival, self.settings.odometry_frame)

    def refused(self, stamp_ns: int, frame_id: str) -> None:
        """A cloud the node refused: skipped in the window when it is the stream's next scan
        (same frame, later stamp), so the gap it leaves is not taken for lost scans; while scans
        wait for their odometry it queues behind them."""
        if self._worker is not None:  # behind the scans waiting for KISS-ICP
            self._worker.put(_Waiting(frame_id, stamp_ns=stamp_ns))
            return
        if self.matcher is not None:
            with self._matcher_lock:
                if self.matcher.waiting:
                    self._handle_released(self.matcher.add_scan(stamp_ns, _Waiting(frame_id)))
                    return
        self._skip_refused(stamp_ns, frame_id)

    def odometry_message(self, message: Odometry) -> None:
        """Keep one odometry message; push the waiting scans it releases."""
        self.diagnostics.count("odometry_received")
        with self._matcher_lock:
            assert self.matcher is not None
            self._handle_released(self.matcher.add_odometry(message))

    def _skip_refused(self, stamp_ns: int, frame_id: str) -> None:
        skipped = None
        with self._lock:
            last = self._last_scan
            if last is not None and last[0] == frame_id and stamp_ns > last[1]:
                skipped = self.window.skip(stamp_ns, frame_id)
                self._last_scan = (frame_id, stamp_ns)
        if skipped is not None:
            self.diagnostics.arrival(skipped, kept=False)
            if skipped.reset is not None:
                self._log_reset(skipped)

    def _skip_without_odometry(
        self, stamp_ns: int, frame_id: str, reason: str, detail: str
    ) -> None:
        """A scan without ego-motion: skipped in the window (a reset for ODOMETRY_FAILED when it
        dropped scans), counted as rejected for `reason`, warned about (throttled)."""
        with self._lock:
            skipped = self.window.skip(stamp_ns, frame_id)
            if not skipped.duplicate:
                self._last_scan = (frame_id, stamp_ns)
        if skipped.reset is ResetReason.SCAN_REJECTED:
            skipped = replace(skipped, reset=ResetReason.ODOMETRY_FAILED)
        self.diagnostics.arrival(skipped, kept=False)
        if skipped.duplicate:
            return
        self.diagnostics.reject(reason)
        self.throttle(f"rejected_{reason}", self.hooks.warn, f"skipped a scan ({reason}): {detail}")
        if skipped.reset is not None:
            self._log_reset(skipped)

    def _register_and_accept(self, waiting: _Waiting) -> None:
        """The odometry thread's step: register one scan with KISS-ICP and push it with its
        pose (skipped without one); a cloud refused behind it is skipped in its turn."""
        if not self.hooks.running():  # Ctrl-C: the scans still waiting are not registered
            return
        if waiting.projected is None:
            self._skip_refused(waiting.stamp_ns, waiting.frame_id)
            return
        try:
            pose = self._register(waiting.projected)
        except OdometryError as error:
            self._skip_without_odometry(
                waiting.stamp_ns, waiting.frame_id, ODOMETRY_FAILED, str(error)
            )
            return
        self._accept(waiting.projected, pose, waiting.arrival, self.settings.odometry_frame)

    def _register(self, projected: ProjectedScan) -> npt.NDArray[np.float64] | None:
        """KISS-ICP's pose of a scan (None for a duplicate, which the window drops unregistered),
        the odometry started over first where the track breaks (`odometry.track_breaks`)."""
        assert self.odometry is not None
        scan = projected.scan
        with self._lock:
            last = self._last_scan
            period_ns = self.window.scan_period_ns
        if last == (scan.frame_id, scan.stamp_ns):
            return None
        if track_breaks(last, scan.frame_id, scan.stamp_ns, period_ns):
            self.odometry.reset()
        start = time.perf_counter()
        pose = self.odometry.register(scan.points)
        self.diagnostics.timings.add("odometry_ms", (time.perf_counter() - start) * 1e3)
        return pose

    def _handle_released(self, released: list[Released[_Waiting]]) -> None:
        """Scans leaving the odometry matcher, in order (the matcher lock held): pushed with
        their pose, skipped without one, or skipped as refused."""
        assert self.matcher is not None
        for item in released:
            waiting = item.scan
            if waiting.projected is None:
                self._skip_refused(item.stamp_ns, waiting.frame_id)
            elif item.pose is None:
                detail = (
                    f"no odometry on {self.odometry_topic} within "
                    f"{self.matcher.tolerance_ns / 1e6:g} ms of its stamp {item.stamp_ns} ns"
                )
                self._skip_without_odometry(
                    item.stamp_ns, waiting.frame_id, ODOMETRY_MISSING, detail
                )
            else:
                self._accept(waiting.projected, item.pose, waiting.arrival, item.frame_id)

    def _accept(
        self,
        projected: ProjectedScan,
        pose: npt.NDArray[np.float64] | None,
        arrival: float,
        odometry_frame: str,
    ) -> None:
        """Push a scan with its pose (handing the pose on, in `odometry_frame`, unless the
        window dropped the scan as a duplicate); hand a full window on."""
        scan = projected.scan
        with self._lock:
            pushed = self.window.push_scan(projected, pose=pose)
            window = self.window.window()
            if not pushed.duplicate:
                self._last_scan = (scan.frame_id, scan.stamp_ns)
        self.diagnostics.arrival(pushed)
        if pushed.duplicate:
            self.throttle(
                "duplicate",
                self.hooks.warn,
                f"dropped a duplicate scan: stamp {scan.stamp_ns} ns again (sent twice?)",
            )
            return
        if pushed.reset is not None:
            self._log_reset(pushed)
        if window is not None:
            self.hooks.window(window, arrival)
        if pose is not None:
            self.hooks.pose(scan.stamp_ns, odometry_frame, scan.frame_id, pose)

    def _log_reset(self, pushed: Arrival) -> None:
        """Log a window reset, at most once per reason per warning period."""
        assert pushed.reset is not None
        message = f"window reset: {pushed.reset.value}"
        log = self.hooks.info
        if pushed.reset is ResetReason.ODOMETRY_FAILED:
            log = self.hooks.warn
        elif pushed.reset is ResetReason.SCANS_LOST:
            message += f"; {pushed.lost} scan(s) lost before this one ({TRANSPORT_HINT})"
            log = self.hooks.warn
        self.throttle(f"reset_{pushed.reset.name}", log, message)
