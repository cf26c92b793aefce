"""train: PCPNet as a Task of the training loop. Adam with exponential decay per epoch, gradient
accumulation, seeded augmentation, validation against the baselines, checkpoints in the
authors' Lightning layout, then the TorchScript export.

Determinism: a window's augmentation and Chamfer sampling depend only on (seed, epoch, window
index), and the GradScaler is checkpointed with the loop's states, so a resumed run repeats the
uninterrupted one bit for bit.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from pcpnet_ros.model.checkpoint import (
    read_checkpoint,
    with_aligned_input,
    with_column_group,
    with_motion_input,
)
from pcpnet_ros.model.export import export_model
from pcpnet_ros.model.fast_training import fast_training_module
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.precision import DTYPES
from pcpnet_ros.training.distributed import Processes, data_parallel
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.loop import CHECKPOINT, LOOP_COLUMNS, run
from pcpnet_ros.training.pcpnet.config import TrainingConfig
from pcpnet_ros.training.pcpnet.data import (
    WindowSet,
    cached_source,
    load_batch,
    network_input,
    split_movers,
)
from pcpnet_ros.training.pcpnet.lightning import hyper_parameters
from pcpnet_ros.training.pcpnet.loss import SemanticTerm, load_semantic_term, training_loss
from pcpnet_ros.training.pcpnet.validation import (
    Scores,
    Validation,
    plot_curves,
    score_cells,
    score_columns,
)
from pcpnet_ros.training.state import LIGHTNING_VERSION, Position

__all__ = [
    "CHECKPOINT",
    "CURVES",
    "LOG",
    "MODEL_FILE",
    "TRAINING_KEY",
    "PCPNetTask",
    "TrainingResult",
    "train",
]

MODEL_FILE, LOG, CURVES = "model.pt", "training.csv", "curves.png"
"""File names in the output folder (besides the loop's CHECKPOINT)."""

LOSSES = (
    "loss",
    "range_loss",
    "mask_loss",
    "chamfer_loss",
    "semantic_loss",
    "mover_loss",
    "prior_error_loss",
)
"""The step's loss columns: L, L_R, L_M, L_C, L_S, L_V (the last three empty when not
computed)."""

TRAINING_KEY = "pcpnet_ros_training"
"""Checkpoint entry holding what a resumed run needs beyond Lightning's keys."""


@dataclass(frozen=True)
class TrainingResult:
    """What a run wrote and where it ended; `scores` are the last validation's, if any."""

    checkpoint: Path
    model_file: Path | None
    log: Path
    curves: Path
    position: Position
    scores: Scores | None
    baselines: dict[str, Scores]

    @property
    def validation(self) -> str | None:
        """The last validation's mean Chamfer distance, as train reports it."""
        if self.scores is None:
            return None
        chamfer = self.scores.mean("chamfer")
        shown = "undefined" if chamfer is None else f"{chamfer:.4f} m^2"
        return f"[val] Chamfer distance {shown} (mean over steps)"

    @property
    def written(self) -> list[Path]:
        """The checkpoint, log, curves and model file (without an export: none)."""
        return [p for p in (self.checkpoint, self.log, self.curves, self.model_file) if p]


class PCPNetTask:
    """PCPNet trained self-supervised on windows of P past and F future scans."""

    tool, key, unit, log_name, curves_name = "train", TRAINING_KEY, "windows", LOG, CURVES
    summary = ""

    def __init__(self, config: TrainingConfig) -> None:
        self.config = config
        self.per_step = config.batch_size * config.accumulate
        self.columns = [*LOOP_COLUMNS[:3], *LOSSES, *LOOP_COLUMNS[3:]]
        self.columns += score_columns(config.model.future_steps)
        self.stored_config = config.to_dict()
        self.dtype = DTYPES[config.precision]
        self.semantic: SemanticTerm | None = None
        self.validation: Validation | None = None

    @property
    def validating(self) -> bool:
        return self.validation is not None

    def load(self, processes: Processes) -> WindowSet:
        config, model = self.config, self.config.model
        self.device = processes.device
        if config.semantic_model is not None and config.semantic_weight is not None:
            self.semantic = load_semantic_term(
                config.semantic_model, config.semantic_weight, model.geometry, self.device
            )
            self.stored_config["semantic_model_sha256"] = self.semantic.sha256
        shape = model.geometry, model.past_steps, model.future_steps
        prior = model.prior, config.prior_poses
        movers, aligned = config.mover_weight > 0, model.aligned_input
        self.windows = WindowSet(
            [
                cached_source(spec, *shape, config.cache, *prior, movers, aligned)
                for spec in config.train
            ],
            motion=model.motion_input,
            min_step=config.min_step,
            movers=movers,
        )
        if config.val and processes.main:
            val = [
                cached_source(spec, *shape, config.cache, *prior, aligned=aligned)
                for spec in config.val
            ]
            self.validation = Validation(
                val, config.val_windows, model, config.batch_size, config.min_step
            )
        return self.windows

    def build(self, processes: Processes) -> tuple[nn.Module, torch.optim.Optimizer]:
        config = self.config
        self.model = PCPNet(config.model)
        if config.init is not None:
            initial = read_checkpoint(config.init)
            state = initial.state_dict
            if config.model.column_group != initial.config.column_group:
                regrouped = replace(
                    config.model,
                    motion_input=initial.config.motion_input,
                    aligned_input=initial.config.aligned_input,
                )
                state = with_column_group(state, regrouped)
            if config.model.motion_input and not initial.config.motion_input:
                state = with_motion_input(state, config.model.column_group)
            if config.model.aligned_input and not initial.config.aligned_input:
                state = with_aligned_input(state, config.model)
            self.model.load_state_dict(state)
        self.model.to(processes.device)
        # the fast forward shares model's modules, so the synchronised batch norms reach both
        fast = fast_training_module(self.model) if processes.device.type == "cpu" else self.model
        net = data_parallel(fast, processes)  # new batch norms: before the optimiser takes them
        optimizer = torch.optim.Adam(self.model.parameters(), lr=config.lr)
        self.scaler = torch.amp.GradScaler(
            processes.device.type, enabled=config.precision == "fp16"
        )
        return net, optimizer

    def step(
        self, net: nn.Module, optimizer: torch.optim.Optimizer, indices: list[int], epoch: int
    ) -> torch.Tensor:
        """One optimiser step over accumulated micro-batches; (L, L_R, L_M, L_C, L_S, L_V)
        averaged over them (L_C, L_S, L_V NaN when not computed)."""
        config, micro = self.config, self.config.batch_size
        past, future = config.model.past_steps, config.model.future_steps
        batches = [
            load_batch(
                self.windows,
                indices[first : first + micro],
                config.seed,
                epoch,
                config.flip,
                config.roll,
            )
            for first in range(0, len(indices), micro)
        ]
        optimizer.zero_grad(set_to_none=True)
        totals = torch.zeros(len(LOSSES))
        weigh_prior = config.prior_error_weight > 0
        for number, (batch, seeds) in enumerate(batches):
            images, movers = batch.to(self.device), None
            if self.windows.movers:
                images, movers = split_movers(images, future)
            accumulating = number < len(batches) - 1 and isinstance(net, DistributedDataParallel)
            with net.no_sync() if accumulating else contextlib.nullcontext():  # type: ignore[operator]
                with torch.autocast(
                    self.device.type, self.dtype, enabled=self.dtype != torch.float32
                ):
                    inputs = network_input(images, past, future, config.model.aligned_input)
                    ranges, logits = net(inputs)
                terms = training_loss(
                    ranges,
                    logits,
                    images[:, past : past + future],
                    config.chamfer_weight,
                    config.model.geometry,
                    config.model.mask_threshold,
                    config.chamfer_points,
                    seeds,
                    self.semantic,
                    movers,
                    config.mover_weight,
                    images[:, past + future : past + 2 * future] if weigh_prior else None,
                    config.prior_error_weight,
                )
                self.scaler.scale(terms.total / len(batches)).backward()  # type: ignore[no-untyped-call]
            missing = torch.tensor(float("nan"))
            chamfer = missing if terms.chamfer is None else terms.chamfer
            l_s = missing if terms.semantic is None else terms.semantic
            l_v = missing if terms.movers is None else terms.movers
            l_w = missing if terms.prior_error is None else terms.prior_error
            values = torch.stack([terms.total, terms.range, terms.mask, chamfer, l_s, l_v, l_w])
            totals += values.detach().cpu() / len(batches)
        if config.max_grad_norm > 0:  # the spike that diverged the first conditioned run
            self.scaler.unscale_(optimizer)
            nn.utils.clip_grad_norm_(self.model.parameters(), config.max_grad_norm)
        self.scaler.step(optimizer)
        self.scaler.update()
        return totals

    def validate(self) -> Scores:
        assert self.validation is not None
        return self.validation(self.model, self.device, self.dtype)

    def headline(self, scores: Scores) -> float | None:
        """The mean validation Chamfer distance over the F steps (lower is better)."""
        return scores.mean("chamfer")

    def cells(self, losses: torch.Tensor | None, scores: Scores | None) -> dict[str, Any]:
        values: dict[str, Any] = {}
        if losses is not None:
            loss, l_r, l_m, l_c, l_s, l_v, l_w = (float(value) for value in losses)
            values = {
                "loss": loss,
                "range_loss": l_r,
                "mask_loss": l_m,
                "chamfer_loss": None if np.isnan(l_c) else l_c,
                "semantic_loss": None if np.isnan(l_s) else l_s,
                "mover_loss": None if np.isnan(l_v) else l_v,
                "prior_error_loss": None if np.isnan(l_w) else l_w,
            }
        return values if scores is None else {**values, **score_cells(scores)}

    def state(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """What model/checkpoint.py reads (state_dict, hyper_parameters as the authors' YAML)
        and the GradScaler's state."""
        weights = {key: value.detach().cpu() for key, value in self.model.state_dict().items()}
        entries = {
            "pytorch-lightning_version": LIGHTNING_VERSION,
            "state_dict": weights,
            "hparams_name": "cfg",
            "hyper_parameters": hyper_parameters(self.config.model, self.stored_config),
        }
        return entries, {"scaler": self.scaler.state_dict()}

    def restore(self, content: dict[str, Any]) -> None:
        """The weights and GradScaler; TrainingError for another semantic network (compared by
        the sha256 of its file)."""
        stored = content[TRAINING_KEY]
        digest = None if self.semantic is None else self.semantic.sha256
        if stored["config"].get("semantic_model_sha256") != digest:
            raise TrainingError(
                f"--resume {self.config.resume}: it was trained with another --semantic-model "
                "file; resume with the one it was started with"
            )
        self.model.load_state_dict(content["state_dict"])
        self.scaler.load_state_dict(stored["scaler"])

    def plot(self, log: Path, out: Path) -> None:
        plot_curves(log, out, self.baselines)

    @property
    def baselines(self) -> dict[str, Scores]:
        """The baselines' validation scores (none without validation)."""
        return self.validation.baselines if self.validation is not None else {}

    def export(self, out: Path) -> Path:
        """The TorchScript model file of the trained weights, with the checkpoint's provenance."""
        eval_model = PCPNet(self.model.config)
        state = {key: value.cpu() for key, value in self.model.state_dict().items()}
        eval_model.load_state_dict(state)
        provenance = read_checkpoint(out / CHECKPOINT, self.model.config).provenance()
        return export_model(
            eval_model.eval(), provenance, out / MODEL_FILE, log=lambda _: None
        ).path


def train(config: TrainingConfig, log: Callable[[str], None] = print) -> TrainingResult:
    """Run `config` (continuing config.resume; from config.init's network and weights when
    given, gaining the step-motion or aligned-past input or the column groups when config.model
    has them) in
    every process of a torchrun or initialised process group, rank 0 writing. Raises
    TrainingError (or a source's error) on a bad input."""
    if config.init is not None:
        initial = read_checkpoint(config.init).config
        if (config.model.motion_input or config.model.aligned_input) and not initial.prior:
            raise TrainingError(
                f"{config.init}: the step's motion and the aligned past need a network with a prior"
            )
        if config.prior_error_weight and not initial.prior:
            raise TrainingError(f"{config.init}: --prior-error-weight needs a network with a prior")
        group = config.model.column_group
        if group not in (1, initial.column_group) and initial.column_group != 1:
            raise TrainingError(
                f"{config.init} groups its columns by {initial.column_group}; only an ungrouped "
                "network's weights regroup"
            )
        grown = replace(
            initial,
            prior=config.model.prior or initial.prior,  # a conditioned one switched by --prior
            motion_input=initial.motion_input or config.model.motion_input,
            aligned_input=initial.aligned_input or config.model.aligned_input,
            column_group=initial.column_group if group == 1 else group,
        )
        config = replace(config, model=grown)
    task = PCPNetTask(config)
    end = run(task, log)
    return TrainingResult(
        end.checkpoint, end.exported, end.log, end.curves, end.position, end.scores, task.baselines
    )
