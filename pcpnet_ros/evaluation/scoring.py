"""Scoring one window: every method's F predicted steps against the F scans that came next.

Per step: the Chamfer distance (m^2) of the predicted points (re-projected kept pixels) and the
true ones (re-projected pixels of the true scan's range image: both sides alike), exact on the
full clouds and on `samples` random points of each (the paper's 65,536, seeded); L_R on the range
before masking and L_M on the mask logits, as metrics.range_loss / mask_loss define them; with a
semantic model, L_S and semantic similarity (see `semantics`), and the latter of the true images;
the mover metrics of `movers` (None without the source's labels of the future scans).
With carried labels (`EvaluationConfig.labelling`), the model's semantic metrics are also (or
instead) those of its labels carried from the newest past scan: a column of its own (CARRIED)
holding only the semantic metrics.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch

from pcpnet_ros.evaluation.errors import EvaluationError
from pcpnet_ros.evaluation.methods import (
    METHODS,
    Method,
    MethodOutput,
    build_methods,
    check_methods,
)
from pcpnet_ros.evaluation.movers import MOVER_METRICS, mover_scores
from pcpnet_ros.evaluation.semantics import SEMANTIC_METRICS, Semantics, Values, WindowTruth
from pcpnet_ros.evaluation.windows import EvaluationWindow
from pcpnet_ros.metrics import PAPER_SAMPLED_POINTS, chamfer_distance, mask_loss, range_loss
from pcpnet_ros.model.runtime import ModelMetadata, read_metadata
from pcpnet_ros.predictor import LABELLINGS, STANDING_STEP, Prediction

__all__ = [
    "CARRIED",
    "LABELLING_CHOICES",
    "METRICS",
    "EvaluationConfig",
    "MethodScores",
    "Scorer",
    "WindowImages",
    "WindowScores",
]

METRICS = ("chamfer", "chamfer_sampled", "range_loss", "mask_loss")
"""Names of the per-step metrics, in the order tables list them."""

LABELLING_CHOICES = (*LABELLINGS, "both")
"""How the model's predictions are labelled for the semantic metrics (predictor.LABELLINGS, or
both side by side)."""

CARRIED = "model_carried"
"""The model's semantic scores with carried labels: their name in the scores and the files."""


@dataclass(frozen=True)
class EvaluationConfig:
    """What to evaluate: the model file (its geometry, P and F hold for every method), the
    methods, the sampled Chamfer distance's points per cloud and seed, and for the semantic
    metrics the semantic model file, the label model file (labels of the true future scans
    of windows whose source has none) and how the model's predictions are labelled (of
    LABELLING_CHOICES); `standing_step` the model's standing-sensor step (Predictor,
    STANDING_STEP; 0: the network on every window)."""

    model_path: Path
    methods: tuple[str, ...] = METHODS
    samples: int = PAPER_SAMPLED_POINTS
    seed: int = 0
    semantic_model_path: Path | None = None
    label_model_path: Path | None = None
    labelling: str = "predicted"
    standing_step: float = STANDING_STEP

    def __post_init__(self) -> None:
        check_methods(self.methods)
        if not self.standing_step >= 0.0:
            raise EvaluationError(f"--standing-step {self.standing_step}: must be >= 0 metres")
        if self.label_model_path is not None and self.semantic_model_path is None:
            raise EvaluationError(
                f"--label-model {self.label_model_path}: the semantic metrics need "
                "--semantic-model (the network that labels the predicted range images)"
            )
        if self.labelling not in LABELLING_CHOICES:
            raise EvaluationError(
                f"--labelling {self.labelling}: choose from {', '.join(LABELLING_CHOICES)}"
            )
        if self.carries and (self.semantic_model_path is None or "model" not in self.methods):
            raise EvaluationError(
                f"--labelling {self.labelling}: carried labels are the model's semantic "
                "metrics: they need --semantic-model and the model among the methods"
            )

    @property
    def carries(self) -> bool:
        """Whether the model's labels are carried from the newest past scan (CARRIED's column)."""
        return self.labelling != "predicted"

    @property
    def predicts(self) -> bool:
        """Whether the model's predicted range images are labelled (its own column)."""
        return self.labelling != "carried"

    @property
    def metrics(self) -> tuple[str, ...]:
        """The per-step metrics of every method: METRICS, then SEMANTIC_METRICS with a semantic
        model."""
        return METRICS + (SEMANTIC_METRICS if self.semantic_model_path is not None else ())

    @property
    def metadata(self) -> ModelMetadata:
        """The model file's metadata (read without loading the weights)."""
        return read_metadata(self.model_path)


@dataclass(frozen=True)
class MethodScores:
    """One method on one window: each metric's F values, step 1 first (None where undefined:
    an empty predicted cloud, or fewer points than sampled), predicted points per step, and the
    seconds spent predicting and scoring, and labelling within scoring (None: not labelled)."""

    values: dict[str, tuple[float | None, ...]]
    points: tuple[int, ...]
    predict_seconds: float
    score_seconds: float
    label_seconds: float | None = None


@dataclass(frozen=True)
class WindowImages:
    """A window's pictures: its true future range images [F, H, W], each method's Prediction and
    the true images' mover pixels [F, H, W] (None: the source has no labels)."""

    truth: npt.NDArray[np.float32]
    predictions: dict[str, Prediction]
    movers: npt.NDArray[np.bool_] | None = None


@dataclass(frozen=True)
class WindowScores:
    """Every method's scores on window `number` (0-based, in source order) of scans `indices`
    (P past, then F future), ending at `stamp_ns`; `posed` when the source gave its poses,
    `odometry` when the stream odometry gave them (neither: KISS-ICP over its past scans alone,
    where a method needed them); `images` for the window chosen for pictures, else None. With a
    semantic model, `truth` holds the true range images' semantic metrics and `labels` where the
    target labels came from (semantics.LABELS_FROM_*; None: none, so no semantic similarity).
    `movers` counts each true future image's mover pixels (None: the source has no labels)."""

    number: int
    indices: tuple[int, ...]
    stamp_ns: int
    posed: bool
    odometry: bool
    methods: dict[str, MethodScores]
    images: WindowImages | None
    truth: Values | None
    labels: str | None
    movers: tuple[int, ...] | None = None


def _chamfer(
    predicted: npt.NDArray[np.float32],
    truth: npt.NDArray[np.float32],
    samples: int | None,
    seed: int,
) -> float | None:
    """Chamfer distance, None when a cloud is empty or has fewer points than `samples`."""
    fewest = min(len(predicted), len(truth))
    if fewest == 0 or (samples is not None and fewest < samples):
        return None
    return chamfer_distance(predicted, truth, samples, seed)


class Scorer:
    """The methods of an EvaluationConfig (after any `extra` ones), loaded once, scoring windows
    one at a time."""

    def __init__(self, config: EvaluationConfig, extra: Mapping[str, Method] | None = None) -> None:
        self.config = config
        metadata = config.metadata
        self.methods = {**(extra or {})}
        self.methods.update(
            build_methods(config.methods, str(config.model_path), metadata, config.standing_step)
        )
        self.semantics = (
            None
            if config.semantic_model_path is None
            else Semantics(config.semantic_model_path, config.label_model_path, metadata.geometry)
        )

    def _score(
        self,
        window: EvaluationWindow,
        output: MethodOutput,
        semantic: WindowTruth | None,
        movers: npt.NDArray[np.bool_] | None,
        labelled: bool = True,
    ) -> MethodScores:
        """Every metric of one method's output; the semantic ones only when `labelled`, the
        mover ones None without `movers` (the true future images' mover pixels)."""
        start = time.perf_counter()
        values: dict[str, list[float | None]] = {name: [] for name in METRICS}
        points = []
        for step, truth in enumerate(window.future_points):
            predicted = output.prediction.cloud(step)
            points.append(len(predicted))
            target = window.future_range[step]
            values["chamfer"].append(_chamfer(predicted, truth, None, self.config.seed))
            values["chamfer_sampled"].append(
                _chamfer(predicted, truth, self.config.samples, self.config.seed)
            )
            values["range_loss"].append(float(range_loss(output.range[step], target)))
            values["mask_loss"].append(float(mask_loss(output.mask_logits[step], target)))
        scores: Values = {name: tuple(value) for name, value in values.items()}
        steps = len(window.future_range)
        scores.update(
            dict.fromkeys(MOVER_METRICS, (None,) * steps)
            if movers is None
            else mover_scores(
                window.future_range, movers, output.prediction.range, output.prediction.geometry
            )
        )
        label_seconds = None
        if self.semantics is not None and semantic is not None and labelled:
            label_start = time.perf_counter()
            probabilities = self.semantics.probabilities(output.range, window.past.remission)
            label_seconds = time.perf_counter() - label_start
            scores.update(semantic.score(probabilities))
        return MethodScores(
            scores,
            tuple(points),
            output.seconds,
            time.perf_counter() - start,
            label_seconds,
        )

    def _carried(
        self,
        window: EvaluationWindow,
        output: MethodOutput,
        semantic: WindowTruth,
        model: MethodScores,
    ) -> MethodScores:
        """The semantic metrics of the model's output (scored as `model`) labelled by carrying."""
        assert self.semantics is not None  # the config's check: carried labels need one
        start = time.perf_counter()
        labelling = self.semantics.carried(window, output.range)
        values = semantic.score(torch.from_numpy(labelling.probabilities))
        seconds = time.perf_counter() - start
        return MethodScores(values, model.points, output.seconds, seconds, labelling.seconds)

    def _scores(
        self,
        window: EvaluationWindow,
        outputs: dict[str, MethodOutput],
        truth: WindowTruth | None,
        movers: npt.NDArray[np.bool_] | None,
    ) -> dict[str, MethodScores]:
        """Every method's scores, the model's carried labels (CARRIED) right after its own."""
        scores = {}
        for name, output in outputs.items():
            model = name == "model"
            labelled = not model or self.config.predicts
            scores[name] = self._score(window, output, truth, movers, labelled)
            if model and truth is not None and self.config.carries:
                scores[CARRIED] = self._carried(window, output, truth, scores[name])
        return scores

    def __call__(self, number: int, window: EvaluationWindow, keep_images: bool) -> WindowScores:
        """Window `number`'s scores, with its images when `keep_images`; the mover metrics on
        its true future images' mover pixels (`future_movers`, None: the source has no labels)."""
        movers = window.future_movers
        outputs = {name: method(window) for name, method in self.methods.items()}
        images = None
        if keep_images:
            predictions = {name: output.prediction for name, output in outputs.items()}
            images = WindowImages(window.future_range, predictions, movers)
        truth = None if self.semantics is None else self.semantics.truth(window)
        return WindowScores(
            number,
            window.indices,
            window.past.stamp_ns,
            window.past_poses is not None and not window.odometry,
            window.odometry,
            self._scores(window, outputs, truth, movers),
            images,
            None if truth is None else truth.score(truth.probabilities),
            None if truth is None else truth.labels_from,
            None if movers is None else tuple(int(n) for n in movers.sum(axis=(1, 2))),
        )
