"""What a training run does, as one frozen dataclass; checked before anything is read."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pcpnet_ros.model.config import DEFAULT, PCPNetConfig
from pcpnet_ros.precision import PRECISIONS
from pcpnet_ros.training.errors import TrainingError

__all__ = [
    "EXACT_FIELDS",
    "PRECISIONS",
    "TrainingConfig",
    "check_schedule",
    "check_sources",
    "default_cache",
]

EXACT_FIELDS = (
    "train",
    "val",
    "model",
    "batch_size",
    "accumulate",
    "lr",
    "gamma",
    "chamfer_weight",
    "chamfer_points",
    "flip",
    "roll",
    "seed",
    "val_windows",
    "precision",
    "semantic_weight",
)
"""Fields a resumed run must share with its checkpoint to continue it exactly."""


def check_sources(train: tuple[str, ...], val: tuple[str, ...], kind: str) -> None:
    """TrainingError unless there is a training source and no source is in both splits."""
    if not train:
        raise TrainingError(f"--train: give at least one source of {kind}")
    shared = sorted(set(train) & set(val))
    if shared:
        raise TrainingError(f"--val {shared[0]}: also a --train source (split by source)")


def check_schedule(
    counts: dict[str, int], max_steps: int | None, threads: int | None, val_every: int
) -> None:
    """TrainingError unless every count (option -> value), --max-steps and --threads (when
    given) are at least 1 and --val-every is at least 0."""
    optional = {"--max-steps": max_steps, "--threads": threads}
    positive = {**counts, **{k: v for k, v in optional.items() if v is not None}}
    for option, value in positive.items():
        if value < 1:
            raise TrainingError(f"{option} {value}: need at least 1")
    if val_every < 0:
        raise TrainingError(f"--val-every {val_every}: need 0 (each epoch) or more")


def default_cache() -> Path:
    """$XDG_CACHE_HOME/pcpnet_ros/range_images (default ~/.cache/...)."""
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "pcpnet_ros" / "range_images"


@dataclass(frozen=True)
class TrainingConfig:
    """A PCPNet training run: data, loss, optimiser, augmentation, schedule of checkpoints and
    validation. A step is one optimiser step of batch_size x accumulate x processes windows."""

    train: tuple[str, ...]
    out: Path
    val: tuple[str, ...] = ()
    model: PCPNetConfig = DEFAULT
    init: Path | None = None
    epochs: int = 50
    max_steps: int | None = None
    batch_size: int = 2
    accumulate: int = 1
    lr: float = 1e-3
    gamma: float = 0.99
    chamfer_weight: float = 0.0
    chamfer_points: int = 4096
    flip: bool = True
    roll: bool = True
    seed: int = 0
    checkpoint_every: int = 100
    val_every: int = 0
    val_windows: int = 32
    cache: Path = field(default_factory=default_cache)
    device: str = "cpu"
    precision: str = "fp32"
    threads: int | None = None
    resume: Path | None = None
    export: bool = True
    semantic_model: Path | None = None
    semantic_weight: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "train", tuple(self.train))
        object.__setattr__(self, "val", tuple(self.val))
        check_sources(self.train, self.val, "training scans")
        check_schedule(
            {
                "--epochs": self.epochs,
                "--batch-size": self.batch_size,
                "--accumulate": self.accumulate,
                "--chamfer-points": self.chamfer_points,
                "--checkpoint-every": self.checkpoint_every,
                "--val-windows": self.val_windows,
            },
            self.max_steps,
            self.threads,
            self.val_every,
        )
        if not self.lr > 0 or not 0 < self.gamma <= 1 or self.chamfer_weight < 0:
            raise TrainingError(
                f"need --lr > 0, 0 < --gamma <= 1 and --chamfer-weight >= 0; got {self.lr}, "
                f"{self.gamma} and {self.chamfer_weight}"
            )
        if self.semantic_model is None and self.semantic_weight is not None:
            raise TrainingError("--semantic-weight: give the network with --semantic-model")
        if self.semantic_model is not None:  # alpha_S = 1 as the authors' PCPNet-Semantic
            weight = 1.0 if self.semantic_weight is None else self.semantic_weight
            if not weight >= 0:
                raise TrainingError(f"--semantic-weight {weight}: need 0 or more")
            object.__setattr__(self, "semantic_weight", weight)
        if self.precision not in PRECISIONS:
            raise TrainingError(f"--precision {self.precision}: choose from {PRECISIONS}")
        if self.precision != "fp32" and not self.device.startswith("cuda"):
            raise TrainingError(f"--precision {self.precision}: mixed precision needs CUDA")

    def to_dict(self) -> dict[str, Any]:
        """Plain values (lists, strings, numbers), as stored in checkpoints."""
        values = asdict(self)
        values["model"] = self.model.to_dict()
        values["train"], values["val"] = list(self.train), list(self.val)
        for name, value in values.items():
            if isinstance(value, Path):
                values[name] = str(value)
        return values

    def mismatches(self, stored: dict[str, Any]) -> list[str]:
        """EXACT_FIELDS in which a checkpoint's stored config differs from this one."""
        mine = self.to_dict()
        return [name for name in EXACT_FIELDS if stored.get(name) != mine[name]]
