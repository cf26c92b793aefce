"""Validation: the model and both baselines on evenly spaced windows of the validation sources,
per future step, with evaluate's metrics (exact Chamfer distance of the full clouds, L_R, L_M).

The model runs on the cached range images; the baselines (constant velocity needs the scans'
points and poses) run once on the sources themselves, and their scores are kept in each source's
cache folder (baselines.json), so a later run or a resumed one does not score them again.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from pcpnet_ros.evaluation.methods import BASELINES, build_methods
from pcpnet_ros.evaluation.windows import evaluation_windows
from pcpnet_ros.metrics import chamfer_distance, mask_loss, range_loss
from pcpnet_ros.model.config import PCPNetConfig
from pcpnet_ros.model.runtime import ModelMetadata, stack_input
from pcpnet_ros.predictor import Predictor
from pcpnet_ros.range_image import SensorGeometry, reproject
from pcpnet_ros.sources import open_source
from pcpnet_ros.training.log import loss_figure, save_figure, series
from pcpnet_ros.training.pcpnet.data import CachedSource, moving_windows, network_input

__all__ = [
    "BASELINES",
    "METRICS",
    "Scores",
    "Validation",
    "plot_curves",
    "score_cells",
    "score_columns",
]

METRICS = ("chamfer", "range_loss", "mask_loss")
"""Per-step validation metrics, as evaluate names them."""


WindowValues = dict[str, list[float | None]]
"""One window's metric -> value per step (None: undefined, an empty cloud)."""


@dataclass(frozen=True)
class Scores:
    """Per metric, the mean over windows of each step's defined values (None if none was)."""

    steps: dict[str, tuple[float | None, ...]]

    def mean(self, metric: str) -> float | None:
        """Mean over the steps where `metric` is defined."""
        values = [value for value in self.steps[metric] if value is not None]
        return float(np.mean(values)) if values else None


def _values(
    clouds: Sequence[npt.NDArray[np.float32]],
    ranges: npt.NDArray[np.float32],
    logits: npt.NDArray[np.float32],
    future: npt.NDArray[np.float32],
    geometry: SensorGeometry,
) -> WindowValues:
    """Every metric of one window's F predicted steps against the true range images."""
    values: WindowValues = {name: [] for name in METRICS}
    for step, predicted in enumerate(clouds):
        truth = reproject(future[step], geometry)
        defined = len(predicted) and len(truth)
        values["chamfer"].append(chamfer_distance(predicted, truth) if defined else None)
        values["range_loss"].append(float(range_loss(ranges[step], future[step])))
        values["mask_loss"].append(float(mask_loss(logits[step], future[step])))
    return values


def _average(windows: Sequence[WindowValues]) -> Scores:
    steps = {}
    for name in METRICS:
        columns = zip(*(window[name] for window in windows), strict=True)
        means = []
        for column in columns:
            defined = [value for value in column if value is not None]
            means.append(float(np.mean(defined)) if defined else None)
        steps[name] = tuple(means)
    return Scores(steps)


def _spread(
    sources: Sequence[CachedSource], count: int, min_step: float
) -> list[tuple[CachedSource, int]]:
    """`count` windows evenly spaced over the sources' windows (those that moved at least
    min_step in their last step) one after the other."""
    every = [
        (source, int(number)) for source in sources for number in moving_windows(source, min_step)
    ]
    picks = np.unique(np.linspace(0, len(every) - 1, min(count, len(every))).round().astype(int))
    return [every[pick] for pick in picks]


def _baseline_values(
    source: CachedSource, numbers: Sequence[int], config: PCPNetConfig
) -> dict[str, dict[int, WindowValues]]:
    """The baselines' values on windows `numbers` of `source`, from its baselines.json, the
    missing ones scored (and added to the file) first."""
    path = source.folder / "baselines.json"
    stored = json.loads(path.read_text()) if path.is_file() else {}
    missing = {
        number
        for number in numbers
        if not set(BASELINES) <= set(stored.get(str(number), {}))  # also files of fewer baselines
    }
    if missing:
        geometry, past, future = config.geometry, config.past_steps, config.future_steps
        metadata = ModelMetadata(geometry, past, future, config.mask_threshold, {}, {})
        methods = build_methods(BASELINES, "", metadata)
        with open_source(source.spec) as scans:
            for number, window in enumerate(evaluation_windows(scans, past, future, geometry)):
                if number in missing:
                    outputs = {name: method(window) for name, method in methods.items()}
                    stored[str(number)] = {
                        name: _values(
                            output.prediction.points,
                            output.range,
                            output.mask_logits,
                            window.future_range,
                            geometry,
                        )
                        for name, output in outputs.items()
                    }
        temporary = path.with_suffix(".tmp")
        temporary.write_text(json.dumps(stored))
        temporary.replace(path)
    return {name: {number: stored[str(number)][name] for number in numbers} for name in BASELINES}


class Validation:
    """The chosen validation windows, the baselines' scores on them, and the model's on demand."""

    def __init__(
        self,
        sources: Sequence[CachedSource],
        windows: int,
        config: PCPNetConfig,
        batch: int,
        min_step: float = 0.0,
    ) -> None:
        self.config, self.batch = config, batch
        self.windows = _spread(sources, windows, min_step)
        per_baseline: dict[str, list[WindowValues]] = {name: [] for name in BASELINES}
        for source in dict.fromkeys(source for source, _ in self.windows):
            numbers = [number for owner, number in self.windows if owner is source]
            for name, values in _baseline_values(source, numbers, config).items():
                per_baseline[name].extend(values[number] for number in numbers)
        self.baselines = {name: _average(values) for name, values in per_baseline.items()}

    def __call__(self, model: nn.Module, device: torch.device, dtype: torch.dtype) -> Scores:
        """The model's scores (eval mode, autocast to `dtype` unless fp32; left in train mode):
        its output masked and re-projected by the pipeline's Predictor."""
        past, future, geometry = (
            self.config.past_steps,
            self.config.future_steps,
            self.config.geometry,
        )
        forward = _Forward(model, device, dtype)
        predictor = Predictor(forward, geometry, self.config.mask_threshold)
        model.eval()
        values = []
        for first in range(0, len(self.windows), self.batch):
            chosen = self.windows[first : first + self.batch]
            motion = self.config.motion_input
            images = np.stack([source.window(number, motion) for source, number in chosen])
            aligned = self.config.aligned_input
            inputs = network_input(torch.from_numpy(images), past, future, aligned)
            ranges, logits = forward.batch(inputs)
            for window, predicted, mask_logits in zip(images, ranges, logits, strict=True):
                clouds = predictor.from_output(predicted, mask_logits).points
                truth = window[past : past + future]
                values.append(_values(clouds, predicted, mask_logits, truth, geometry))
        model.train()
        return _average(values)


class _Forward:
    """A PCPNet module as a RangeModel: batches of windows in, float32 arrays out."""

    def __init__(self, model: nn.Module, device: torch.device, dtype: torch.dtype) -> None:
        self.model, self.device, self.dtype = model, device, dtype

    def batch(
        self, inputs: torch.Tensor
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """The network's inputs [B, C, P, H, W] -> (range, mask_logits), each [B, F, H, W]."""
        inputs = inputs.to(self.device)
        autocast = torch.autocast(self.device.type, self.dtype, enabled=self.dtype != torch.float32)
        with torch.inference_mode(), autocast:
            ranges, logits = self.model(inputs)
        return ranges.float().cpu().numpy(), logits.float().cpu().numpy()

    def predict(
        self,
        past_range: npt.NDArray[np.float32],
        prior: npt.NDArray[np.float32] | None = None,
        motion: float | None = None,
        aligned: npt.NDArray[np.float32] | None = None,
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """[P, H, W] (and prior [F, H, W], the step's motion, the aligned past [P, H, W]) ->
        (range, mask_logits), each [F, H, W]."""
        stacked = stack_input(past_range, prior, motion, aligned)
        ranges, logits = self.batch(torch.from_numpy(stacked)[None])
        return ranges[0], logits[0]


def score_columns(future_steps: int) -> list[str]:
    """training.csv's validation columns: each metric's mean, then its value per step."""
    means = [f"val_{name}" for name in METRICS]
    steps = [f"val_{name}_{step}" for name in METRICS for step in range(1, future_steps + 1)]
    return means + steps


def score_cells(scores: Scores) -> dict[str, float | None]:
    """The score_columns of one validation."""
    cells = {}
    for name in METRICS:
        cells[f"val_{name}"] = scores.mean(name)
        for step, value in enumerate(scores.steps[name], start=1):
            cells[f"val_{name}_{step}"] = value
    return cells


def plot_curves(log: Path, out: Path, baselines: dict[str, Scores]) -> None:
    """Draw training loss and validation Chamfer distance of the CSV `log` into `out` (PNG),
    the baselines as horizontal lines."""
    rows, figure, right = loss_figure(log, "L = L_R + L_M + alpha_S L_S + alpha_C L_C")
    samples, chamfer = series(rows, "val_chamfer")
    right.plot(samples, chamfer, marker="o", label="PCPNet")
    for (name, scores), style in zip(baselines.items(), ("--", ":", "-."), strict=False):
        value = scores.mean("chamfer")
        if value is not None:
            right.axhline(value, linestyle=style, color="grey", label=f"{name} {value:.3g}")
    right.set(xlabel="samples seen", ylabel="Chamfer distance (m^2)", title="validation")
    right.legend()
    save_figure(figure, out)
