"""A window's prediction: `Predictor` turns a full Window into a `Prediction`, F masked range
images and the points re-projected from them, and, given a semantic Labeller, their labels (the
network on each predicted image, or once on the newest scan and carried: LABELLINGS).
`model_predictor` is the predictor of a model file as its metadata asks (its prior, its motion
input); the node, `evaluate` and the benchmarks use it."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from pcpnet_ros.baselines import repeat_last
from pcpnet_ros.prior import (
    RenderedAhead,
    aligned_past,
    mover_pixels,
    prior_images,
    render_ahead,
    step_motion,
)
from pcpnet_ros.range_image import EMPTY, SensorGeometry, reproject
from pcpnet_ros.semantics.carry import carry_window
from pcpnet_ros.tracking import find_movers
from pcpnet_ros.window import Window

if TYPE_CHECKING:
    from pcpnet_ros.model.runtime import ModelRuntime
    from pcpnet_ros.semantics.labelling import Labeller, Labelling

__all__ = [
    "CERTAIN_MASK_LOGIT",
    "LABELLINGS",
    "STANDING_STEP",
    "ModelInputs",
    "ModelOutput",
    "Prediction",
    "Predictor",
    "RangeModel",
    "certain_logits",
    "model_predictor",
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


class RangeModel(Protocol):
    """What the predictor needs of a model runtime (pcpnet_ros.model.runtime.ModelRuntime)."""

    def predict(
        self,
        past_range: npt.NDArray[np.float32],
        prior: npt.NDArray[np.float32] | None = None,
        motion: float | None = None,
        aligned: npt.NDArray[np.float32] | None = None,
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """[P, H, W] raw ranges (and a model with a prior: its images [F, H, W]; with
        motion_input: the step's motion, metres; with aligned_input: the aligned past
        [P, H, W]) -> (range [F, H, W], mask_logits [F, H, W])."""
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
class ModelInputs:
    """A full window and what the network takes beside its ranges (`Predictor.inputs`): the
    prior [F, H, W], the aligned past [P, H, W] and the step's motion where the model takes
    them, the seconds their rendering took (of them `tracking_seconds` the moving world's
    tracker, 0 where it did not run), and whether the window is a standing sensor's (then
    nothing is rendered: STANDING_STEP)."""

    window: Window
    prior: npt.NDArray[np.float32] | None = None
    aligned: npt.NDArray[np.float32] | None = None
    motion: float | None = None
    prior_seconds: float = 0.0
    standing: bool = False
    tracking_seconds: float = 0.0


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
    conditioned on ego-motion (each window's `prior`, of prior.PRIORS, is rendered for it),
    else 0; `motion_input` gives such a model the step's motion too, `aligned_input` its past
    scans in the newest scan's frame (prior.aligned_past); `standing_step` (metres, 0: never)
    is the step below which such a model's window is a standing sensor's (STANDING_STEP);
    `labelling` (of LABELLINGS) is how `label_window` labels; `render_threads` how many
    threads render the prior (the node's two cores; evaluate and train run one per worker)."""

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
        aligned_input: bool = False,
        render_threads: int = 1,
        prior: str = "rigid_world",
    ) -> None:
        if not 0.0 < mask_threshold < 1.0:
            raise ValueError(f"mask_threshold must be in (0, 1), got {mask_threshold}")
        if labelling not in LABELLINGS:
            raise ValueError(f"labelling must be one of {', '.join(LABELLINGS)}, got {labelling!r}")
        if not standing_step >= 0.0:
            raise ValueError(f"standing_step must be >= 0 metres, got {standing_step}")
        if render_threads < 1:
            raise ValueError(f"render_threads must be >= 1, got {render_threads}")
        self.model = model
        self.geometry = geometry
        self.mask_threshold = mask_threshold
        self.labeller = labeller
        self.prior_steps = prior_steps
        self.prior_name = prior
        self._movers_found: tuple[npt.NDArray[np.float32], npt.NDArray[np.bool_]] | None = None
        """The newest scan's pixel points of the last moving prior and its movers' pixels."""
        self.motion_input = motion_input
        self.aligned_input = aligned_input
        self.standing_step = standing_step
        self.labelling = labelling
        self.render_threads = render_threads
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
        semantics = carry_window(self.labeller, window, prediction.range, steps)
        return replace(prediction, semantics=semantics)

    def prior(
        self,
        window: Window,
        threads: int | None = None,
        ahead: RenderedAhead | None = None,
        track_movers: bool = True,
    ) -> npt.NDArray[np.float32] | None:
        """The window's prior [F, H, W] when the model has one (rendered on
        `threads`, default render_threads, a scan rendered `ahead` taken from it; the moving
        world without `track_movers` is the rigid world: no tracker run), else None;
        prior.PriorError when the window has no ego-motion."""
        return self._timed_prior(window, threads, ahead, track_movers)[0]

    def _timed_prior(
        self, window: Window, threads: int | None, ahead: RenderedAhead | None, track: bool
    ) -> tuple[npt.NDArray[np.float32] | None, float]:
        """`prior` and the seconds its tracker took (0 where none ran)."""
        if not self.prior_steps:
            return None, 0.0
        threads = self.render_threads if threads is None else threads
        movers, tracking = None, 0.0
        if self.prior_name == "moving_world":
            start = time.perf_counter()
            movers = find_movers(window, self.geometry) if track else []
            tracking = time.perf_counter() - start if track else 0.0
            if window.xyz is not None:  # what render_ahead leaves out of this scan
                self._movers_found = (window.xyz[-1], mover_pixels(movers, self.geometry))
        images = prior_images(
            self.prior_name, window, self.prior_steps, self.geometry, threads, ahead, movers
        )
        return images, tracking

    def render_ahead(
        self,
        range_image: npt.NDArray[np.float32],
        xyz: npt.NDArray[np.float32],
        pose: npt.NDArray[np.float64],
        guess: npt.NDArray[np.float64],
    ) -> RenderedAhead | None:
        """A scan's share of the next window's prior, that window's newest scan at `guess`
        (`prior.render_ahead`), when the model has a prior, else None. For the moving world,
        without the movers the window it was newest in found in it (None where that window's
        prior has not been rendered: the next window renders the scan itself)."""
        if not self.prior_steps:
            return None
        left_out = None
        if self.prior_name == "moving_world":
            found = self._movers_found
            if found is None or found[0] is not xyz:
                return None
            left_out = found[1]
        return render_ahead(
            range_image, xyz, pose, guess, self.prior_steps, self.geometry, left_out
        )

    def aligned(self, window: Window) -> npt.NDArray[np.float32] | None:
        """The window's past scans in its newest scan's frame [P, H, W] when the model takes
        them, else None; prior.PriorError when the window has no ego-motion."""
        if not self.aligned_input:
            return None
        return aligned_past(window, self.geometry)

    def motion(self, window: Window) -> float | None:
        """The window's step motion (metres) when the model takes it, else None;
        prior.PriorError when the window has no ego-motion."""
        if not self.motion_input:
            return None
        return step_motion(window)

    def standing(self, window: Window) -> bool:
        """Whether the window is a standing sensor's: a model conditioned on ego-motion, and a
        last step shorter than standing_step; prior.PriorError when the window has no poses."""
        if not self.prior_steps or not self.standing_step:
            return False
        return step_motion(window) < self.standing_step

    def inputs(
        self,
        window: Window,
        render_threads: int | None = None,
        ahead: RenderedAhead | None = None,
        track_movers: bool = True,
    ) -> ModelInputs:
        """What the network takes beside a full window's ranges, rendered from its poses and
        pixel points as the model asks (prior on `render_threads`, default the Predictor's, a
        scan rendered `ahead` taken from it, the moving world's movers tracked unless not
        `track_movers`; aligned past; step motion; nothing for a standing sensor's window): a
        stage of its own, so the node can render a window at a guessed pose on fewer threads
        while KISS-ICP registers it, and shed the tracker when it is late; prior.PriorError
        when the window has no ego-motion."""
        if self.standing(window):
            return ModelInputs(window, standing=True)
        start = time.perf_counter()
        prior, tracking = self._timed_prior(window, render_threads, ahead, track_movers)
        aligned = self.aligned(window)
        rendered = time.perf_counter() - start
        motion = self.motion(window)
        return ModelInputs(window, prior, aligned, motion, rendered, tracking_seconds=tracking)

    def output_window(self, window: Window) -> ModelOutput:
        """A full window's F steps before masking (`output` of its `inputs`)."""
        return self.output(self.inputs(window))

    def output(self, inputs: ModelInputs) -> ModelOutput:
        """A window's F steps before masking: for a standing sensor its newest range image
        repeated with certain logits; else the model on its ranges and `inputs`."""
        ranges = inputs.window.ranges
        if inputs.standing:
            newest = repeat_last(ranges, self.prior_steps)
            return ModelOutput(newest, certain_logits(newest), standing=True)
        start = time.perf_counter()
        output = self.model.predict(ranges, inputs.prior, inputs.motion, inputs.aligned)
        seconds = time.perf_counter() - start
        return ModelOutput(*output, seconds, inputs.prior_seconds)

    def predict_window(
        self, window: Window | ModelInputs, label_steps: Sequence[int] | None = None
    ) -> Prediction:
        """`predict` on a full window or its `inputs` (`output`: a standing sensor's newest scan,
        else the model with the window's prior and step motion as it needs them), masked and
        labelled."""
        inputs = window if isinstance(window, ModelInputs) else self.inputs(window)
        output = self.output(inputs)
        prediction = replace(
            self.from_output(output.range, output.mask_logits, output.model_seconds),
            prior_seconds=output.prior_seconds,
            standing=output.standing,
        )
        return self.label(prediction, inputs.window.remission, label_steps)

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


def model_predictor(
    runtime: ModelRuntime,
    labeller: Labeller | None = None,
    labelling: str = "predicted",
    standing_step: float = STANDING_STEP,
    render_threads: int = 1,
) -> Predictor:
    """The Predictor of a loaded model file as its metadata asks: its geometry and mask threshold,
    a conditioned model's prior (F steps, rendered on `render_threads`) and step motion, with
    `labeller` labelling its way."""
    metadata = runtime.metadata
    return Predictor(
        runtime,
        metadata.geometry,
        metadata.mask_threshold,
        labeller,
        prior_steps=metadata.future_steps if metadata.ego_motion else 0,
        labelling=labelling,
        motion_input=metadata.motion_input,
        standing_step=standing_step,
        aligned_input=metadata.aligned_input,
        render_threads=render_threads,
        prior=metadata.prior or "rigid_world",
    )
