"""The predictors an evaluation compares, each turning an EvaluationWindow into F range images:
the model (through `predictor.Predictor`), the three baselines of `pcpnet_ros.baselines` and the
moving world (`prior.moving_prior`), the strongest hand-made one where things move."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from pcpnet_ros.baselines import constant_velocity, last_motion, repeat_last, rigid_world
from pcpnet_ros.evaluation.errors import EvaluationError
from pcpnet_ros.evaluation.windows import EvaluationWindow
from pcpnet_ros.model.runtime import ModelMetadata, ModelRuntime
from pcpnet_ros.predictor import (
    CERTAIN_MASK_LOGIT,
    STANDING_STEP,
    Prediction,
    certain_logits,
    model_predictor,
)
from pcpnet_ros.prior import prior_images
from pcpnet_ros.range_image import SensorGeometry

__all__ = [
    "BASELINES",
    "BASELINE_MASK_LOGIT",
    "METHODS",
    "NODE",
    "POSED",
    "STRONGEST_BASELINE",
    "Method",
    "MethodOutput",
    "build_methods",
    "check_methods",
    "needs_poses",
    "past_poses",
    "recorded",
]

BASELINES = ("repeat_last", "constant_velocity", "rigid_world", "moving_world")
"""The hand-made predictors, in the order tables list them."""

METHODS = ("model", *BASELINES)
"""Names of the methods `build_methods` makes, in the order tables list them."""

STRONGEST_BASELINE = "rigid_world"
"""The hand-made predictor a learned model must beat on every drive (README, Evaluation), with
`moving_world`, the strongest where things move (which renders pixels: the rigid world beats it
on a street of parked cars)."""

POSED = frozenset({"constant_velocity", "rigid_world", "moving_world"})
"""The baselines that need each window's ego-motion (its past scans' poses)."""

NODE = "node"
"""The predictions a running predictor node published (`evaluate --live`, the demo)."""

BASELINE_MASK_LOGIT = CERTAIN_MASK_LOGIT
"""A baseline's mask is certain: logit +100 where its pixel is not empty, -100 where it is, so its
L_M is 100 x the fraction of pixels whose validity it gets wrong."""


@dataclass(frozen=True)
class MethodOutput:
    """One method's F steps: the Prediction (masked range, mask; its clouds are the predicted
    points), the range before masking and the mask logits [F, H, W] that L_R and L_M read, and
    the seconds predicting took."""

    prediction: Prediction
    range: npt.NDArray[np.float32]
    mask_logits: npt.NDArray[np.float32]
    seconds: float


Method = Callable[[EvaluationWindow], MethodOutput]
"""A predictor under evaluation."""


def _model(runtime: ModelRuntime, standing_step: float) -> Method:
    predictor = model_predictor(runtime, standing_step=standing_step)

    def predict(window: EvaluationWindow) -> MethodOutput:
        start = time.perf_counter()  # a conditioned model's prior is part of its prediction
        output = predictor.output_window(window.past)
        seconds = time.perf_counter() - start
        ranges, logits = output.range, output.mask_logits
        return MethodOutput(predictor.from_output(ranges, logits, seconds), ranges, logits, seconds)

    return predict


def _baseline(
    geometry: SensorGeometry, images: Callable[[EvaluationWindow], npt.NDArray[np.float32]]
) -> Method:
    def predict(window: EvaluationWindow) -> MethodOutput:
        start = time.perf_counter()
        ranges = images(window)
        seconds = time.perf_counter() - start
        prediction = Prediction(ranges, ranges > 0, geometry, seconds)
        return MethodOutput(prediction, ranges, certain_logits(ranges), seconds)

    return predict


def recorded(geometry: SensorGeometry, ranges: Mapping[int, npt.NDArray[np.float32]]) -> Method:
    """Predictions made elsewhere (a node's published range images, -1 where its mask rejected
    the pixel), looked up by the window's last stamp. Its mask is certain as a baseline's, so its
    L_R and L_M, unlike its Chamfer distances, differ from the model's offline ones."""

    def predict(window: EvaluationWindow) -> MethodOutput:
        images = ranges[window.past.stamp_ns]
        prediction = Prediction(images, images > 0, geometry)
        return MethodOutput(prediction, images, certain_logits(images), 0.0)

    return predict


def needs_poses(names: Sequence[str], metadata: ModelMetadata) -> bool:
    """Whether any of the methods `names` needs each window's poses: a posed baseline, or the
    model when it is conditioned on ego-motion."""
    return bool(POSED & set(names)) or ("model" in names and metadata.ego_motion)


def past_poses(window: EvaluationWindow) -> npt.NDArray[np.float64]:
    """The window's past poses [P, 4, 4]: the source's or the stream odometry's, else (the
    stream odometry failed on one of its scans) KISS-ICP over its past scans alone."""
    if window.past_poses is not None:
        return window.past_poses
    from pcpnet_ros.odometry import kiss_icp_poses

    return kiss_icp_poses(window.past_points)


def check_methods(names: Sequence[str]) -> None:
    """EvaluationError unless `names` are one or more of METHODS."""
    if not names or not set(names) <= set(METHODS):
        raise EvaluationError(f"--methods {','.join(names)}: choose from {','.join(METHODS)}")


def build_methods(
    names: Sequence[str],
    model_path: str,
    metadata: ModelMetadata,
    standing_step: float = STANDING_STEP,
) -> dict[str, Method]:
    """The methods `names` (of METHODS), in METHODS order, for windows of the model file's
    geometry and F; the model is loaded only when asked for, and predicts a standing sensor's
    windows (`Predictor.standing`, standing_step) as its newest scan. Constant velocity and the
    rigid world take each window's ego-motion from `past_poses`."""
    steps, geometry = metadata.future_steps, metadata.geometry
    methods: dict[str, Method] = {}
    if "model" in names:
        methods["model"] = _model(ModelRuntime(model_path), standing_step)
    if "repeat_last" in names:
        methods["repeat_last"] = _baseline(
            geometry, lambda window: repeat_last(window.past.ranges, steps)
        )
    if "constant_velocity" in names:
        methods["constant_velocity"] = _baseline(
            geometry,
            lambda window: constant_velocity(
                window.past_points[-1], last_motion(past_poses(window)), steps, geometry
            ),
        )
    if "rigid_world" in names:
        methods["rigid_world"] = _baseline(
            geometry,
            lambda window: rigid_world(
                window.past_points,
                past_poses(window),
                steps,
                geometry,
                newest_range=window.past.ranges[-1],
            ),
        )
    if "moving_world" in names:
        methods["moving_world"] = _baseline(
            geometry,
            lambda window: prior_images(
                "moving_world", replace(window.past, poses=past_poses(window)), steps, geometry
            ),
        )
    return methods
