"""The one core pipeline every consumer shares: scans -> window of range images -> prediction.

`ScanWindow` keeps the last P range images and resets itself when the stream breaks (another frame,
time going backwards, a gap). `Predictor` turns a full window into a `Prediction`: F masked range
images and the points re-projected from them. The node, evaluation, benchmarks and training call
these; none re-implements projection, windowing or re-projection.
"""

from __future__ import annotations

import enum
import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from pcpnet_ros.range_image import EMPTY, SensorGeometry, reproject

__all__ = [
    "Arrival",
    "Prediction",
    "Predictor",
    "RangeModel",
    "ResetReason",
    "ScanWindow",
    "Window",
    "estimate_period_ns",
]


class ResetReason(enum.Enum):
    """Why a window dropped its scans."""

    FRAME_CHANGED = "frame_id changed"
    STAMP_BACKWARDS = "stamp went backwards (a bag looped?)"
    SCANS_LOST = "scans missing from the stream (a gap of more than max_gap_factor scan periods)"
    PAUSED = "stream paused or jumped forward (a gap of more than 10 scan periods)"


PAUSE_PERIODS = 10
"""A gap longer than this many scan periods is a pause (or a jump), not lost scans."""

SPACING_HISTORY = 50
"""How many recent stamp spacings the scan period is estimated from."""


@dataclass(frozen=True)
class Arrival:
    """What pushing one scan did: dropped as a duplicate, or kept (after `reset`, having found
    `lost` scans missing before it)."""

    duplicate: bool = False
    reset: ResetReason | None = None
    lost: int = 0


@dataclass(frozen=True)
class Window:
    """P consecutive range images [P, H, W] (oldest first) with the newest scan's stamp and frame;
    `number` counts full windows so a consumer can tell a new window from one already handled.
    Stamps and the scan period are integer nanoseconds: step k of the future is exactly
    `stamp_ns + k * scan_period_ns`."""

    ranges: npt.NDArray[np.float32]
    stamp_ns: int
    frame_id: str
    scan_period_ns: int
    number: int

    def future_stamp_ns(self, step: int) -> int:
        """Stamp of future step `step` (1..F)."""
        return self.stamp_ns + step * self.scan_period_ns


def estimate_period_ns(spacings: Sequence[int]) -> int | None:
    """The sensor's scan period from recent stamp spacings (ns), robust to lost scans: spacings
    cluster at multiples of the period, so take the median of those within 1.5x of a low
    percentile (a lost scan doubles a spacing; it can never shrink one)."""
    if not spacings:
        return None
    ordered = sorted(spacings)
    floor = ordered[len(ordered) // 10]
    single = [s for s in ordered if s * 2 <= floor * 3]
    return int(np.median(single)) if single else floor


@dataclass
class ScanWindow:
    """The last `past_steps` range images of one uninterrupted stream of consecutive scans.

    `scan_period` (s) is the sensor's period, or 0 to estimate it from the stamps. A scan more than
    `max_gap_factor` periods after the previous one means scans were lost: the window restarts
    from it, so a window only ever holds consecutive scans. A repeated stamp is a duplicate and
    dropped; an earlier stamp or another frame restarts the window.
    """

    past_steps: int
    scan_period: float = 0.0
    max_gap_factor: float = 1.5
    _images: deque[npt.NDArray[np.float32]] = field(default_factory=deque, init=False)
    _stamps: deque[int] = field(default_factory=deque, init=False)
    _spacings: deque[int] = field(default_factory=deque, init=False)
    _frame_id: str | None = field(default=None, init=False)
    _windows: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if self.past_steps < 1:
            raise ValueError(f"past_steps must be >= 1, got {self.past_steps}")
        if self.scan_period < 0:
            raise ValueError(f"scan_period must be >= 0 (0: estimate), got {self.scan_period}")
        self._images = deque(maxlen=self.past_steps)
        self._stamps = deque(maxlen=self.past_steps)
        self._spacings = deque(maxlen=SPACING_HISTORY)

    @property
    def scan_period_ns(self) -> int | None:
        """The configured period, else the estimate from recent spacings (None before any)."""
        if self.scan_period > 0:
            return round(self.scan_period * 1e9)
        return estimate_period_ns(self._spacings)

    def __len__(self) -> int:
        return len(self._images)

    @property
    def full(self) -> bool:
        """True once P consecutive scans of one stream are buffered."""
        return len(self._images) == self.past_steps

    def reset(self) -> None:
        """Forget all buffered scans (the period estimate is kept: the sensor is the same)."""
        self._images.clear()
        self._stamps.clear()
        self._frame_id = None

    def _drop_before(self, index: int) -> None:
        for _ in range(index):
            self._images.popleft()
            self._stamps.popleft()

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

    def push(self, stamp_ns: int, frame_id: str, range_image: npt.NDArray[np.float32]) -> Arrival:
        """Append one scan's range image (stamp in integer ns) unless it is a duplicate; resets
        first when the stream broke. Returns what happened."""
        reason = None
        if self._frame_id is not None:
            last = self._stamps[-1]
            if frame_id != self._frame_id:
                reason = ResetReason.FRAME_CHANGED
            elif stamp_ns == last:
                return Arrival(duplicate=True)
            elif stamp_ns < last:
                reason = ResetReason.STAMP_BACKWARDS
            else:
                self._spacings.append(stamp_ns - last)
        if reason is not None:
            self.reset()
        self._images.append(range_image)
        self._stamps.append(stamp_ns)
        self._frame_id = frame_id
        arrival = Arrival(reset=reason) if reason is not None else self._trim_gaps()
        if self.full:
            self._windows += 1
        return arrival

    def window(self) -> Window | None:
        """The current full window (a stacked copy), or None while filling."""
        if not self.full or self._frame_id is None:
            return None
        return Window(
            ranges=np.stack(self._images),
            stamp_ns=self._stamps[-1],
            frame_id=self._frame_id,
            scan_period_ns=self.scan_period_ns or 0,
            number=self._windows,
        )


class RangeModel(Protocol):
    """What the predictor needs of a model runtime (pcpnet_ros.model.runtime.ModelRuntime)."""

    def predict(
        self, past_range: npt.NDArray[np.float32]
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """[P, H, W] raw ranges -> (range [F, H, W], mask_logits [F, H, W])."""
        ...


@dataclass(frozen=True)
class Prediction:
    """F future steps: range images with rejected pixels set to -1 and the mask; points are
    re-projected on demand, so steps nobody uses cost nothing. `model_seconds` is the forward pass
    alone."""

    range: npt.NDArray[np.float32]
    mask: npt.NDArray[np.bool_]
    geometry: SensorGeometry
    model_seconds: float = 0.0

    @property
    def future_steps(self) -> int:
        """F."""
        return len(self.range)

    def cloud(self, step: int) -> npt.NDArray[np.float32]:
        """x, y, z [N, 3] of the kept pixels of step `step` (0-based)."""
        return reproject(self.range[step], self.geometry)

    @property
    def points(self) -> list[npt.NDArray[np.float32]]:
        """The clouds of all F steps."""
        return [self.cloud(step) for step in range(self.future_steps)]


class Predictor:
    """A model plus the geometry and mask threshold that turn its output into clouds."""

    def __init__(self, model: RangeModel, geometry: SensorGeometry, mask_threshold: float) -> None:
        if not 0.0 < mask_threshold < 1.0:
            raise ValueError(f"mask_threshold must be in (0, 1), got {mask_threshold}")
        self.model = model
        self.geometry = geometry
        self.mask_threshold = mask_threshold
        # sigmoid(logit) >= threshold  <=>  logit >= log(threshold / (1 - threshold))
        self._logit_threshold = math.log(mask_threshold / (1.0 - mask_threshold))

    def predict(self, past_range: npt.NDArray[np.float32]) -> Prediction:
        """Run the model on a window [P, H, W] and mask its output."""
        start = time.perf_counter()
        ranges, logits = self.model.predict(past_range)
        return self.from_output(ranges, logits, time.perf_counter() - start)

    def from_output(
        self,
        ranges: npt.NDArray[np.float32],
        logits: npt.NDArray[np.float32],
        model_seconds: float = 0.0,
    ) -> Prediction:
        """Mask raw model output (range, mask_logits), each [F, H, W]."""
        mask = logits >= self._logit_threshold
        masked = np.where(mask, ranges, np.float32(EMPTY)).astype(np.float32, copy=False)
        return Prediction(masked, mask, self.geometry, model_seconds)
