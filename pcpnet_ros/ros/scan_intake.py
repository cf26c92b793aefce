"""The predictor's way in: clouds decoded in the subscription callback (a view, queued: the DDS
reader never waits), then in a thread of their own and in order projected, given a pose (KISS-ICP
in a process of its own, or nav_msgs/Odometry matched by stamp) and pushed into the ScanWindow,
refused clouds skipped in their turn, full windows handed to the node. Behind the stream it sheds:
a scan that waited over SHED_AFTER_PERIODS with newer ones behind it coasts unregistered. Where
the track's guess of the scan before held, a scan's window is handed on at its guessed pose
before KISS-ICP has registered it, with the Speculation the registration then settles
(ros.speculation)."""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
from nav_msgs.msg import Odometry
from sensor_msgs.msg import PointCloud2

from pcpnet_ros.odometry import OdometryError, track_breaks
from pcpnet_ros.odometry_process import OdometryProcess
from pcpnet_ros.range_image import RangeImageError, SensorGeometry
from pcpnet_ros.ros import messages
from pcpnet_ros.ros.decoding import Refusal, Waiting, decode, merge_refusals
from pcpnet_ros.ros.diagnostics import ODOMETRY_FAILED, ODOMETRY_MISSING, Diagnostics, loss_cause
from pcpnet_ros.ros.ego_motion import OdometryMatcher, Released, extrinsic_matrix
from pcpnet_ros.ros.log_throttle import ReasonThrottle
from pcpnet_ros.ros.node_settings import PredictorSettings
from pcpnet_ros.ros.speculation import Speculation, guess_holds
from pcpnet_ros.scan import Scan
from pcpnet_ros.window import Arrival, ProjectedScan, ResetReason, ScanWindow, Window, project_scan
from pcpnet_ros.worker import LatestWorker

__all__ = ["DEFAULT_PERIOD_S", "INTAKE_BACKLOG", "SHED_AFTER_PERIODS", "IntakeHooks", "ScanIntake"]

INTAKE_BACKLOG = 50
"""Decoded scans waiting for the intake thread at most (5 s at 10 Hz): only a node starved for
seconds fills it; then the oldest is dropped (counted as scans_dropped_busy, named as a cause)."""

DEFAULT_PERIOD_S = 0.1
"""The scan period shedding assumes until the window has measured one (a 10 Hz LiDAR)."""

SHED_AFTER_PERIODS = 2.0
"""A scan that waited longer than this many scan periods, newer ones behind it, is not registered
(its pose coasts: registering it would delay every later window); a shorter burst is caught up."""


@dataclass(frozen=True)
class _Registration:
    """A scan's ego-motion under way: submitted to the odometry process at `submitted`
    (perf_counter seconds), with the track's `guess` of its pose when it has one and whether
    the node `speculates` on it, or known already (`pose`: coasted, None for a duplicate), or
    refused (`error`)."""

    pose: npt.NDArray[np.float64] | None = None
    error: OdometryError | None = None
    submitted: float | None = None
    guess: npt.NDArray[np.float64] | None = None
    speculates: bool = False


LOADAVG = Path("/proc/loadavg")
"""Where Linux says how many tasks are runnable now (its 4th field: runnable/total)."""


def _core_free(loadavg: Path = LOADAVG) -> bool:
    """Whether the CPU has a core for this thread beside the network: at most one runnable
    task more than the cores this process may use (this thread and the network's, idle), read
    from `loadavg` (True where there is none). Beside two CPU-bound processes, rendering
    ahead there slowed the network more than it saved."""
    try:
        runnable = int(loadavg.read_text().split()[3].split("/")[0])
    except (OSError, IndexError, ValueError):
        return True
    return runnable <= len(os.sched_getaffinity(0)) + 1


def _clouds(waiting: Waiting) -> int:
    """The clouds a queued item stands for: a scan, or the refused clouds merged into it."""
    return max(1, len(waiting.refused))


@dataclass(frozen=True)
class IntakeHooks:
    """What the intake tells the node: a full window (its scan's arrival time, and the
    Speculation to wait for when its newest pose is a guess still being registered), a pose to
    publish (stamp, the odometry's frame, the cloud's frame, the pose), a scan registered while
    the track has a guess of the next one's pose (the scan, its pose, that guess: the next
    window can be prepared before its scan arrives), log lines, a failure of the odometry
    thread, and whether the node still runs (Ctrl-C ends registering)."""

    window: Callable[[Window, float, Speculation | None], None]
    pose: Callable[[int, str, str, npt.NDArray[np.float64]], None]
    ahead: Callable[[ProjectedScan, npt.NDArray[np.float64], npt.NDArray[np.float64]], None]
    info: Callable[[str], None]
    warn: Callable[[str], None]
    failure: Callable[[Exception], None]
    running: Callable[[], bool]


class ScanIntake:
    """The window and ego-motion of the node with `settings` onto `geometry`, decoding intensity
    for a five-channel labeller; `odometry_topic` the name the node subscribed. `start`, `close`."""

    def __init__(
        self,
        window: ScanWindow,
        geometry: SensorGeometry,
        settings: PredictorSettings,
        diagnostics: Diagnostics,
        throttle: ReasonThrottle,
        hooks: IntakeHooks,
        intensity: bool = False,
    ) -> None:
        self.window = window
        self.intensity = intensity
        self.geometry = geometry
        self.settings = settings
        self.diagnostics = diagnostics
        self.throttle = throttle
        self.hooks = hooks
        self.odometry_topic = settings.odometry_topic
        self._lock = threading.Lock()  # the window, and the last scan it saw
        self._last_scan: tuple[str, int] | None = None
        self._guess_held = False  # the last registered scan's guess held: speculate on the next
        self._track_handed = False  # a window was handed on since the window last restarted
        self._loss_marks = (0, 0)  # busy drops and transport losses at the last loss reported
        self.odometry: OdometryProcess | None = None
        self.matcher: OdometryMatcher[Waiting] | None = None
        self._matcher_lock = threading.Lock()  # the matcher; scans leave it in order
        if settings.ego_motion == "kiss_icp":
            self.odometry = OdometryProcess(
                voxel_size=settings.kiss_icp_voxel_size,
                point_stride=settings.kiss_icp_point_stride,
            )
        elif settings.ego_motion == "odometry_topic":
            self.matcher = OdometryMatcher(
                extrinsic_matrix(settings.odometry_extrinsic),
                round(settings.odometry_stamp_tolerance * 1e9),
            )
        self._worker: LatestWorker[Waiting] = LatestWorker(
            self._take, hooks.failure, "pcpnet-intake", INTAKE_BACKLOG, weight=_clouds
        )

    def start(self) -> None:
        """Start the intake thread."""
        self._worker.start()

    def close(self) -> None:
        """Stop the intake thread, waiting for a scan in progress, then the odometry process."""
        self._worker.stop()
        if self.odometry is not None:
            self.odometry.close()

    @property
    def pending(self) -> int:
        """Scans and refusals queued or being handled by the intake thread."""
        return self._worker.pending

    @property
    def dropped(self) -> int:
        """Clouds dropped from the intake's full queue (the node starved for seconds): scans,
        and refused clouds merged into one queued item, each counted."""
        return self._worker.replaced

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

    def cloud(self, message: PointCloud2, arrival: float) -> int:
        """A cloud from the subscription (received at `arrival`), decoded and queued, or refused
        (logged, throttled per cause) and queued to be skipped in its turn; never waits. Returns
        its number of points."""
        self.diagnostics.count("received")
        decoded = decode(message, self.settings.max_points, self.intensity)
        if isinstance(decoded, Refusal):
            stamp_ns = messages.nanoseconds(message.header.stamp)
            self.refused(stamp_ns, message.header.frame_id, decoded.reason)
            warning = f"rejected a cloud ({decoded.reason}): {decoded.detail}"
            self.throttle(f"rejected_{decoded.reason}:{decoded.cause}", self.hooks.warn, warning)
        else:
            self.diagnostics.timings.add("decode_ms", (time.perf_counter() - arrival) * 1e3)
            self.scan(decoded, arrival)
        return int(message.height) * int(message.width)

    def scan(self, scan: Scan, arrival: float) -> None:
        """A decoded scan: queued for the intake thread (never waits)."""
        self._worker.put(Waiting(scan.frame_id, scan.stamp_ns, arrival, scan))

    def refused(self, stamp_ns: int, frame_id: str, reason: str) -> None:
        """A cloud the node refused for `reason`: queued behind the scans before it, then
        skipped in the window when it is the stream's next scan (same frame, later stamp), so
        the gap it leaves is not taken for lost scans, and counted as rejected. Clouds refused
        back to back share one place in the queue, so a flood of them never pushes out a scan."""
        marker = Waiting(frame_id, stamp_ns, refused=((stamp_ns, reason),))
        self._worker.put(marker, merge_refusals)

    def odometry_message(self, message: Odometry) -> None:
        """Keep one odometry message; push the waiting scans it releases."""
        self.diagnostics.count("odometry_received")
        with self._matcher_lock:
            assert self.matcher is not None
            self._handle_released(self.matcher.add_odometry(message))

    def _take(self, waiting: Waiting) -> None:
        """The intake thread's step: project one scan (refused when it cannot be), then give it
        its ego-motion and push it; a refused cloud is skipped in its turn."""
        if not self.hooks.running():  # Ctrl-C: the scans still waiting are not handled
            return
        if waiting.scan is None:
            for stamp_ns, reason in waiting.refused:
                self._refused_in_turn(stamp_ns, waiting.frame_id)
                self.diagnostics.reject(reason)
            return
        # KISS-ICP registers the scan in its process while this thread projects it
        registration = None if self.odometry is None else self._start_registration(waiting)
        start = time.perf_counter()
        try:
            projected = project_scan(waiting.scan, self.geometry)
        except RangeImageError as error:
            self._abandon(registration)
            self._reject(waiting, "unprojectable", str(error))
            return
        if not projected.projection.valid.any():
            self._abandon(registration)
            self._reject(waiting, "no_valid_points", "no finite point with a range above 0")
            return
        self.diagnostics.timings.add("projection_ms", (time.perf_counter() - start) * 1e3)
        if self.matcher is not None:
            with self._matcher_lock:
                queued = replace(waiting, scan=None, projected=projected)
                self._handle_released(self.matcher.add_scan(waiting.stamp_ns, queued))
        elif registration is not None:
            self._accept_registered(projected, registration, waiting.arrival)
        else:
            self._accept(projected, None, waiting.arrival, self.settings.odometry_frame)

    def _reject(self, waiting: Waiting, reason: str, detail: str) -> None:
        """Skip in turn, count and log (throttled per reason) a scan the intake cannot use."""
        self._refused_in_turn(waiting.stamp_ns, waiting.frame_id)
        self.diagnostics.reject(reason)
        message = f"rejected a cloud ({reason}): {detail}"
        self.throttle(f"rejected_{reason}", self.hooks.warn, message)

    def _refused_in_turn(self, stamp_ns: int, frame_id: str) -> None:
        """Skip a refused cloud in the window, behind the scans still waiting for odometry."""
        if self.matcher is not None:
            with self._matcher_lock:
                if self.matcher.waiting:
                    queued = Waiting(frame_id, stamp_ns)
                    self._handle_released(self.matcher.add_scan(stamp_ns, queued))
                    return
        self._skip_refused(stamp_ns, frame_id)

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
        self._report_skip(skipped, reason, detail)

    def _report_skip(self, skipped: Arrival, reason: str, detail: str) -> None:
        """Count, warn about and log a scan skipped without ego-motion (`_skip_without_odometry`
        or withdrawn after a failed registration)."""
        if skipped.reset is ResetReason.SCAN_REJECTED:
            skipped = replace(skipped, reset=ResetReason.ODOMETRY_FAILED)
        self.diagnostics.arrival(skipped, kept=False)
        if skipped.duplicate:
            return
        self.diagnostics.reject(reason)
        self.throttle(f"rejected_{reason}", self.hooks.warn, f"skipped a scan ({reason}): {detail}")
        if skipped.reset is not None:
            self._log_reset(skipped)

    def _start_registration(self, waiting: Waiting) -> _Registration:
        """Begin a scan's ego-motion with KISS-ICP: None for a duplicate (the window drops it
        unregistered), the odometry started over first where the track breaks
        (`odometry.track_breaks`); when the intake is behind, the pose extrapolated instead
        (`StreamOdometry.coast`); else the scan submitted to the odometry process."""
        assert self.odometry is not None and waiting.scan is not None
        scan = waiting.scan
        with self._lock:
            last = self._last_scan
            period_ns = self.window.scan_period_ns
        if last == (scan.frame_id, scan.stamp_ns):
            return _Registration(pose=None)
        try:
            if track_breaks(last, scan.frame_id, scan.stamp_ns, period_ns):
                if self.odometry.scans:
                    self.diagnostics.count("odometry_restarts")
                self.odometry.reset()
            elif self.odometry.can_coast and self._behind(waiting.arrival, period_ns):
                self.diagnostics.count("odometry_shed")
                return _Registration(pose=self.odometry.coast())
            guess = self.odometry.guess()
            started = time.perf_counter()
            self.odometry.submit(scan.points)
        except OdometryError as error:
            return _Registration(error=error)
        speculates = guess is not None and self._speculating()
        return _Registration(submitted=started, guess=guess, speculates=speculates)

    def _speculating(self) -> bool:
        """Whether the next scan is predicted at its guess: kiss_icp_speculate, and the guess
        of the last scan registered held (KISS-ICP's first steps on a moving car, a stop or a
        jump break it: a guess refuted costs a network time)."""
        return self.settings.kiss_icp_speculate and self._guess_held

    def _finish_registration(self, registration: _Registration) -> npt.NDArray[np.float64] | None:
        """The pose a registration gave; OdometryError (the track started over) when it failed."""
        assert self.odometry is not None
        if registration.error is not None:
            if self.odometry.scans:  # a scan refused before it reached the odometry
                self.odometry.reset()
            raise registration.error
        if registration.submitted is None:
            return registration.pose
        pose = self.odometry.collect()
        elapsed = time.perf_counter() - registration.submitted
        self.diagnostics.timings.add("odometry_ms", elapsed * 1e3)
        return pose

    def _abandon(self, registration: _Registration | None) -> None:
        """Take (and drop) the answer of a registration whose scan the window refuses: the
        track goes on past it, as past a lost scan."""
        if registration is not None and registration.submitted is not None:
            assert self.odometry is not None
            with contextlib.suppress(OdometryError):
                self.odometry.collect()

    def _accept_registered(
        self, projected: ProjectedScan, registration: _Registration, arrival: float
    ) -> None:
        """Push a scan with the pose its registration gave; skipped without one. Speculating
        on it: `_accept_speculated`."""
        guess = registration.guess
        if registration.speculates and guess is not None:
            self._accept_speculated(projected, registration, guess, arrival)
            return
        scan = projected.scan
        try:
            pose = self._finish_registration(registration)
        except OdometryError as error:
            self._guess_held = False
            self.diagnostics.count("odometry_restarts")
            self._skip_without_odometry(scan.stamp_ns, scan.frame_id, ODOMETRY_FAILED, str(error))
            return
        if registration.submitted is not None:  # a coasted pose is the guess: nothing judged
            self._guess_held = guess is not None and pose is not None and guess_holds(guess, pose)
        self._accept(projected, pose, arrival, self.settings.odometry_frame)
        self._look_ahead(projected, pose)

    def _look_ahead(self, projected: ProjectedScan, pose: npt.NDArray[np.float64] | None) -> None:
        """Tell the node the next scan's guessed pose once a scan is registered, when the node
        will predict the next scan at it (`_speculating`), no newer scan waits (an intake
        behind the stream has no time to prepare the next window) and a core is free for it
        beside the network (`_core_free`)."""
        if pose is None or not self._speculating() or self._worker.waiting or not _core_free():
            return
        assert self.odometry is not None
        guess = self.odometry.guess()
        if guess is not None:
            self.hooks.ahead(projected, pose, guess)

    def _accept_speculated(
        self,
        projected: ProjectedScan,
        registration: _Registration,
        guess: npt.NDArray[np.float64],
        arrival: float,
    ) -> None:
        """Push a scan with its guessed pose and hand its window on at once; once registered,
        settle the guess: the registered pose replaces it in the window (the window predicted
        again where the guess was refuted), or the scan is withdrawn where registration failed."""
        scan = projected.scan
        pushed, speculation = self._speculate(projected, guess, arrival)
        try:
            pose = self._finish_registration(registration)
        except OdometryError as error:
            self._guess_held = False
            self.diagnostics.count("odometry_restarts")
            if speculation is not None:
                speculation.settle(None)
            with self._lock:
                withdrawn = self.window.withdraw_newest(scan.stamp_ns)
            reset = pushed.reset or withdrawn.reset  # a break found when it was pushed counts
            skipped = replace(withdrawn, reset=reset, lost=pushed.lost)
            self._report_skip(skipped, ODOMETRY_FAILED, str(error))
            return
        assert pose is not None  # a submitted scan's registration gives one
        with self._lock:
            self.window.correct_newest_pose(scan.stamp_ns, pose)
            window = self.window.window()
        self._report_push(pushed)
        held = guess_holds(guess, pose) if speculation is None else speculation.settle(pose)
        self._guess_held = held
        if not held and speculation is not None and window is not None:
            self._hand(window, arrival, None)  # the guess was wrong: predicted again
        self.hooks.pose(scan.stamp_ns, self.settings.odometry_frame, scan.frame_id, pose)
        self._look_ahead(projected, pose)

    def _speculate(
        self, projected: ProjectedScan, guess: npt.NDArray[np.float64], arrival: float
    ) -> tuple[Arrival, Speculation | None]:
        """Push a scan with its guessed pose and hand its window on, if full, with the
        Speculation that will judge the guess; what pushing did (reported once registered)."""
        scan = projected.scan
        with self._lock:
            pushed = self.window.push_scan(projected, pose=guess)
            window = self.window.window()
            self._last_scan = (scan.frame_id, scan.stamp_ns)
        if window is None:
            self._track_handed = False
            return pushed, None
        speculation = Speculation(guess)
        if not self._hand(window, arrival, speculation):
            return pushed, None
        self.diagnostics.count("speculated")
        return pushed, speculation

    def _hand(self, window: Window, arrival: float, speculation: Speculation | None) -> bool:
        """Hand a full window to the node unless it is superseded (counted); whether it was."""
        if self._superseded(window):
            self.diagnostics.count("superseded")
            return False
        self._track_handed = True
        self.hooks.window(window, arrival, speculation)
        return True

    def _superseded(self, window: Window) -> bool:
        """Whether the stream's next scan waits already and its window will be handed on
        without waiting for ego-motion (none, or predicted at its guess): it replaces this
        one a projection later (the node predicts from the newest window only; handed to an
        idle network, this one would hold the newer a network time). Never the first window
        since the window restarted (a forecast now rather than none; the demo and a short
        stream score it), and not for a next scan that waits for KISS-ICP or an odometry
        message: the network would idle meanwhile."""
        if not self._track_handed or self.matcher is not None:
            return False
        if self.odometry is not None and not self._speculating():
            return False
        with self._lock:
            period_ns = self.window.scan_period_ns or round(DEFAULT_PERIOD_S * 1e9)
            gap_ns = self.window.max_gap_factor * period_ns
        frame_id, stamp_ns = window.frame_id, window.stamp_ns
        return self._worker.any_waiting(
            lambda waiting: (
                waiting.scan is not None
                and waiting.frame_id == frame_id
                and 0 < waiting.stamp_ns - stamp_ns <= gap_ns
            )
        )

    def _behind(self, arrival: float, period_ns: int | None) -> bool:
        """Whether the intake is behind the stream: newer scans wait, and this one arrived more
        than SHED_AFTER_PERIODS scan periods (`period_ns`, None: DEFAULT_PERIOD_S) ago."""
        if not self._worker.waiting:
            return False
        period_s = period_ns / 1e9 if period_ns else DEFAULT_PERIOD_S
        return time.perf_counter() - arrival > SHED_AFTER_PERIODS * period_s

    def _handle_released(self, released: list[Released[Waiting]]) -> None:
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
                frame_id, missing = waiting.frame_id, ODOMETRY_MISSING
                self._skip_without_odometry(item.stamp_ns, frame_id, missing, detail)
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
        self._report_push(pushed, scan.stamp_ns)
        if pushed.duplicate:
            return
        if window is None:
            self._track_handed = False
        else:
            self._hand(window, arrival, None)
        if pose is not None:
            self.hooks.pose(scan.stamp_ns, odometry_frame, scan.frame_id, pose)

    def _report_push(self, pushed: Arrival, stamp_ns: int = 0) -> None:
        """Count what pushing a scan did; warn of a duplicate (stamp `stamp_ns`), log a reset."""
        self.diagnostics.arrival(pushed)
        if pushed.duplicate:
            warning = f"dropped a duplicate scan: stamp {stamp_ns} ns again (sent twice?)"
            self.throttle("duplicate", self.hooks.warn, warning)
        elif pushed.reset is not None:
            self._log_reset(pushed)

    def _log_reset(self, pushed: Arrival) -> None:
        """Log a window reset, at most once per reason per warning period."""
        assert pushed.reset is not None
        message = f"window reset: {pushed.reset.value}"
        log = self.hooks.info
        if pushed.reset is ResetReason.ODOMETRY_FAILED:
            log = self.hooks.warn
        elif pushed.reset is ResetReason.SCANS_LOST:
            busy, transport = self.dropped, self.diagnostics.counter("transport_lost")
            cause = loss_cause(busy - self._loss_marks[0], transport - self._loss_marks[1])
            self._loss_marks = (busy, transport)
            message += f"; {pushed.lost} scan(s) lost before this one: {cause}"
            log = self.hooks.warn
        self.throttle(f"reset_{pushed.reset.name}", log, message)
