"""The one core pipeline every consumer shares: scans -> window of range images -> prediction.

`ScanWindow` keeps the last P range images and resets itself when the stream breaks (another frame,
time going backwards, a gap). `Predictor` turns a full window into a `Prediction`: F masked range
images and the points re-projected from them. The node, evaluation, benchmarks and training call
these; none re-implements projection, windowing or re-projection.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from pcpnet_ros.range_image import EMPTY, SensorGeometry, reproject

__all__ = ["Prediction", "Predictor", "RangeModel", "ResetReason", "ScanWindow", "Window"]


class ResetReason(enum.Enum):
    """Why a window dropped its scans."""

    FRAME_CHANGED = "frame_id changed"
    STAMP_BACKWARDS = "stamp went backwards (a bag looped?)"
    GAP = "gap in stamps larger than max_gap_factor * scan_period"


@dataclass(frozen=True)
class Window:
    """P consecutive range images [P, H, W] (oldest first) with the newest scan's stamp and frame;
    `number` counts full windows so a consumer can tell a new window from one already handled."""

    ranges: npt.NDArray[np.float32]
    stamp: float
    frame_id: str
    scan_period: float
    number: int


@dataclass
class ScanWindow:
    """The last `past_steps` range images of one uninterrupted stream."""

    past_steps: int
    fallback_scan_period: float = 0.1
    max_gap_factor: float = 3.0
    _images: deque[npt.NDArray[np.float32]] = field(default_factory=deque, init=False)
    _stamps: deque[float] = field(default_factory=deque, init=False)
    _frame_id: str | None = field(default=None, init=False)
    _windows: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        if self.past_steps < 1:
            raise ValueError(f"past_steps must be >= 1, got {self.past_steps}")
        self._images = deque(maxlen=self.past_steps)
        self._stamps = deque(maxlen=self.past_steps)

    @property
    def scan_period(self) -> float:
        """Median spacing of the buffered stamps, or the fallback before two scans arrived."""
        if len(self._stamps) < 2:
            return self.fallback_scan_period
        spacing = float(np.median(np.diff(np.asarray(self._stamps))))
        return spacing if spacing > 0 else self.fallback_scan_period

    def __len__(self) -> int:
        return len(self._images)

    @property
    def full(self) -> bool:
        """True once P scans of one stream are buffered."""
        return len(self._images) == self.past_steps

    def reset(self) -> None:
        """Forget all buffered scans."""
        self._images.clear()
        self._stamps.clear()
        self._frame_id = None

    def _break_in_stream(self, stamp: float, frame_id: str) -> ResetReason | None:
        if self._frame_id is None:
            return None
        if frame_id != self._frame_id:
            return ResetReason.FRAME_CHANGED
        last = self._stamps[-1]
        if stamp <= last:
            return ResetReason.STAMP_BACKWARDS
        if stamp - last > self.max_gap_factor * self.scan_period:
            return ResetReason.GAP
        return None

    def push(
        self, stamp: float, frame_id: str, range_image: npt.NDArray[np.float32]
    ) -> ResetReason | None:
        """Append one scan's range image; first resets (and returns why) if the stream broke."""
        reason = self._break_in_stream(stamp, frame_id)
        if reason is not None:
            self.reset()
        self._images.append(range_image)
        self._stamps.append(stamp)
        self._frame_id = frame_id
        if self.full:
            self._windows += 1
        return reason

    def window(self) -> Window | None:
        """The current full window (a stacked copy), or None while filling."""
        if not self.full or self._frame_id is None:
            return None
        return Window(
            ranges=np.stack(self._images),
            stamp=self._stamps[-1],
            frame_id=self._frame_id,
            scan_period=self.scan_period,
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
    """F future steps: range images with rejected pixels set to -1, the mask, and the points."""

    range: npt.NDArray[np.float32]
    mask: npt.NDArray[np.bool_]
    points: Sequence[npt.NDArray[np.float32]]

    @property
    def future_steps(self) -> int:
        """F."""
        return len(self.range)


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
        """Run the model on a window [P, H, W] and re-project every step's kept pixels."""
        ranges, logits = self.model.predict(past_range)
        return self.from_output(ranges, logits)

    def from_output(
        self, ranges: npt.NDArray[np.float32], logits: npt.NDArray[np.float32]
    ) -> Prediction:
        """Mask and re-project raw model output (range, mask_logits), each [F, H, W]."""
        mask = logits >= self._logit_threshold
        masked = np.where(mask, ranges, np.float32(EMPTY)).astype(np.float32, copy=False)
        points = [reproject(step, self.geometry) for step in masked]
        return Prediction(range=masked, mask=mask, points=points)
