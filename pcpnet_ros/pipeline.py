"""The one core pipeline every consumer shares: scans -> window of range images -> prediction.

`ScanWindow` keeps the last P range images and resets itself when the stream breaks (another frame,
time going backwards, a gap). `Predictor` turns a full window into a `Prediction`: F masked range
images and the points re-projected from them, and, given a semantic Labeller, their labels
(the network on each predicted image, or once on the newest scan and carried: LABELLINGS). The
node, evaluation, benchmarks and training call these; none re-implements projection, windowing,
re-projection or labelling.
"""

from __future__ import annotations

import enum
import math
import time
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import numpy.typing as npt

from pcpnet_ros.baselines import repeat_last
from pcpnet_ros.labels import learning_map_table, moving_pixels, pixel_labels
from pcpnet_ros.range_image import EMPTY, Projection, SensorGeometry, project, reproject
from pcpnet_ros.scan import Scan
from pcpnet_ros.scan_period import PAUSE_PERIODS, TOO_SOON_FRACTION, PeriodTracker

if TYPE_CHECKING:
    from pcpnet_ros.odometry import StreamOdometry
    from pcpnet_ros.semantics.labelling import Labeller, Labelling

__all__ = [
    "CERTAIN_MASK_LOGIT",
    "LABELLINGS",
    "STANDING_STEP",
    "Arrival",
    "EvaluationWindow",
    "ModelOutput",
    "Prediction",
    "Predictor",
    "ProjectedScan",
    "RangeModel",
    "ResetReason",
    "ScanWindow",
    "Window",
    "certain_logits",
    "evaluation_windows",
    "label_image",
    "observed_remission",
    "project_scan",
    "scan_channels",
]


LABELLINGS = ("predicted", "carried")
"""How a Predictor labels a prediction: the segmentation network on each predicted range image
(the paper's way), or once on the newest observed scan, its labels carried to the predicted
pixels that come from it (semantics.carry)."""

STANDING_STEP = 0.1
"""Metres (1 m/s at 10 Hz): a conditioned model's window whose last step moved the sensor less
is a standing (or creeping) sensor's, predicted as its newest scan repeated without the network:
below it repeat-last beat the default network on the validation drive with a stop (README,
"A standing sensor")."""

CERTAIN_MASK_LOGIT = 100.0
"""The mask logit of a pixel a hand-made prediction is certain of (+ hit, - empty); torch's
binary cross-entropy clamps log p at -100 the same way."""


def certain_logits(images: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    """The mask logits of a hand-made prediction's range images (-1 empty): certain
    (+-CERTAIN_MASK_LOGIT) of every pixel, hit where it has a range."""
    return np.where(images > 0, np.float32(CERTAIN_MASK_LOGIT), np.float32(-CERTAIN_MASK_LOGIT))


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


class RangeModel(Protocol):
    """What the predictor needs of a model runtime (pcpnet_ros.model.runtime.ModelRuntime)."""

    def predict(
        self,
        past_range: npt.NDArray[np.float32],
        prior: npt.NDArray[np.float32] | None = None,
        motion: float | None = None,
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """[P, H, W] raw ranges (and a model with a prior: its images [F, H, W]; with
        motion_input: the step's motion, metres) -> (range [F, H, W], mask_logits [F, H, W])."""
        ...


@dataclass(frozen=True)
class ModelOutput:
    """A window's F steps before masking: range and mask logits [F, H, W], the seconds the
    network and the prior took, and whether the window was a standing sensor's (the newest scan
    repeated with certain logits, no network call: STANDING_STEP)."""

    range: npt.NDArray[np.float32]
    mask_logits: npt.NDArray[np.float32]
    model_seconds: float = 0.0
    prior_seconds: float = 0.0
    standing: bool = False


@dataclass(frozen=True)
class Prediction:
    """F future steps: range images with rejected pixels set to -1 and the mask; points are
    re-projected on demand, so steps nobody uses cost nothing. `model_seconds` is the forward pass
    alone, `prior_seconds` the rendering of a conditioned model's prior; `semantics` the labelled
    steps when the Predictor has a labeller; `standing` when the sensor stood (STANDING_STEP)."""

    range: npt.NDArray[np.float32]
    mask: npt.NDArray[np.bool_]
    geometry: SensorGeometry
    model_seconds: float = 0.0
    semantics: Labelling | None = None
    prior_seconds: float = 0.0
    standing: bool = False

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
    """A model plus the geometry and mask threshold that turn its output into clouds, and
    optionally a semantic labeller of its predictions. `prior_steps` is F for a model
    conditioned on ego-motion (each window's rigid-world prior is rendered for it), else 0;
    `motion_input` gives such a model the step's motion too; `standing_step` (metres, 0: never)
    is the step below which such a model's window is a standing sensor's (STANDING_STEP);
    `labelling` (of LABELLINGS) is how `label_window` labels."""

    def __init__(
        self,
        model: RangeModel,
        geometry: SensorGeometry,
        mask_threshold: float,
        labeller: Labeller | None = None,
        prior_steps: int = 0,
        labelling: str = "predicted",
        motion_input: bool = False,
        standing_step: float = STANDING_STEP,
    ) -> None:
        if not 0.0 < mask_threshold < 1.0:
            raise ValueError(f"mask_threshold must be in (0, 1), got {mask_threshold}")
        if labelling not in LABELLINGS:
            raise ValueError(f"labelling must be one of {', '.join(LABELLINGS)}, got {labelling!r}")
        if not standing_step >= 0.0:
            raise ValueError(f"standing_step must be >= 0 metres, got {standing_step}")
        self.model = model
        self.geometry = geometry
        self.mask_threshold = mask_threshold
        self.labeller = labeller
        self.prior_steps = prior_steps
        self.motion_input = motion_input
        self.standing_step = standing_step
        self.labelling = labelling
        # sigmoid(logit) >= threshold  <=>  logit >= log(threshold / (1 - threshold))
        self._logit_threshold = math.log(mask_threshold / (1.0 - mask_threshold))

    def predict(
        self,
        past_range: npt.NDArray[np.float32],
        remission: npt.NDArray[np.float32] | None = None,
        label_steps: Sequence[int] | None = None,
        prior: npt.NDArray[np.float32] | None = None,
        motion: float | None = None,
    ) -> Prediction:
        """Run the model on a window [P, H, W] (with a prior's images [F, H, W] and the step's
        motion for a model that takes them) and mask its output; with a labeller, label
        `label_steps` (0-based; default all, empty: none) given the newest scan's remission."""
        start = time.perf_counter()
        ranges, logits = self.model.predict(past_range, prior, motion)
        prediction = self.from_output(ranges, logits, time.perf_counter() - start)
        return self.label(prediction, remission, label_steps)

    def label(
        self,
        prediction: Prediction,
        remission: npt.NDArray[np.float32] | None = None,
        steps: Sequence[int] | None = None,
    ) -> Prediction:
        """The prediction with `steps` (0-based; default all, empty: none) labelled by the
        labeller, given the newest scan's remission; unchanged without a labeller. A stage of
        its own: the node publishes the clouds first and labels the newest prediction later."""
        if self.labeller is None or (steps is not None and not steps):
            return prediction
        semantics = self.labeller.label(prediction.range, steps, remission)
        return replace(prediction, semantics=semantics)

    def label_window(
        self, prediction: Prediction, window: Window, steps: Sequence[int] | None = None
    ) -> Prediction:
        """The prediction made from `window` with `steps` labelled the Predictor's way:
        `label` (its newest scan's remission) or `carry_labels`."""
        if self.labelling == "carried":
            return self.carry_labels(prediction, window, steps)
        return self.label(prediction, window.remission, steps)

    def carry_labels(
        self, prediction: Prediction, window: Window, steps: Sequence[int] | None = None
    ) -> Prediction:
        """The prediction made from `window` with `steps` (0-based; default all, empty: none)
        labelled in one network call: the newest scan labelled with its own points and
        remission, its labels carried along the window's last motion (identity without poses);
        unchanged without a labeller."""
        if self.labeller is None or (steps is not None and not steps):
            return prediction
        from pcpnet_ros.semantics.carry import carry_window

        semantics = carry_window(self.labeller, window, prediction.range, steps)
        return replace(prediction, semantics=semantics)

    def prior(self, window: Window) -> npt.NDArray[np.float32] | None:
        """The window's rigid-world prior [F, H, W] when the model has one, else None;
        prior.PriorError when the window has no ego-motion."""
        if not self.prior_steps:
            return None
        from pcpnet_ros.prior import rigid_prior

        return rigid_prior(window, self.prior_steps, self.geometry)

    def motion(self, window: Window) -> float | None:
        """The window's step motion (metres) when the model takes it, else None;
        prior.PriorError when the window has no ego-motion."""
        if not self.motion_input:
            return None
        from pcpnet_ros.prior import step_motion

        return step_motion(window)

    def standing(self, window: Window) -> bool:
        """Whether the window is a standing sensor's: a model conditioned on ego-motion, and a
        last step shorter than standing_step; prior.PriorError when the window has no poses."""
        if not self.prior_steps or not self.standing_step:
            return False
        from pcpnet_ros.prior import step_motion

        return step_motion(window) < self.standing_step

    def output_window(self, window: Window) -> ModelOutput:
        """A full window's F steps before masking: for a standing sensor its newest range image
        repeated with certain logits; else the model on its ranges and, for a model with a prior,
        the prior rendered from its poses and pixel points (and with motion_input, the step's
        motion)."""
        if self.standing(window):
            newest = repeat_last(window.ranges, self.prior_steps)
            return ModelOutput(newest, certain_logits(newest), standing=True)
        start = time.perf_counter()
        prior = self.prior(window)
        rendered = time.perf_counter() - start
        motion = self.motion(window)
        start = time.perf_counter()
        ranges, logits = self.model.predict(window.ranges, prior, motion)
        return ModelOutput(ranges, logits, time.perf_counter() - start, rendered)

    def predict_window(
        self, window: Window, label_steps: Sequence[int] | None = None
    ) -> Prediction:
        """`predict` on a full window (`output_window`: a standing sensor's newest scan, else the
        model with the window's prior and step motion as it needs them), masked and labelled."""
        output = self.output_window(window)
        prediction = replace(
            self.from_output(output.range, output.mask_logits, output.model_seconds),
            prior_seconds=output.prior_seconds,
            standing=output.standing,
        )
        return self.label(prediction, window.remission, label_steps)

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


_LEARNING_MAP = learning_map_table()


def label_image(
    index: npt.NDArray[np.int32], labels: npt.NDArray[np.uint32]
) -> npt.NDArray[np.uint8]:
    """Training-class image [H, W] of one scan, as the reference builds its target labels: the
    SemanticKITTI label (lower 16 bits) of the point that won each pixel (`index` of its
    Projection, -1 where none) through learning_map; 0 (unlabeled) where no point won and for
    raw ids SemanticKITTI lacks."""
    return _classes(pixel_labels(index, labels))


def _classes(raw: npt.NDArray[np.uint32]) -> npt.NDArray[np.uint8]:
    """Training classes of the raw ids of `labels.pixel_labels`."""
    return _LEARNING_MAP[raw].astype(np.uint8)


def scan_channels(
    projection: Projection, remission: npt.NDArray[np.float32] | None
) -> npt.NDArray[np.float32]:
    """A true scan as a five-channel RangeNet++ sees it [5, H, W], as lidar-bonnetal projects it:
    range, the winning point's own x, y, z and its remission (0 without one), -1 where empty."""
    channels = np.empty((5, *projection.range.shape), dtype=np.float32)
    channels[0] = projection.range
    channels[1:4] = projection.xyz.transpose(2, 0, 1)
    channels[4] = 0.0 if remission is None else remission
    channels[4][~projection.valid] = EMPTY
    return channels


@dataclass(frozen=True)
class EvaluationWindow:
    """A full window and the F scans that really came next, all P + F consecutive in the source.

    `indices` are the source indices of the P past then the F future scans; `past` is the Window
    a predictor sees and `past_points` its scans' points [N_i, >=3] (for constant velocity);
    `future_range` holds the true future range images [F, H, W] and `future_points` their
    re-projected pixels [M_k, 3], the truth treated as a prediction is; `poses` [P + F, 4, 4]
    are the scans' poses in one frame when every one of them has one (the source's, or with
    `odometry` true the stream odometry's), else None; `past.poses` those of the P past scans.
    `future_labels` [F, H, W]
    (label_image of each future scan) and `future_movers` [F, H, W] (its pixels whose winning
    point has a moving class) when every future scan has labels; `future_channels`
    [F, 5, H, W] (scan_channels, for a labelling network) when asked for and some future scan
    has no labels.
    """

    indices: tuple[int, ...]
    past: Window
    past_points: tuple[npt.NDArray[np.float32], ...]
    future_range: npt.NDArray[np.float32]
    future_points: tuple[npt.NDArray[np.float32], ...]
    poses: npt.NDArray[np.float64] | None
    future_labels: npt.NDArray[np.uint8] | None = None
    future_movers: npt.NDArray[np.bool_] | None = None
    future_channels: npt.NDArray[np.float32] | None = None
    odometry: bool = False

    @property
    def past_poses(self) -> npt.NDArray[np.float64] | None:
        """Poses [P, 4, 4] of the past scans in one frame (what a predictor sees), or None."""
        return self.past.poses


@dataclass(frozen=True)
class _Entry:
    """One accepted scan of the current run, with the window that ended at it (None if not full),
    its label image and mover pixels when it has labels and its channels when asked for and it
    has none; `frame`
    numbers the odometry run its pose comes from (-1: the source's pose, or none)."""

    index: int
    points: npt.NDArray[np.float32]
    pose: npt.NDArray[np.float64] | None
    range: npt.NDArray[np.float32]
    truth: npt.NDArray[np.float32]
    window: Window | None
    labels: npt.NDArray[np.uint8] | None
    movers: npt.NDArray[np.bool_] | None
    channels: npt.NDArray[np.float32] | None
    frame: int = -1


def _stacked(images: list[npt.NDArray[Any] | None]) -> npt.NDArray[Any] | None:
    """The images stacked, or None unless every one is there."""
    present = [image for image in images if image is not None]
    return np.stack(present) if present and len(present) == len(images) else None


def _poses(entries: list[_Entry]) -> npt.NDArray[np.float64] | None:
    """The entries' poses stacked when each has one and all are in one frame, else None."""
    poses = [entry.pose for entry in entries if entry.pose is not None]
    frames = {entry.frame for entry in entries}
    return np.stack(poses) if len(poses) == len(entries) and len(frames) == 1 else None


def evaluation_windows(
    scans: Iterable[Scan],
    past_steps: int,
    future_steps: int,
    geometry: SensorGeometry,
    scan_period: float = 0.0,
    max_gap_factor: float = 1.5,
    channels: bool = False,
    odometry: StreamOdometry | None = None,
) -> Iterator[EvaluationWindow]:
    """Every window of `scans` (in order, each projected once) whose next `future_steps` scans
    arrive without resetting the ScanWindow(past_steps, scan_period, max_gap_factor), in order;
    duplicates are dropped as the ScanWindow drops them, so a window never spans a reset. With
    `channels`, windows whose future scans lack labels carry `future_channels`. With `odometry`,
    each accepted scan without a pose of its own is registered once, in order, the odometry
    starting over where the node's does (`odometry.track_breaks`); windows wholly inside one
    odometry run get its poses (a scan it fails on has none)."""
    from pcpnet_ros.odometry import OdometryError, track_breaks

    scan_window = ScanWindow(past_steps, scan_period, max_gap_factor)
    run: deque[_Entry] = deque(maxlen=past_steps + future_steps)
    frame = 0  # the odometry run: a new one after every start-over
    registered: tuple[str, int] | None = None  # the last scan registered
    for index, scan in enumerate(scans):
        projected = project_scan(scan, geometry)
        projection, remission = projected.projection, projected.remission
        image = projection.range
        period_ns = scan_window.scan_period_ns
        arrival = scan_window.push_scan(projected)
        if arrival.duplicate:
            continue
        if arrival.reset is not None:  # the window kept only its newest scans: so does the run
            for _ in range(len(run) - len(scan_window) + 1):
                run.popleft()
        truth = reproject(image, geometry)
        raw = None if scan.labels is None else pixel_labels(projection.index, scan.labels)
        labels = None if raw is None else _classes(raw)
        movers = None if raw is None else moving_pixels(raw)
        inputs = scan_channels(projection, remission) if channels and labels is None else None
        window = scan_window.window()
        pose, pose_frame = scan.pose, -1
        if odometry is not None and pose is None:
            if odometry.scans and track_breaks(registered, scan.frame_id, scan.stamp_ns, period_ns):
                odometry.reset()
                frame += 1
            registered = (scan.frame_id, scan.stamp_ns)
            try:
                pose, pose_frame = odometry.register(scan.points), frame
            except OdometryError:  # it reset itself: the next scan starts a new run
                frame += 1
        entry = _Entry(
            index, scan.points, pose, image, truth, window, labels, movers, inputs, pose_frame
        )
        run.append(entry)
        if len(run) == run.maxlen:
            past, future = list(run)[:past_steps], list(run)[past_steps:]
            last = past[-1].window
            assert last is not None  # the run's first P scans filled the window
            past_poses = _poses(past)
            from_odometry = past_poses is not None and past[0].frame >= 0
            yield EvaluationWindow(
                indices=tuple(entry.index for entry in run),
                past=replace(last, poses=past_poses) if from_odometry else last,
                past_points=tuple(entry.points for entry in past),
                future_range=np.stack([entry.range for entry in future]),
                future_points=tuple(entry.truth for entry in future),
                poses=_poses(list(run)),
                future_labels=_stacked([entry.labels for entry in future]),
                future_movers=_stacked([entry.movers for entry in future]),
                future_channels=_stacked([entry.channels for entry in future]),
                odometry=from_odometry,
            )
