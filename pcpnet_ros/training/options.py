"""The run-control options of train and train_semantic, declared once: one option per
RunControl field, its default the tool's config class's, its help the tool's wording."""

from __future__ import annotations

import argparse
from dataclasses import MISSING, dataclass, fields
from pathlib import Path
from typing import Any

from pcpnet_ros.training.run_control import RunControl

__all__ = ["RunHelp", "add_run_options", "config_defaults", "run_options"]


@dataclass(frozen=True)
class RunHelp:
    """How a tool describes the run-control options whose meaning depends on what it trains."""

    train: str
    val: str
    batch_size: str
    lr: str
    cache: str
    export: str
    flip: str | None = None
    roll: str | None = None


def config_defaults(config: type[RunControl]) -> dict[str, Any]:
    """Field name -> default of a config class (factories called): what its options default to."""
    defaults = {}
    for field in fields(config):
        if field.default is not MISSING:
            defaults[field.name] = field.default
        elif field.default_factory is not MISSING:
            defaults[field.name] = field.default_factory()
    return defaults


def add_run_options(
    parser: argparse.ArgumentParser, config: type[RunControl], texts: RunHelp
) -> None:
    """Declare every RunControl field on `parser` as an option, with `config`'s defaults."""
    default = config_defaults(config)
    parser.add_argument(
        "--train", action="append", default=[], metavar="SOURCE", required=True, help=texts.train
    )
    parser.add_argument("--val", action="append", default=[], metavar="SOURCE", help=texts.val)
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--epochs", type=int, default=default["epochs"])
    parser.add_argument("--max-steps", type=int, help="stop after this many optimiser steps")
    parser.add_argument(
        "--batch-size", type=int, default=default["batch_size"], help=texts.batch_size
    )
    parser.add_argument("--lr", type=float, default=default["lr"], help=texts.lr)
    parser.add_argument(
        "--gamma", type=float, default=default["gamma"], help="learning-rate decay per epoch"
    )
    switch = argparse.BooleanOptionalAction
    parser.add_argument("--flip", action=switch, default=default["flip"], help=texts.flip)
    parser.add_argument("--roll", action=switch, default=default["roll"], help=texts.roll)
    parser.add_argument("--seed", type=int, default=default["seed"])
    parser.add_argument(
        "--checkpoint-every", type=int, default=default["checkpoint_every"], help="steps"
    )
    parser.add_argument(
        "--val-every", type=int, default=default["val_every"], help="steps (0: each epoch's end)"
    )
    parser.add_argument("--cache", type=Path, default=default["cache"], help=texts.cache)
    parser.add_argument("--device", default=default["device"], help="cpu or cuda")
    parser.add_argument("--threads", type=int, help="torch threads per process")
    parser.add_argument("--resume", type=Path, help="continue the run of this checkpoint exactly")
    parser.add_argument("--export", action=switch, default=default["export"], help=texts.export)


def run_options(args: argparse.Namespace) -> dict[str, Any]:
    """The RunControl fields of parsed arguments, as keyword arguments of a config class."""
    values = {field.name: getattr(args, field.name) for field in fields(RunControl)}
    values["train"], values["val"] = tuple(args.train), tuple(args.val)
    return values
