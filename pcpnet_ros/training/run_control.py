"""What every training run shares, whatever it trains: its sources, output folder, schedule,
optimiser step size and decay, augmentation switches, seed, cadence of checkpoints and
validation, cache, device, threads, resumption and export. Both task configs extend RunControl;
each field is its command-line option too (training/options.py)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.options import declared, exact_fields, flag_name, option

__all__ = ["RunControl", "check_sources", "default_cache"]


def check_sources(train: tuple[str, ...], val: tuple[str, ...], kind: str) -> None:
    """TrainingError unless there is a training source and no source is in both splits."""
    if not train:
        raise TrainingError(f"--train: give at least one source of {kind}")
    shared = sorted(set(train) & set(val))
    if shared:
        raise TrainingError(f"--val {shared[0]}: also a --train source (split by source)")


def default_cache() -> Path:
    """$XDG_CACHE_HOME/pcpnet_ros/range_images (default ~/.cache/...)."""
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "pcpnet_ros" / "range_images"


@dataclass(frozen=True, kw_only=True)
class RunControl:
    """The run-control fields of a training run; a task's config extends it with what it
    trains, gives its own epochs and lr defaults and words the options in HELP. Checked on
    construction: sources, counts (Option.at_least), choices, lr and gamma here, the rest by
    the task's config."""

    SOURCES: ClassVar[str] = "scans"
    """What the training sources must hold, as the --train refusal names it."""
    HELP: ClassVar[Mapping[str, str]] = {}
    """Field -> the task's help of its option, where it depends on what is trained."""

    train: tuple[str, ...] = field(metadata=option(metavar="SOURCE", exact=True))
    out: Path = field(metadata=option(help="output folder"))
    val: tuple[str, ...] = field(default=(), metadata=option(metavar="SOURCE", exact=True))
    epochs: int = field(metadata=option(at_least=1))
    max_steps: int | None = field(
        default=None, metadata=option(at_least=1, help="stop after this many optimiser steps")
    )
    batch_size: int = field(default=2, metadata=option(at_least=1, exact=True))
    lr: float = field(metadata=option(exact=True))
    gamma: float = field(
        default=0.99, metadata=option(exact=True, help="learning-rate decay per epoch")
    )
    flip: bool = field(default=True, metadata=option(exact=True))
    roll: bool = field(default=True, metadata=option(exact=True))
    seed: int = field(default=0, metadata=option(exact=True))
    checkpoint_every: int = field(default=100, metadata=option(at_least=1, help="steps"))
    val_every: int = field(
        default=0, metadata=option(at_least=0, help="steps (0: each epoch's end)")
    )
    cache: Path = field(default_factory=default_cache, metadata=option())
    device: str = field(default="cpu", metadata=option(help="cpu or cuda"))
    threads: int | None = field(
        default=None, metadata=option(at_least=1, help="torch threads per process")
    )
    resume: Path | None = field(
        default=None, metadata=option(help="continue the run of this checkpoint exactly")
    )
    export: bool = field(default=True, metadata=option())

    def __post_init__(self) -> None:
        object.__setattr__(self, "train", tuple(self.train))
        object.__setattr__(self, "val", tuple(self.val))
        check_sources(self.train, self.val, self.SOURCES)
        for item in fields(self):
            spec = declared(type(self), item.name)
            value = getattr(self, item.name)
            if spec is None or value is None:
                continue
            if spec.at_least is not None and value < spec.at_least:
                raise TrainingError(
                    f"{flag_name(item.name)} {value}: need at least {spec.at_least}"
                )
            if spec.choices is not None and value not in spec.choices:
                raise TrainingError(
                    f"{flag_name(item.name)} {value}: choose from {tuple(spec.choices)}"
                )
        if not self.lr > 0 or not 0 < self.gamma <= 1:
            raise TrainingError(
                f"need --lr > 0 and 0 < --gamma <= 1; got {self.lr} and {self.gamma}"
            )

    @classmethod
    def exact_fields(cls) -> tuple[str, ...]:
        """The fields a resumed run must share with its checkpoint to continue it exactly."""
        return exact_fields(cls)

    def to_dict(self) -> dict[str, Any]:
        """Plain values (lists, strings, numbers; nested configs as asdict makes them), as
        stored in checkpoints."""
        values = asdict(self)
        values["train"], values["val"] = list(self.train), list(self.val)
        for name, value in values.items():
            if isinstance(value, Path):
                values[name] = str(value)
        return values
