"""Training checkpoints, resumable exactly: what the loop (loop.py) writes and reads.

A checkpoint holds Lightning's epoch, global_step, optimizer_states and lr_schedulers, the
task's weights (train: what model/checkpoint.py reads, state_dict with PCPNet's names and
hyper_parameters with MODEL and DATA_CONFIG as in config/parameters.yaml, the authors'
Lightning layout; train_semantic: lidar-bonnetal's three state dicts), and under the task's
key (the task's) the rest of the run: its config, the data position, every
process's random states (python, numpy, torch) and the task's states (train's GradScaler).
Everything is tensors and plain containers, so torch.load(weights_only=True) reads it. Files
are written to a temporary name, synced and renamed over the old one.
"""

from __future__ import annotations

import os
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pcpnet_ros.training.errors import TrainingError

__all__ = [
    "LIGHTNING_VERSION",
    "Position",
    "random_state",
    "read_training_checkpoint",
    "restore_random_state",
    "save_atomically",
]

LIGHTNING_VERSION = "1.5.10"
"""The Lightning release whose checkpoint layout these files follow (the authors')."""


@dataclass(frozen=True)
class Position:
    """Where a run is: optimiser steps done, samples (windows) seen, training seconds so far."""

    step: int = 0
    samples: int = 0
    seconds: float = 0.0


def random_state() -> dict[str, Any]:
    """This process's python, numpy and torch (CPU and CUDA) random states, as tensors and
    plain values."""
    numpy_state = np.random.get_state(legacy=False)  # noqa: NPY002 (the global state)
    assert isinstance(numpy_state, dict)
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": {
            "key": torch.from_numpy(numpy_state["state"]["key"].astype(np.int64)),
            "pos": int(numpy_state["state"]["pos"]),
            "has_gauss": int(numpy_state["has_gauss"]),
            "gauss": float(numpy_state["gauss"]),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_initialized():  # type: ignore[no-untyped-call]
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_random_state(state: dict[str, Any]) -> None:
    """Inverse of random_state."""
    python = state["python"]
    random.setstate((python[0], tuple(python[1]), python[2]))
    numpy_state = state["numpy"]
    np.random.set_state(  # noqa: NPY002 (the global state)
        (
            "MT19937",
            numpy_state["key"].numpy().astype(np.uint32),
            numpy_state["pos"],
            numpy_state["has_gauss"],
            numpy_state["gauss"],
        )
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state:
        torch.cuda.set_rng_state_all(state["cuda"])


def save_atomically(content: dict[str, Any], path: Path) -> None:
    """torch.save `content` to a temporary file, fsync it and rename it over `path`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with temporary.open("wb") as stream:
        torch.save(content, stream)
        stream.flush()
        os.fsync(stream.fileno())
    temporary.replace(path)


def read_training_checkpoint(path: Path, key: str, tool: str) -> dict[str, Any]:
    """A checkpoint written by `tool`, holding its run's entry `key` (weights-only unpickling),
    or TrainingError."""
    if not path.is_file():
        raise TrainingError(f"--resume {path}: no such checkpoint file")
    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch fails in many ways on damaged or foreign files
        first = str(error).strip().splitlines()
        raise TrainingError(
            f"--resume {path}: not a readable checkpoint: {first[0] if first else error}"
        ) from None
    if not isinstance(content, dict) or key not in content:
        raise TrainingError(
            f"--resume {path}: not a checkpoint of `{tool}` (no {key!r}); to start from other "
            "weights use --init"
        )
    return content
