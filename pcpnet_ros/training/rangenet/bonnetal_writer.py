"""The lidar-bonnetal model directory of a trained RangeNet++: arch_cfg.yaml, data_cfg.yaml
(the training frequencies as `content`) and the backbone, segmentation_decoder and
segmentation_head state dicts, as bonnetal.py and lidar-bonnetal read it."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
import yaml

from pcpnet_ros.labels import COLOURS_BGR, LABEL_NAMES, LEARNING_MAP, LEARNING_MAP_INV
from pcpnet_ros.semantics.bonnetal import ARCH_CFG, DATA_CFG
from pcpnet_ros.semantics.rangenet import RangeNet
from pcpnet_ros.training.rangenet.config import (
    CLASSES,
    IMG_MEANS,
    IMG_STDS,
    SemanticTrainingConfig,
)

__all__ = ["write_bonnetal"]


def _arch(config: SemanticTrainingConfig) -> dict[str, Any]:
    """arch_cfg.yaml of the run: its training options, network and sensor."""
    geometry, channels = config.geometry, config.channels
    return {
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
            "input_depth": {
                "range": True,
                "xyz": channels != "range",
                "remission": channels == "all",
            },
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


def _data(frequencies: npt.NDArray[np.float64]) -> dict[str, Any]:
    """data_cfg.yaml: SemanticKITTI's labels, colours and maps, the measured class content."""
    return {
        "name": "pcpnet_ros",
        "labels": dict(LABEL_NAMES),
        "color_map": {raw: list(colour) for raw, colour in COLOURS_BGR.items()},
        "content": {LEARNING_MAP_INV[c]: float(frequencies[c]) for c in range(CLASSES)},
        "learning_map": dict(LEARNING_MAP),
        "learning_map_inv": dict(LEARNING_MAP_INV),
        "learning_ignore": {c: c == 0 for c in range(CLASSES)},
    }


def write_bonnetal(
    network: RangeNet,
    config: SemanticTrainingConfig,
    frequencies: npt.NDArray[np.float64],
    folder: Path,
) -> Path:
    """The lidar-bonnetal model directory of `network` (replacing `folder` whole)."""
    temporary = folder.with_name(f".{folder.name}.tmp")
    shutil.rmtree(temporary, ignore_errors=True)
    temporary.mkdir(parents=True)
    (temporary / ARCH_CFG).write_text(yaml.safe_dump(_arch(config), sort_keys=False))
    (temporary / DATA_CFG).write_text(yaml.safe_dump(_data(frequencies), sort_keys=False))
    for name, state in network.part_state_dicts().items():
        torch.save({key: value.detach().cpu() for key, value in state.items()}, temporary / name)
    shutil.rmtree(folder, ignore_errors=True)
    temporary.replace(folder)
    return folder
