"""Training checkpoints, resumable exactly: what the loop (loop.py) writes and reads.

A checkpoint holds Lightning's epoch, global_step, optimizer_states and lr_schedulers, the
task's weights (train: what model/checkpoint.py reads, state_dict with PCPNet's names and
hyper_parameters with MODEL and DATA_CONFIG as in config/parameters.yaml, the authors'
Lightning layout; train_semantic: lidar-bonnetal's three state dicts), and under the task's
key ("pcpnet_ros_training" for train) the rest of the run: its config, the data position, every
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

from pcpnet_ros.model.config import PCPNetConfig
from pcpnet_ros.training.errors import TrainingError

__all__ = [
    "LIGHTNING_VERSION",
    "TRAINING_KEY",
    "Position",
    "hyper_parameters",
    "random_state",
    "read_training_checkpoint",
    "restore_random_state",
    "save_atomically",
]

LIGHTNING_VERSION = "1.5.10"
"""The Lightning release whose checkpoint layout these files follow (the authors')."""

TRAINING_KEY = "pcpnet_ros_training"
"""Entry holding what a resumed run needs beyond Lightning's keys."""


@dataclass(frozen=True)
class Position:
    """Where a run is: optimiser steps done, samples (windows) seen, training seconds so far."""

    step: int = 0
    samples: int = 0
    seconds: float = 0.0


def hyper_parameters(config: PCPNetConfig, training: dict[str, Any]) -> dict[str, Any]:
    """The YAML config of the reference implementation for `config` (MODEL, DATA_CONFIG, TRAIN),
    with the heads, feed-forward width and dropout it hard-codes recorded too."""
    geometry = config.geometry
    model = {
        "N_PAST_STEPS": config.past_steps,
        "N_FUTURE_STEPS": config.future_steps,
        "MASK_THRESHOLD": config.mask_threshold,
        "USE": {"XYZ": False, "INTENSITY": False},
        "CHANNELS": list(config.channels),
        "SKIP_IF_CHANNEL_SIZE": list(config.skip_if_channel_size),
        "TRANSFORMER_H_LAYERS": config.transformer_h_layers,
        "TRANSFORMER_W_LAYERS": config.transformer_w_layers,
        "CIRCULAR_PADDING": config.circular_padding,
        "NORM": "batch",
        "N_HEADS": config.heads,
        "FEEDFORWARD": config.feedforward,
        "DROPOUT": config.dropout,
        "RESIDUAL": config.residual,
        "PRIOR": config.prior,
        "MOTION_INPUT": config.motion_input,
    }
    data = {
        "HEIGHT": geometry.height,
        "WIDTH": geometry.width,
        "FOV_UP": geometry.fov_up_deg,
        "FOV_DOWN": geometry.fov_down_deg,
        "MIN_RANGE": geometry.min_range,
        "MAX_RANGE": geometry.max_range,
        "MEAN": list(config.mean),
        "STD": list(config.std),
    }
    train = {
        "LR": training["lr"],
        "LR_EPOCH": 1,
        "LR_DECAY": training["gamma"],
        "MAX_EPOCH": training["epochs"],
        "BATCH_SIZE": training["batch_size"],
        "ACC_BATCHES": training["accumulate"],
        "LOSS_WEIGHT_CHAMFER_DISTANCE": training["chamfer_weight"],
        "LOSS_WEIGHT_SEMANTIC": training.get("semantic_weight") or 0.0,
    }
    return {"MODEL": model, "DATA_CONFIG": data, "TRAIN": train}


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


def read_training_checkpoint(
    path: Path, key: str = TRAINING_KEY, tool: str = "train"
) -> dict[str, Any]:
    """A checkpoint written by write_checkpoint (or by `tool`, holding `key`; weights-only
    unpickling), or TrainingError."""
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
        hint = "; to start from other weights use --init" if tool == "train" else ""
        raise TrainingError(f"--resume {path}: not a checkpoint of `{tool}` (no {key!r}){hint}")
    return content
