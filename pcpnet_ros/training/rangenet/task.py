"""train_semantic: a RangeNet++ (SqueezeSegV2 or SqueezeSeg) trained on labelled scans as
lidar-bonnetal does, as a Task of the training loop: the class-weighted cross-entropy of
semantic_loss.py, SGD with momentum (or Adam) and weight decay, learning rate decayed per epoch.

Written into the output folder: last.ckpt (the three lidar-bonnetal state dicts under their file
names, optimiser, scheduler, config, class frequencies, position, every rank's random states),
semantic.csv and semantic_curves.png, at the end the lidar-bonnetal model directory rangenet/
(bonnetal_writer.py) and its TorchScript export semantic.pt (export_semantic_model).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.metrics import SegmentationScores
from pcpnet_ros.semantics.bonnetal import CHANNELS, read_bonnetal
from pcpnet_ros.semantics.export import export_semantic_model
from pcpnet_ros.semantics.rangenet import RangeNet
from pcpnet_ros.training.distributed import Processes, data_parallel
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.loop import LOOP_COLUMNS, run
from pcpnet_ros.training.rangenet.bonnetal_writer import write_bonnetal
from pcpnet_ros.training.rangenet.config import (
    CLASSES,
    IMG_MEANS,
    IMG_STDS,
    SemanticTrainingConfig,
)
from pcpnet_ros.training.rangenet.data import (
    ScanSet,
    class_frequencies,
    labelled_source,
    load_scans,
)
from pcpnet_ros.training.rangenet.loss import class_weights, segmentation_loss
from pcpnet_ros.training.rangenet.validation import (
    SCORE_COLUMNS,
    SemanticValidation,
    plot_semantic_curves,
    score_cells,
)
from pcpnet_ros.training.state import Position

__all__ = [
    "BONNETAL_DIR",
    "SEMANTIC_KEY",
    "InputScaling",
    "SemanticTask",
    "SemanticTrainingResult",
    "train_semantic",
]

LOG, CURVES = "semantic.csv", "semantic_curves.png"
BONNETAL_DIR, MODEL_FILE = "rangenet", "semantic.pt"
"""File names in the output folder (besides the loop's last.ckpt)."""

SEMANTIC_KEY = "pcpnet_ros_semantic_training"
"""Checkpoint entry holding what a resumed run needs beyond the state dicts."""


@dataclass(frozen=True)
class SemanticTrainingResult:
    """What a run wrote and where it ended; `scores` are the last validation's, if any."""

    checkpoint: Path
    model_dir: Path | None
    model_file: Path | None
    log: Path
    curves: Path
    position: Position
    scores: SegmentationScores | None

    @property
    def validation(self) -> str | None:
        """The last validation's mean IoU, as train_semantic reports it."""
        if self.scores is None:
            return None
        miou = self.scores.miou
        return f"[val] mean IoU {'undefined' if miou is None else f'{miou:.4f}'}"

    @property
    def written(self) -> list[Path]:
        """The checkpoint, log, curves, rangenet/ and semantic.pt (without an export: none)."""
        paths = (self.checkpoint, self.log, self.curves, self.model_dir, self.model_file)
        return [path for path in paths if path]


class InputScaling(nn.Module):
    """lidar-bonnetal's input scaling: (x - img_mean) / img_std, 0 where the range is empty."""

    means: torch.Tensor
    stds: torch.Tensor

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.register_buffer("means", torch.tensor(IMG_MEANS[:channels]).view(1, -1, 1, 1))
        self.register_buffer("stds", torch.tensor(IMG_STDS[:channels]).view(1, -1, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.means) / self.stds * (x[:, 0:1] > 0)


def initial_parts(config: SemanticTrainingConfig) -> dict[str, dict[str, torch.Tensor]]:
    """The three state dicts of the lidar-bonnetal folder config.init; TrainingError unless it
    is the network, input and geometry the run trains."""
    assert config.init is not None
    try:
        model = read_bonnetal(config.init)
    except PcpnetError as error:
        raise TrainingError(f"--init: {error}") from None
    depth = config.in_channels
    wanted: dict[str, tuple[object, object]] = {
        "backbone": (model.config.backbone, config.backbone),
        "channels": (model.channels, CHANNELS[:depth]),
        "classes": (model.config.n_classes, CLASSES),
        "image size": (
            (int(model.geometry["height"]), int(model.geometry["width"])),
            config.geometry.shape,
        ),
        "input scaling": (
            (model.means, model.stds),
            (IMG_MEANS[:depth], IMG_STDS[:depth]),
        ),
    }
    for name, (theirs, mine) in wanted.items():
        if theirs != mine:
            raise TrainingError(f"--init {config.init}: its {name} is {theirs}, this run's {mine}")
    return model.parts


class SemanticTask:
    """A RangeNet++ trained on labelled scans, its weights kept in lidar-bonnetal's three
    state dicts."""

    tool, key, unit, log_name, curves_name = "train_semantic", SEMANTIC_KEY, "scans", LOG, CURVES
    columns = (*LOOP_COLUMNS[:3], "loss", *LOOP_COLUMNS[3:], *SCORE_COLUMNS)

    def __init__(self, config: SemanticTrainingConfig) -> None:
        self.config = config
        self.per_step = config.batch_size
        self.summary = f"{config.backbone} on {config.channels}, "
        self.stored_config = config.to_dict()
        self.validation: SemanticValidation | None = None
        self.initial = None if config.init is None else initial_parts(config)

    @property
    def validating(self) -> bool:
        return self.validation is not None

    def load(self, processes: Processes) -> ScanSet:
        """The scans, their class frequencies and loss weights, and the validation scans."""
        config, count = self.config, self.config.in_channels
        self.device = processes.device
        sources = [labelled_source(s, config.geometry, count, config.cache) for s in config.train]
        if config.val and processes.main:
            val = [labelled_source(s, config.geometry, count, config.cache) for s in config.val]
            self.validation = SemanticValidation(ScanSet(val), config.val_scans, config.batch_size)
        self.frequencies = class_frequencies(sources, CLASSES)
        self.weights = class_weights(self.frequencies, config.epsilon_w).to(self.device)
        self.scans = ScanSet(sources)
        return self.scans

    def build(self, processes: Processes) -> tuple[nn.Module, torch.optim.Optimizer]:
        """The network behind its input scaling; SGD with momentum (lidar-bonnetal's) or Adam,
        both with the run's weight decay."""
        config = self.config
        self.network = RangeNet(config.network_config())
        if self.initial is not None:
            self.network.load_parts(self.initial)
        self.model = nn.Sequential(InputScaling(config.in_channels), self.network)
        net = data_parallel(self.model.to(processes.device), processes)
        parameters = self.network.parameters()
        if config.optimizer == "adam":
            adam = torch.optim.Adam(parameters, lr=config.lr, weight_decay=config.weight_decay)
            return net, adam
        sgd = torch.optim.SGD(
            parameters, lr=config.lr, momentum=config.momentum, weight_decay=config.weight_decay
        )
        return net, sgd

    def step(
        self, net: nn.Module, optimizer: torch.optim.Optimizer, indices: list[int], epoch: int
    ) -> torch.Tensor:
        config = self.config
        channels, labels = load_scans(
            self.scans,
            indices,
            config.seed,
            epoch,
            config.flip,
            config.roll,
            config.crop_width,
            config.pixel_drop,
        )
        optimizer.zero_grad(set_to_none=True)
        loss = segmentation_loss(
            net(channels.to(self.device)), labels.to(self.device), self.weights
        )
        loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()
        return loss.detach().cpu()[None]

    def validate(self) -> SegmentationScores:
        assert self.validation is not None
        return self.validation(self.model, self.device)

    def headline(self, scores: SegmentationScores) -> float | None:
        """1 - mean IoU over the validation pixels (lower is better)."""
        return None if scores.miou is None else 1.0 - scores.miou

    def cells(
        self, losses: torch.Tensor | None, scores: SegmentationScores | None
    ) -> dict[str, Any]:
        values = {} if losses is None else {"loss": float(losses[0])}
        return values if scores is None else {**values, **score_cells(scores)}

    def state(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """The three state dicts under lidar-bonnetal's names, and the class frequencies."""
        parts = {
            name: {key: value.detach().cpu() for key, value in state.items()}
            for name, state in self.network.part_state_dicts().items()
        }
        return parts, {"content": self.frequencies.tolist()}

    def restore(self, content: dict[str, Any]) -> None:
        self.network.load_parts({name: content[name] for name in self.network.part_state_dicts()})

    def plot(self, log: Path, out: Path) -> None:
        plot_semantic_curves(log, out)

    def export(self, out: Path) -> tuple[Path, Path]:
        """rangenet/ (lidar-bonnetal's directory) and its TorchScript export semantic.pt."""
        trained = RangeNet(self.config.network_config())
        trained.load_state_dict({k: v.cpu() for k, v in self.network.state_dict().items()})
        folder = out / BONNETAL_DIR
        model_dir = write_bonnetal(trained.eval(), self.config, self.frequencies, folder)
        bonnetal = read_bonnetal(model_dir)
        model_file = export_semantic_model(
            bonnetal.build(), bonnetal, out / MODEL_FILE, log=lambda _: None
        ).path
        return model_dir, model_file


def train_semantic(
    config: SemanticTrainingConfig, log: Callable[[str], None] = print
) -> SemanticTrainingResult:
    """Run `config` (continuing config.resume) in every process of a torchrun or initialised
    process group, rank 0 writing. Raises TrainingError (or a source's error) on a bad input."""
    end = run(SemanticTask(config), log)
    model_dir, model_file = end.exported or (None, None)
    return SemanticTrainingResult(
        end.checkpoint, model_dir, model_file, end.log, end.curves, end.position, end.scores
    )
