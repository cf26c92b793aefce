"""A stream of scans as windows of range images: `ScanWindow` keeps the last P range images and
resets itself when the stream breaks (another frame, time going backwards, a gap), saying why
(`ResetReason`) in the `Arrival` of each scan; `project_scan` projects a scan once for it."""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from pcpnet_ros.range_image import Projection, SensorGeometry, project
from pcpnet_ros.scan import Scan
from pcpnet_ros.scan_period import PAUSE_PERIODS, TOO_SOON_FRACTION, PeriodTracker

__all__ = [
    "Arrival",
    "ProjectedScan",
    "ResetReason",
    "ScanWindow",
    "Window",
    "observed_remission",
    "project_scan",
]


class ResetReason(enum.Enum):
    """Why a window dropped its scans."""

    FRAME_CHANGED = "frame_id changed"
    STAMP_BACKWARDS = "stamp went backwards (a bag looped?)"
    SCANS_LOST = "scans missing from the stream (a gap of more than max_gap_factor scan periods)"
    PAUSED = "stream paused or jumped forward (a gap of more than 10 scan periods)"
    SCAN_REJECTED = "a scan of the stream was rejected (see the rejection warning)"
    TOO_SOON = "a scan came far sooner than the scan period (a burst, or the sensor's rate changed)"
    PERIOD_CHANGED = "the stream's scan period changed"
    ODOMETRY_FAILED = (
        "no ego-motion for a scan (odometry failed or jumped, or none matched its stamp)"
    )


@dataclass(frozen=True)
class Arrival:
    """What pushing one scan did: dropped as a duplicate, or kept (after `reset`, having found
    `lost` scans missing before it)."""

    duplicate: bool = False
    reset: ResetReason | None = None
    lost: int = 0


def observed_remission(
    index: npt.NDArray[np.int32], intensity: npt.NDArray[np.floating]
) -> npt.NDArray[np.float32]:
    """Remission image [H, W] of one scan: the intensity of the point that won each pixel
    (`index` of its Projection, -1 where none), 0 where no point did."""
    values = np.append(np.asarray(intensity, dtype=np.float32), np.float32(0.0))
    return np.take(values, index)  # -1 picks the appended 0


@dataclass(frozen=True)
class ProjectedScan:
    """One scan projected once: its Projection and, when its points carry intensity (a 4th
    column), its remission image; what ScanWindow.push_scan takes."""

    scan: Scan
    projection: Projection
    remission: npt.NDArray[np.float32] | None


def project_scan(scan: Scan, geometry: SensorGeometry) -> ProjectedScan:
    """Project `scan` (RangeImageError when it cannot be) and make its remission image."""
    projection = project(scan.points, geometry)
    remission = (
        observed_remission(projection.index, scan.points[:, 3])
        if scan.points.shape[1] > 3
        else None
    )
    return ProjectedScan(scan, projection, remission)


@dataclass(frozen=True)
class Window:
    """P consecutive range images [P, H, W] (oldest first) with the newest scan's stamp and frame;
    `number` counts full windows so a consumer can tell a new window from one already handled.
    Stamps and the scan period are integer nanoseconds: step k of the future is exactly
    `stamp_ns + k * scan_period_ns`. `remission` [H, W] is the newest scan's remission image
    (0 where it had no point) when its source gave one: a five-channel labeller's input.
    `poses` [P, 4, 4] are the past scans' LiDAR poses in one fixed frame (ego-motion: a
    source's poses or odometry) when every scan has one, else None; `xyz` holds each past
    scan's pixel points [H, W, 3] (its Projection.xyz) when pushed with them, else None."""

    ranges: npt.NDArray[np.float32]
    stamp_ns: int
    frame_id: str
    scan_period_ns: int
    number: int
    remission: npt.NDArray[np.float32] | None = None
    poses: npt.NDArray[np.float64] | None = None
    xyz: tuple[npt.NDArray[np.float32], ...] | None = None

    def future_stamp_ns(self, step: int) -> int:
        """Stamp of future step `step` (1..F)."""
        return self.stamp_ns + step * self.scan_period_ns


@dataclass
class ScanWindow:
    """The last `past_steps` range images of one uninterrupted stream of consecutive scans.

    `scan_period` (s) is the sensor's period, or 0 to estimate it from the stamps (PeriodTracker).
    A scan more than `max_gap_factor` periods after the previous one means scans were lost: the
    window restarts from it, so a window only ever holds consecutive scans. A repeated stamp is a
    duplicate and dropped; an earlier stamp, another frame, a rejected scan (`skip`), a scan far
    sooner than the period and a change of the estimated period restart the window.
    """

    past_steps: int
    scan_period: float = 0.0
    max_gap_factor: float = 1.5
    _images: deque[npt.NDArray[np.float32] | None] = field(default_factory=deque, init=False)
    _stamps: deque[int] = field(default_factory=deque, init=False)
    _poses: deque[npt.NDArray[np.float64] | None] = field(default_factory=deque, init=False)
    _xyz: deque[npt.NDArray[np.float32] | None] = field(default_factory=deque, init=False)
    _tracker: PeriodTracker = field(default_factory=PeriodTracker, init=False)
    _frame_id: str | None = field(default=None, init=False)
    _windows: int = field(default=0, init=False)
    _remission: npt.NDArray[np.float32] | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        if self.past_steps < 1:
            raise ValueError(f"past_steps must be >= 1, got {self.past_steps}")
        if self.scan_period < 0:
            raise ValueError(f"scan_period must be >= 0 (0: estimate), got {self.scan_period}")
        self._images = deque(maxlen=self.past_steps)
        self._stamps = deque(maxlen=self.past_steps)
        self._poses = deque(maxlen=self.past_steps)
        self._xyz = deque(maxlen=self.past_steps)

    @property
    def scan_period_ns(self) -> int | None:
        """The configured period, else the estimate from recent spacings (None before any)."""
        if self.scan_period > 0:
            return round(self.scan_period * 1e9)
        return self._tracker.period_ns

    @property
    def doubted_period_ns(self) -> int | None:
        """While every recent spacing is near a multiple of the estimated period: that spacing
        (scans lost, or the sensor slowed; the period is kept: set scan_period to be sure)."""
        return None if self.scan_period > 0 else self._tracker.doubted_ns

    def __len__(self) -> int:
        """The consecutive scans buffered since the last break."""
        count = 0
        for image in reversed(self._images):
            if image is None:
                break
            count += 1
        return count

    @property
    def full(self) -> bool:
        """True once P consecutive scans of one stream are buffered."""
        return len(self) == self.past_steps

    def reset(self) -> None:
        """Forget all buffered scans (the period estimate is kept: the sensor is the same)."""
        self._images.clear()
        self._stamps.clear()
        self._poses.clear()
        self._xyz.clear()
        self._frame_id = None

    def _drop_before(self, index: int) -> None:
        for _ in range(index):
            self._images.popleft()
            self._stamps.popleft()
            self._poses.popleft()
            self._xyz.popleft()

    def _trim_gaps(self) -> Arrival:
        """Drop every buffered scan before the newest gap; a gap found only now (the estimate
        shrank) counts too."""
        period = self.scan_period_ns
        if period is None or period <= 0:
            return Arrival()
        stamps = list(self._stamps)
        for index in range(len(stamps) - 1, 0, -1):
            spacing = stamps[index] - stamps[index - 1]
            if spacing > self.max_gap_factor * period:
                self._drop_before(index)
                periods = spacing / period
                if periods > PAUSE_PERIODS:
                    return Arrival(reset=ResetReason.PAUSED)
                return Arrival(reset=ResetReason.SCANS_LOST, lost=max(1, round(periods) - 1))
        return Arrival()

    def _follow(self, stamp_ns: int, frame_id: str) -> Arrival | None:
        """Check a new stamp against the stream so far: Arrival(duplicate=True) to drop it, an
        Arrival with the reason to restart the window before it, or None to append it."""
        if self._frame_id is None:
            return None
        last = self._stamps[-1]
        if frame_id != self._frame_id:
            return Arrival(reset=ResetReason.FRAME_CHANGED)
        if stamp_ns == last:
            return Arrival(duplicate=True)
        if stamp_ns < last:
            return Arrival(reset=ResetReason.STAMP_BACKWARDS)
        spacing = stamp_ns - last
        period = self._tracker.period_ns
        too_soon = (
            self._tracker.established
            and period is not None
            and spacing < TOO_SOON_FRACTION * period
        )
        changed = self._tracker.add(spacing, self.max_gap_factor)
        if self.scan_period > 0:  # configured: the estimate is kept up only for a later 0
            return None
        if changed:
            return Arrival(reset=ResetReason.PERIOD_CHANGED)
        return Arrival(reset=ResetReason.TOO_SOON) if too_soon else None

    def _append(
        self,
        stamp_ns: int,
        frame_id: str,
        image: npt.NDArray[np.float32] | None,
        reset: Arrival | None,
        pose: npt.NDArray[np.float64] | None = None,
        xyz: npt.NDArray[np.float32] | None = None,
    ) -> Arrival:
        if reset is not None:
            self.reset()
        self._images.append(image)
        self._stamps.append(stamp_ns)
        self._poses.append(pose)
        self._xyz.append(xyz)
        self._frame_id = frame_id
        arrival = reset if reset is not None else self._trim_gaps()
        if self.full:
            self._windows += 1
        return arrival

    def push(
        self,
        stamp_ns: int,
        frame_id: str,
        range_image: npt.NDArray[np.float32],
        remission: npt.NDArray[np.float32] | None = None,
        *,
        pose: npt.NDArray[np.float64] | None = None,
        xyz: npt.NDArray[np.float32] | None = None,
    ) -> Arrival:
        """Append one scan's range image (stamp in integer ns; optionally its remission image,
        kept for the newest scan only, its pose [4, 4] and pixel points [H, W, 3]) unless it is
        a duplicate; resets first when the stream broke. Returns what happened."""
        verdict = self._follow(stamp_ns, frame_id)
        if verdict is not None and verdict.duplicate:
            return verdict
        self._remission = remission
        return self._append(stamp_ns, frame_id, range_image, verdict, pose, xyz)

    def push_scan(
        self, projected: ProjectedScan, pose: npt.NDArray[np.float64] | None = None
    ) -> Arrival:
        """Push a projected scan (see push): its range image, remission image, pixel points,
        stamp, frame and pose (`pose`, else the scan's own, else none)."""
        scan = projected.scan
        return self.push(
            scan.stamp_ns,
            scan.frame_id,
            projected.projection.range,
            projected.remission,
            pose=scan.pose if pose is None else pose,
            xyz=projected.projection.xyz,
        )

    def skip(self, stamp_ns: int, frame_id: str) -> Arrival:
        """A scan of the stream that was rejected: no window spans it, and the spacing to the
        next scan is not taken for lost scans. Returns what happened (a reset for SCAN_REJECTED
        when buffered scans were dropped)."""
        verdict = self._follow(stamp_ns, frame_id)
        if verdict is not None and verdict.duplicate:
            return verdict
        had_scans = len(self) > 0 and verdict is None
        arrival = self._append(stamp_ns, frame_id, None, verdict)
        if arrival.reset is None and had_scans:
            return Arrival(reset=ResetReason.SCAN_REJECTED)
        return arrival

    def correct_newest_pose(self, stamp_ns: int, pose: npt.NDArray[np.float64]) -> None:
        """Give the newest scan (stamp `stamp_ns`) another pose: a pose it was pushed with on
        trust (a guess, its registration still running) now that the true one is known."""
        self._check_newest(stamp_ns)
        self._poses[-1] = pose

    def withdraw_newest(self, stamp_ns: int) -> Arrival:
        """Turn the newest scan (stamp `stamp_ns`) into a rejected one, as `skip` would have:
        no later window spans it (a scan pushed on trust whose registration then failed).
        Returns what happened (a reset for SCAN_REJECTED when scans were buffered before it)."""
        self._check_newest(stamp_ns)
        had_scans = len(self) > 1
        self._images[-1] = self._poses[-1] = self._xyz[-1] = None
        return Arrival(reset=ResetReason.SCAN_REJECTED) if had_scans else Arrival()

    def _check_newest(self, stamp_ns: int) -> None:
        if not self._stamps or self._stamps[-1] != stamp_ns or self._images[-1] is None:
            raise ValueError(f"the newest scan buffered is not stamped {stamp_ns} ns")

    def window(self) -> Window | None:
        """The current full window (a stacked copy), or None while filling."""
        if not self.full or self._frame_id is None:
            return None
        poses = [pose for pose in self._poses if pose is not None]
        xyz = tuple(points for points in self._xyz if points is not None)
        complete = self.past_steps
        return Window(
            ranges=np.stack([image for image in self._images if image is not None]),
            stamp_ns=self._stamps[-1],
            frame_id=self._frame_id,
            scan_period_ns=self.scan_period_ns or 0,
            number=self._windows,
            remission=self._remission,
            poses=np.stack(poses) if len(poses) == complete else None,
            xyz=xyz if len(xyz) == complete else None,
        )
