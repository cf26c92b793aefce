"""train under DistributedDataParallel: two gloo processes (spawned, file:// rendezvous) on tiny
data stay identical to each other and compute what one process computes with the same global
batch (to fp32 rounding: the batch statistics are synchronised, the gradients averaged); a run of
theirs resumed from a checkpoint repeats their uninterrupted one bit for bit.

Weights are compared through the first step's gradients (Adam's first moment): Adam divides each
gradient by its magnitude, so for the parameters whose true gradient is zero (a bias before a
batch norm: 1e-10 here) rounding alone decides the sign of a whole learning-rate step."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from pcpnet_ros.training import TrainingConfig, train

from model_presets import TINY

WORLD = 2


def _config(out: Path, cache: Path, batch_size: int) -> TrainingConfig:
    """Dropout off: its masks are drawn per process, so they cannot match one process's."""
    return TrainingConfig(
        train=("sim:seed=0,scans=14",),
        out=out,
        model=replace(TINY, dropout=0.0),
        batch_size=batch_size,
        gamma=0.5,
        max_steps=2,
        checkpoint_every=1,
        cache=cache,
        threads=1,
        export=False,
    )


def _quiet(_: str) -> None:
    """A log that drops every line."""


def _worker(rank: int, folder: Path) -> None:
    dist.init_process_group(
        "gloo", init_method=f"file://{folder / 'rendezvous'}", rank=rank, world_size=WORLD
    )
    try:
        config = _config(folder / "ddp", folder / "cache", batch_size=1)
        whole = train(config, _quiet)
        first = replace(config, out=folder / "first", max_steps=1)
        train(first, _quiet)
        resumed = replace(config, out=folder / "resumed", resume=first.out / "last.ckpt")
        assert train(resumed, _quiet).position.step == whole.position.step == 2
        weights = torch.load(whole.checkpoint, weights_only=True)["state_dict"]
        torch.save(weights, folder / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def _load(path: Path) -> dict[str, Any]:
    content: dict[str, Any] = torch.load(path, weights_only=True)
    return content


def _first_moments(path: Path) -> list[torch.Tensor]:
    return [state["exp_avg"] for state in _load(path)["optimizer_states"][0]["state"].values()]


def _first_loss(folder: Path) -> float:
    with (folder / "training.csv").open(newline="") as stream:
        return float(next(csv.DictReader(stream))["loss"])


def test_two_processes_match_one_with_the_same_global_batch(tmp_path: Path) -> None:
    mp.spawn(_worker, args=(tmp_path,), nprocs=WORLD, join=True)
    ddp = _load(tmp_path / "ddp" / "last.ckpt")["state_dict"]
    resumed = _load(tmp_path / "resumed" / "last.ckpt")["state_dict"]
    for rank in range(WORLD):
        weights = _load(tmp_path / f"rank{rank}.pt")
        assert all(torch.equal(value, weights[key]) for key, value in ddp.items())
    assert all(torch.equal(value, resumed[key]) for key, value in ddp.items())
    config = replace(_config(tmp_path / "single", tmp_path / "cache", batch_size=2), max_steps=1)
    single = train(config, _quiet)
    assert _first_loss(tmp_path / "ddp") == pytest.approx(_first_loss(single.log.parent), 1e-5)
    moments = zip(
        _first_moments(tmp_path / "first" / "last.ckpt"),
        _first_moments(single.checkpoint),
        strict=True,
    )
    for number, (theirs, mine) in enumerate(moments):
        error = float((theirs - mine).norm())
        assert error <= 2e-2 * float(mine.norm()) + 1e-8, number
