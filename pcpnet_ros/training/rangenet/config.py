"""What a RangeNet++ training run does (train_semantic), as one frozen dataclass whose fields
are its command-line options (training/options.py); checked before anything is read. Defaults
are lidar-bonnetal's squeezesegV2 arch_cfg.yaml except the batch."""

from __future__ import annotations

import argparse
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

from pcpnet_ros.labels import TRAINING_CLASSES
from pcpnet_ros.range_image import KITTI_HDL64, PRESETS, SensorGeometry
from pcpnet_ros.semantics.bonnetal import CHANNELS
from pcpnet_ros.semantics.rangenet import BACKBONES, RangeNetConfig
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.options import flag, option
from pcpnet_ros.training.run_control import RunControl

__all__ = [
    "CHANNEL_CHOICES",
    "CLASSES",
    "GEOMETRY_FLAGS",
    "IMG_MEANS",
    "IMG_STDS",
    "OPTIMIZERS",
    "SemanticTrainingConfig",
    "image_geometry",
]

CHANNEL_CHOICES = {"range": 1, "geometry": 4, "all": len(CHANNELS)}
"""--channels: range only; range, x, y, z (geometry: no remission, which the simulator does not
match); or range, x, y, z, remission. Always the first ones of CHANNELS."""

IMG_MEANS = (12.12, 10.88, 0.23, -1.04, 0.21)
IMG_STDS = (12.32, 11.47, 6.91, 0.86, 0.16)
"""lidar-bonnetal's SemanticKITTI input scaling (arch_cfg.yaml img_means / img_stds)."""

CLASSES = len(TRAINING_CLASSES)

OPTIMIZERS = ("sgd", "adam")
"""--optimizer: lidar-bonnetal's SGD with momentum, or Adam (far fewer steps on a small budget)."""


GEOMETRY_FLAGS = (
    flag("--sensor", choices=sorted(PRESETS), default="kitti_hdl64", help="image geometry"),
    flag("--size", metavar="HxW", help="another image size, the sensor's fov"),
)
"""The flags the image geometry is made of."""


def image_geometry(args: argparse.Namespace) -> SensorGeometry:
    """The image geometry of the parsed GEOMETRY_FLAGS; TrainingError on a bad --size."""
    sensor = PRESETS[args.sensor]
    if args.size is None:
        return sensor
    match = re.fullmatch(r"(\d+)x(\d+)", args.size)
    if match is None or min(int(match[1]), int(match[2])) < 1:
        raise TrainingError(f"--size {args.size}: give HxW, e.g. 64x2048")
    return replace(sensor, height=int(match[1]), width=int(match[2]))


@dataclass(frozen=True, kw_only=True)
class SemanticTrainingConfig(RunControl):
    """A RangeNet++ training run: the run control, the network, its input, the class weights
    and the optimiser (batch 8 in lidar-bonnetal, 2 here for CPUs). A step is one optimiser
    step of batch_size x processes scans."""

    SOURCES: ClassVar[str] = "labelled scans"
    HELP: ClassVar[Mapping[str, str]] = {
        "train": "labelled training source: KITTI folder with labels/, bag or sim:... (repeat)",
        "val": "validation source (repeat)",
        "batch_size": "scans per process and step",
        "lr": "learning rate",
        "cache": "cache folder (default %(default)s)",
        "export": "write rangenet/ and semantic.pt at the end",
    }

    epochs: int = 150
    lr: float = 0.002
    backbone: str = field(default="squeezesegV2", metadata=option(choices=BACKBONES, exact=True))
    channels: str = field(
        default="range",
        metadata=option(
            choices=sorted(CHANNEL_CHOICES),
            exact=True,
            help="range only (for train --semantic-model), geometry: range, x, y, z, or all: "
            "range, x, y, z, remission",
        ),
    )
    geometry: SensorGeometry = field(
        default=KITTI_HDL64, metadata=option(exact=True, flags=GEOMETRY_FLAGS, build=image_geometry)
    )
    dropout: float = field(default=0.01, metadata=option(exact=True))
    optimizer: str = field(
        default="sgd",
        metadata=option(
            choices=OPTIMIZERS, exact=True, help="sgd (with momentum, as lidar-bonnetal) or adam"
        ),
    )
    momentum: float = field(default=0.9, metadata=option(exact=True, help="SGD momentum"))
    weight_decay: float = field(default=0.0001, metadata=option(exact=True))
    epsilon_w: float = field(
        default=0.001,
        metadata=option(
            exact=True, help="class weight 1 / (frequency + epsilon_w), as lidar-bonnetal"
        ),
    )
    crop_width: int | None = field(
        default=None,
        metadata=option(
            exact=True,
            help="train on this many consecutive columns from a random azimuth (multiple of 16; "
            "validation and the exported network use the full width)",
        ),
    )
    pixel_drop: float = field(
        default=0.0,
        metadata=option(
            exact=True,
            help="empty up to this fraction of each training scan's points (drawn per scan), as "
            "real sensors miss more isolated returns than the simulator does",
        ),
    )
    val_scans: int = field(
        default=32, metadata=option(at_least=1, exact=True, help="validation scans, evenly spaced")
    )
    init: Path | None = field(
        default=None,
        metadata=option(
            metavar="DIR",
            help="start from the weights of this lidar-bonnetal model FOLDER (an earlier run's "
            "rangenet/, or the published ones; not a checkpoint file) instead of random ones",
        ),
    )

    def __post_init__(self) -> None:
        super().__post_init__()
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
        if not self.epsilon_w > 0:
            raise TrainingError(f"--epsilon-w {self.epsilon_w}: need more than 0")
        if not 0 <= self.pixel_drop < 1:
            raise TrainingError(f"--pixel-drop {self.pixel_drop}: give a fraction in [0, 1)")
        if not 0 <= self.dropout < 1 or self.momentum < 0 or self.weight_decay < 0:
            raise TrainingError(
                f"need 0 <= --dropout < 1, --momentum >= 0 and --weight-decay >= 0; got "
                f"{self.dropout}, {self.momentum} and {self.weight_decay}"
            )

    @property
    def in_channels(self) -> int:
        """Network input channels: the first 1, 4 or 5 of CHANNELS."""
        return CHANNEL_CHOICES[self.channels]

    def network_config(self) -> RangeNetConfig:
        """The RangeNet++ this run trains."""
        return RangeNetConfig(self.backbone, self.in_channels, CLASSES, self.dropout, self.dropout)

    def to_dict(self) -> dict[str, Any]:
        """Plain values, as stored in checkpoints."""
        init = None if self.init is None else str(self.init)
        return {**super().to_dict(), "geometry": self.geometry.to_dict(), "init": init}
