"""Training a RangeNet++ (SqueezeSegV2 or SqueezeSeg) on labelled scans, as lidar-bonnetal does:
cross-entropy (NLL of the clamped softmax) weighted per class by 1 / (frequency + epsilon_w),
the frequencies measured on the training scans and unlabeled weighted 0; SGD with momentum (or
Adam) and weight decay, learning rate decayed per epoch. The run's machinery is train's
(training/): the processes and synchronised batch norm of distributed.py, the Position and
random states of state.py (written atomically, resumed bit for bit), the CSV log of log.py and a
progress bar.

Written into the output folder: last.ckpt (the three lidar-bonnetal state dicts under their file
names, optimiser, scheduler, config, class weights, position, every rank's random states),
semantic.csv and semantic_curves.png, at the end the lidar-bonnetal model directory rangenet/
(arch_cfg.yaml, data_cfg.yaml, backbone, segmentation_decoder, segmentation_head: bonnetal.py
and lidar-bonnetal read it) and its TorchScript export semantic.pt (export_semantic_model).
Validation: metrics.segmentation_scores (mean IoU over the classes that occur), pixel accuracy.
"""

from __future__ import annotations

import contextlib
import csv
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
import yaml
from matplotlib import pyplot as plt
from torch import nn
from torch.nn import functional
from torch.utils.data.distributed import DistributedSampler
from tqdm import tqdm

from pcpnet_ros.labels import (
    COLOURS_BGR,
    LABEL_NAMES,
    LEARNING_MAP,
    LEARNING_MAP_INV,
    TRAINING_CLASSES,
)
from pcpnet_ros.metrics import SegmentationScores, confusion_matrix, segmentation_scores
from pcpnet_ros.range_image import KITTI_HDL64, SensorGeometry
from pcpnet_ros.semantics.bonnetal import ARCH_CFG, CHANNELS, DATA_CFG, read_bonnetal
from pcpnet_ros.semantics.export import export_semantic_model
from pcpnet_ros.semantics.rangenet import BACKBONES, RangeNet, RangeNetConfig
from pcpnet_ros.training.config import check_schedule, check_sources, default_cache
from pcpnet_ros.training.data import StepOrder
from pcpnet_ros.training.distributed import Processes, data_parallel, start
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.log import CsvLog, save_figure, series
from pcpnet_ros.training.semantic_data import (
    ScanSet,
    class_frequencies,
    labelled_source,
    load_scans,
)
from pcpnet_ros.training.state import (
    Position,
    random_state,
    read_training_checkpoint,
    restore_random_state,
    save_atomically,
)
from pcpnet_ros.training.trainer import deterministic, seed_everything

__all__ = [
    "BONNETAL_DIR",
    "CHANNEL_CHOICES",
    "OPTIMIZERS",
    "SEMANTIC_KEY",
    "InputScaling",
    "SemanticTrainingConfig",
    "SemanticTrainingResult",
    "class_weights",
    "segmentation_loss",
    "train_semantic",
]

CHECKPOINT, LOG, CURVES = "last.ckpt", "semantic.csv", "semantic_curves.png"
BONNETAL_DIR, MODEL_FILE = "rangenet", "semantic.pt"
"""File names in the output folder."""

SEMANTIC_KEY = "pcpnet_ros_semantic_training"
"""Checkpoint entry holding what a resumed run needs beyond the state dicts."""

CHANNEL_CHOICES = {"range": 1, "all": len(CHANNELS)}
"""--channels: range only, or range, x, y, z, remission."""

IMG_MEANS = (12.12, 10.88, 0.23, -1.04, 0.21)
IMG_STDS = (12.32, 11.47, 6.91, 0.86, 0.16)
"""lidar-bonnetal's SemanticKITTI input scaling (arch_cfg.yaml img_means / img_stds)."""

EXACT_FIELDS = (
    "train",
    "val",
    "backbone",
    "channels",
    "geometry",
    "dropout",
    "batch_size",
    "lr",
    "optimizer",
    "momentum",
    "weight_decay",
    "gamma",
    "epsilon_w",
    "flip",
    "roll",
    "crop_width",
    "seed",
    "val_scans",
)
"""Fields a resumed run must share with its checkpoint to continue it exactly."""

CLASSES = len(TRAINING_CLASSES)

OPTIMIZERS = ("sgd", "adam")
"""--optimizer: lidar-bonnetal's SGD with momentum, or Adam (far fewer steps on a small budget)."""


@dataclass(frozen=True)
class SemanticTrainingConfig:
    """A RangeNet++ training run; defaults are lidar-bonnetal's squeezesegV2 arch_cfg.yaml
    except the batch (8 there, 2 here for CPUs). A step is one SGD step of batch_size x
    processes scans."""

    train: tuple[str, ...]
    out: Path
    val: tuple[str, ...] = ()
    backbone: str = "squeezesegV2"
    channels: str = "range"
    geometry: SensorGeometry = KITTI_HDL64
    dropout: float = 0.01
    epochs: int = 150
    max_steps: int | None = None
    batch_size: int = 2
    lr: float = 0.002
    optimizer: str = "sgd"
    momentum: float = 0.9
    weight_decay: float = 0.0001
    gamma: float = 0.99
    epsilon_w: float = 0.001
    flip: bool = True
    roll: bool = True
    crop_width: int | None = None
    seed: int = 0
    checkpoint_every: int = 100
    val_every: int = 0
    val_scans: int = 32
    cache: Path = field(default_factory=default_cache)
    device: str = "cpu"
    threads: int | None = None
    resume: Path | None = None
    export: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "train", tuple(self.train))
        object.__setattr__(self, "val", tuple(self.val))
        check_sources(self.train, self.val, "labelled scans")
        if self.backbone not in BACKBONES:
            raise TrainingError(f"--backbone {self.backbone}: choose from {BACKBONES}")
        if self.channels not in CHANNEL_CHOICES:
            raise TrainingError(f"--channels {self.channels}: choose from {list(CHANNEL_CHOICES)}")
        if self.geometry.width % 16:
            raise TrainingError(
                f"image width {self.geometry.width}: RangeNet++ needs a multiple of 16"
            )
        if self.crop_width is not None and (
            self.crop_width % 16 or not 16 <= self.crop_width <= self.geometry.width
        ):
            raise TrainingError(
                f"--crop-width {self.crop_width}: give a multiple of 16 up to the image width "
                f"{self.geometry.width}"
            )
        check_schedule(
            {
                "--epochs": self.epochs,
                "--batch-size": self.batch_size,
                "--checkpoint-every": self.checkpoint_every,
                "--val-scans": self.val_scans,
            },
            self.max_steps,
            self.threads,
            self.val_every,
        )
        if not self.lr > 0 or not 0 < self.gamma <= 1 or not self.epsilon_w > 0:
            raise TrainingError(
                f"need --lr > 0, 0 < --gamma <= 1 and --epsilon-w > 0; got {self.lr}, "
                f"{self.gamma} and {self.epsilon_w}"
            )
        if self.optimizer not in OPTIMIZERS:
            raise TrainingError(f"--optimizer {self.optimizer}: choose from {OPTIMIZERS}")
        if not 0 <= self.dropout < 1 or self.momentum < 0 or self.weight_decay < 0:
            raise TrainingError(
                f"need 0 <= --dropout < 1, --momentum >= 0 and --weight-decay >= 0; got "
                f"{self.dropout}, {self.momentum} and {self.weight_decay}"
            )

    @property
    def in_channels(self) -> int:
        """Network input channels: 1 (range) or 5."""
        return CHANNEL_CHOICES[self.channels]

    def network_config(self) -> RangeNetConfig:
        """The RangeNet++ this run trains."""
        return RangeNetConfig(self.backbone, self.in_channels, CLASSES, self.dropout, self.dropout)

    def to_dict(self) -> dict[str, Any]:
        """Plain values, as stored in checkpoints."""
        values = asdict(self)
        values["geometry"] = self.geometry.to_dict()
        values["train"], values["val"] = list(self.train), list(self.val)
        for name, value in values.items():
            if isinstance(value, Path):
                values[name] = str(value)
        return values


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


def class_weights(frequencies: npt.NDArray[np.float64], epsilon_w: float) -> torch.Tensor:
    """lidar-bonnetal's loss weights: 1 / (content + epsilon_w), 0 for unlabeled (ignored)."""
    weights = 1.0 / (torch.from_numpy(frequencies).float() + epsilon_w)
    weights[0] = 0.0
    return weights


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


def segmentation_loss(
    probabilities: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """Weighted NLL of log(softmax clamped at 1e-8) (lidar-bonnetal's xentropy), the weighted
    mean over pixels; 0 (with a gradient) for a batch of unlabeled pixels only."""
    losses = functional.nll_loss(
        torch.log(probabilities.clamp(min=1e-8)), labels, weight=weights, reduction="sum"
    )
    return losses / weights[labels].sum().clamp(min=1e-12)


class SemanticValidation:
    """`count` scans evenly spaced over the validation sources, scored on demand."""

    def __init__(self, scans: ScanSet, count: int, batch: int) -> None:
        picks = np.linspace(0, len(scans) - 1, min(count, len(scans))).round().astype(int)
        self.scans, self.indices, self.batch = scans, sorted(set(picks.tolist())), batch

    def __call__(self, network: nn.Module, device: torch.device) -> SegmentationScores:
        """The network's scores (eval mode, left in train mode)."""
        network.eval()
        confusion = np.zeros((CLASSES, CLASSES), dtype=np.int64)
        for first in range(0, len(self.indices), self.batch):
            chosen = self.indices[first : first + self.batch]
            channels = torch.from_numpy(np.stack([self.scans[i][0] for i in chosen]))
            labels = torch.from_numpy(np.stack([self.scans[i][1] for i in chosen])).long()
            with torch.inference_mode():
                predicted = network(channels.to(device)).argmax(dim=1).cpu()
            confusion += confusion_matrix(predicted, labels, CLASSES)
        network.train()
        return segmentation_scores(confusion)


def _columns() -> list[str]:
    names = [f"val_iou_{name}" for name in TRAINING_CLASSES[1:]]
    return ["step", "epoch", "samples", "loss", "lr", "seconds", "val_miou", "val_accuracy", *names]


def _row(
    values: dict[str, float | int | None], scores: SegmentationScores | None
) -> dict[str, Any]:
    if scores is None:
        return values
    per_class = zip(TRAINING_CLASSES[1:], scores.iou[1:], strict=True)
    return {
        **values,
        "val_miou": scores.miou,
        "val_accuracy": scores.accuracy,
        **{f"val_iou_{name}": value for name, value in per_class},
    }


def plot_semantic_curves(log: Path, out: Path) -> None:
    """Training loss and validation mean IoU of the CSV `log` against samples seen, as PNG."""
    with log.open(newline="") as stream:
        rows = list(csv.DictReader(stream))
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    left.plot(*series(rows, "loss"), label="weighted cross-entropy")
    left.set(xlabel="samples seen", ylabel="training loss", title="training loss")
    left.legend()
    right.plot(*series(rows, "val_miou"), marker="o", label="RangeNet++")
    right.set(xlabel="samples seen", ylabel="mean IoU", title="validation")
    right.legend()
    save_figure(figure, out)


def _write_bonnetal(
    network: RangeNet,
    config: SemanticTrainingConfig,
    frequencies: npt.NDArray[np.float64],
    folder: Path,
) -> Path:
    """The lidar-bonnetal model directory of `network` (replacing `folder` whole)."""
    geometry, range_only = config.geometry, config.channels == "range"
    arch = {
        "train": {
            "loss": "xentropy",
            "max_epochs": config.epochs,
            "lr": config.lr,
            "momentum": config.momentum,
            "lr_decay": config.gamma,
            "w_decay": config.weight_decay,
            "batch_size": config.batch_size,
            "epsilon_w": config.epsilon_w,
        },
        "backbone": {
            "name": config.backbone,
            "input_depth": {"range": True, "xyz": not range_only, "remission": not range_only},
            "dropout": config.dropout,
            "OS": 16,
        },
        "decoder": {"name": config.backbone, "dropout": config.dropout},
        "head": {"name": "segmentation", "dropout": config.dropout},
        "post": {"CRF": {"use": False}, "KNN": {"use": False}},
        "dataset": {
            "sensor": {
                "name": "pcpnet_ros",
                "type": "spherical",
                "fov_up": geometry.fov_up_deg,
                "fov_down": geometry.fov_down_deg,
                "img_prop": {"width": geometry.width, "height": geometry.height},
                "img_means": list(IMG_MEANS),
                "img_stds": list(IMG_STDS),
            }
        },
    }
    data = {
        "name": "pcpnet_ros",
        "labels": dict(LABEL_NAMES),
        "color_map": {raw: list(colour) for raw, colour in COLOURS_BGR.items()},
        "content": {LEARNING_MAP_INV[c]: float(frequencies[c]) for c in range(CLASSES)},
        "learning_map": dict(LEARNING_MAP),
        "learning_map_inv": dict(LEARNING_MAP_INV),
        "learning_ignore": {c: c == 0 for c in range(CLASSES)},
    }
    temporary = folder.with_name(f".{folder.name}.tmp")
    shutil.rmtree(temporary, ignore_errors=True)
    temporary.mkdir(parents=True)
    (temporary / ARCH_CFG).write_text(yaml.safe_dump(arch, sort_keys=False))
    (temporary / DATA_CFG).write_text(yaml.safe_dump(data, sort_keys=False))
    for name, state in network.part_state_dicts().items():
        torch.save({key: value.detach().cpu() for key, value in state.items()}, temporary / name)
    shutil.rmtree(folder, ignore_errors=True)
    temporary.replace(folder)
    return folder


def _optimizer(config: SemanticTrainingConfig, network: nn.Module) -> torch.optim.Optimizer:
    """SGD with momentum (lidar-bonnetal's) or Adam, both with the run's weight decay."""
    if config.optimizer == "adam":
        return torch.optim.Adam(
            network.parameters(), lr=config.lr, weight_decay=config.weight_decay
        )
    return torch.optim.SGD(
        network.parameters(),
        lr=config.lr,
        momentum=config.momentum,
        weight_decay=config.weight_decay,
    )


@contextlib.contextmanager
def _threads(count: int | None) -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(count or before)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train_semantic(
    config: SemanticTrainingConfig, log: Callable[[str], None] = print
) -> SemanticTrainingResult:
    """Run `config` (continuing config.resume) in every process of a torchrun or initialised
    process group, rank 0 writing. Raises TrainingError (or a source's error) on a bad input."""
    processes = start(config.device)
    with _threads(config.threads), deterministic():
        return _train(config, processes, log if processes.main else lambda _: None)


def _train(
    config: SemanticTrainingConfig, processes: Processes, log: Callable[[str], None]
) -> SemanticTrainingResult:
    out, count = config.out, config.in_channels
    if not processes.main:
        processes.barrier()  # rank 0 builds the caches first
    sources = [labelled_source(s, config.geometry, count, config.cache) for s in config.train]
    validation = None
    if config.val and processes.main:
        val_sources = [labelled_source(s, config.geometry, count, config.cache) for s in config.val]
        validation = SemanticValidation(ScanSet(val_sources), config.val_scans, config.batch_size)
    if processes.main:
        processes.barrier()
    scans = ScanSet(sources)
    sampler: DistributedSampler[int] = DistributedSampler(
        scans,
        processes.world,
        processes.rank,
        shuffle=True,
        seed=config.seed,
        drop_last=True,
    )
    steps_per_epoch = len(sampler) // config.batch_size
    if steps_per_epoch == 0:
        raise TrainingError(
            f"{len(scans)} training scans are fewer than one step's batch ({config.batch_size} x "
            f"{processes.world} processes)"
        )
    total = config.epochs * steps_per_epoch
    total = total if config.max_steps is None else min(total, config.max_steps)
    frequencies = class_frequencies(sources, CLASSES)
    weights = class_weights(frequencies, config.epsilon_w).to(processes.device)

    torch.manual_seed(config.seed)
    network = RangeNet(config.network_config()).to(processes.device)
    model = nn.Sequential(InputScaling(count), network).to(processes.device)
    net = data_parallel(model, processes)
    optimizer = _optimizer(config, network)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, config.gamma)
    position = Position()
    if config.resume is not None:
        position = _resume(config, processes, network, optimizer, scheduler)
    else:
        seed_everything(config.seed, processes.rank)
    log(
        f"[train_semantic] {len(scans)} scans from {len(sources)} source(s), {steps_per_epoch} "
        f"steps of {config.batch_size * processes.world} scans per epoch, steps {position.step} "
        f"-> {total}, {config.backbone} on {config.channels}, {processes.world} process(es) on "
        f"{processes.device}"
    )
    kept = position.step if config.resume else None
    csv_log = CsvLog(out / LOG, _columns(), kept) if processes.main else None
    scores = None
    if validation is not None and csv_log is not None and position.step == 0:
        scores = validation(model, processes.device)
        csv_log.append(_row({"step": 0, "epoch": 0, "samples": 0}, scores))
    processes.barrier()
    started = time.perf_counter() - position.seconds
    step_order = StepOrder(sampler, steps_per_epoch, config.batch_size)
    bar = tqdm(
        total=total,
        initial=position.step,
        unit="step",
        desc="train_semantic",
        disable=None if processes.main else True,
    )
    while position.step < total:
        epoch, index, chosen = step_order(position.step)
        channels, labels = load_scans(
            scans, chosen, config.seed, epoch, config.flip, config.roll, config.crop_width
        )
        lr = optimizer.param_groups[0]["lr"]
        optimizer.zero_grad(set_to_none=True)
        loss = segmentation_loss(
            net(channels.to(processes.device)), labels.to(processes.device), weights
        )
        loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()
        mean_loss = float(processes.mean(loss.detach().cpu()[None])[0])
        epoch_end = index == steps_per_epoch - 1
        if epoch_end:
            scheduler.step()
        position = Position(
            position.step + 1,
            position.samples + config.batch_size * processes.world,
            time.perf_counter() - started,
        )
        step, last = position.step, position.step == total
        validating = validation is not None and (
            last or (step % config.val_every == 0 if config.val_every else epoch_end)
        )
        scores = validation(model, processes.device) if validation and validating else None
        processes.barrier()
        values: dict[str, float | int | None] = {
            "step": step,
            "epoch": epoch,
            "samples": position.samples,
            "loss": mean_loss,
            "lr": lr,
            "seconds": position.seconds,
        }
        if csv_log is not None:
            csv_log.append(_row(values, scores))
        if last or step % config.checkpoint_every == 0:
            states = processes.gather(random_state())
            if processes.main:
                _write_checkpoint(
                    out / CHECKPOINT,
                    config,
                    network,
                    optimizer,
                    scheduler,
                    position,
                    step // steps_per_epoch,
                    states,
                    frequencies,
                )
        if processes.main and scores is not None:
            plot_semantic_curves(out / LOG, out / CURVES)
        bar.set_postfix(loss=f"{mean_loss:.4f}", lr=f"{lr:.2e}")
        bar.update()
    bar.close()
    model_dir = model_file = None
    if processes.main:
        if not (out / CURVES).is_file():
            plot_semantic_curves(out / LOG, out / CURVES)
        if config.export:
            trained = RangeNet(config.network_config())
            trained.load_state_dict({k: v.cpu() for k, v in network.state_dict().items()})
            model_dir = _write_bonnetal(trained.eval(), config, frequencies, out / BONNETAL_DIR)
            bonnetal = read_bonnetal(model_dir)
            model_file = export_semantic_model(
                bonnetal.build(), bonnetal, out / MODEL_FILE, log=lambda _: None
            ).path
    processes.barrier()
    return SemanticTrainingResult(
        out / CHECKPOINT, model_dir, model_file, out / LOG, out / CURVES, position, scores
    )


def _write_checkpoint(
    path: Path,
    config: SemanticTrainingConfig,
    network: RangeNet,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    position: Position,
    epoch: int,
    random_states: list[dict[str, Any]],
    frequencies: npt.NDArray[np.float64],
) -> None:
    """The run's checkpoint, atomically: the three state dicts under lidar-bonnetal's names."""
    parts = {
        name: {key: value.detach().cpu() for key, value in state.items()}
        for name, state in network.part_state_dicts().items()
    }
    content = {
        "epoch": epoch,
        "global_step": position.step,
        **parts,
        "optimizer_states": [optimizer.state_dict()],
        "lr_schedulers": [scheduler.state_dict()],
        SEMANTIC_KEY: {
            "config": config.to_dict(),
            "position": asdict(position),
            "content": frequencies.tolist(),
            "random_states": random_states,
        },
    }
    save_atomically(content, path)


def _resume(
    config: SemanticTrainingConfig,
    processes: Processes,
    network: RangeNet,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
) -> Position:
    """Load a checkpoint's weights and states into the run; TrainingError if it differs."""
    assert config.resume is not None
    content = read_training_checkpoint(config.resume, SEMANTIC_KEY, "train_semantic")
    stored = content[SEMANTIC_KEY]
    mine = config.to_dict()
    different = [name for name in EXACT_FIELDS if stored["config"].get(name) != mine[name]]
    if different:
        raise TrainingError(
            f"--resume {config.resume}: it was trained with other {', '.join(different)}; "
            "resume with the options it was started with"
        )
    states = stored["random_states"]
    if len(states) != processes.world:
        raise TrainingError(
            f"--resume {config.resume}: it was trained by {len(states)} process(es), not "
            f"{processes.world}: resume with as many"
        )
    network.load_parts({name: content[name] for name in network.part_state_dicts()})
    optimizer.load_state_dict(content["optimizer_states"][0])
    scheduler.load_state_dict(content["lr_schedulers"][0])
    restore_random_state(states[processes.rank])
    return Position(**stored["position"])
