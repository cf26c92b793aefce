"""What every training run shares, whatever it trains: its sources, output folder, schedule,
optimiser step size and decay, augmentation switches, seed, cadence of checkpoints and
validation, cache, device, threads, resumption and export. Both task configs extend RunControl,
and training/options.py declares these fields once as command-line options."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from pcpnet_ros.training.errors import TrainingError

__all__ = ["RunControl", "check_schedule", "check_sources", "default_cache"]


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


@dataclass(frozen=True, kw_only=True)
class RunControl:
    """The run-control fields of a training run; a task's config extends it with what it
    trains and gives its own epochs and lr defaults. Checked on construction."""

    SOURCES: ClassVar[str] = "scans"
    """What the training sources must hold, as the --train refusal names it."""

    train: tuple[str, ...]
    out: Path
    val: tuple[str, ...] = ()
    epochs: int
    max_steps: int | None = None
    batch_size: int = 2
    lr: float
    gamma: float = 0.99
    flip: bool = True
    roll: bool = True
    seed: int = 0
    checkpoint_every: int = 100
    val_every: int = 0
    cache: Path = field(default_factory=default_cache)
    device: str = "cpu"
    threads: int | None = None
    resume: Path | None = None
    export: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "train", tuple(self.train))
        object.__setattr__(self, "val", tuple(self.val))
        check_sources(self.train, self.val, self.SOURCES)
        check_schedule(self.counts(), self.max_steps, self.threads, self.val_every)

    def counts(self) -> dict[str, int]:
        """Option -> value of the fields that must be at least 1."""
        return {
            "--epochs": self.epochs,
            "--batch-size": self.batch_size,
            "--checkpoint-every": self.checkpoint_every,
        }

    def to_dict(self) -> dict[str, Any]:
        """Plain values (lists, strings, numbers; nested configs as asdict makes them), as
        stored in checkpoints."""
        values = asdict(self)
        values["train"], values["val"] = list(self.train), list(self.val)
        for name, value in values.items():
            if isinstance(value, Path):
                values[name] = str(value)
        return values
