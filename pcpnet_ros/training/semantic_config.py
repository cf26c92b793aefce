"""What a RangeNet++ training run does (train_semantic), as one frozen dataclass; checked before
anything is read. Defaults are lidar-bonnetal's squeezesegV2 arch_cfg.yaml except the batch."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from pcpnet_ros.labels import TRAINING_CLASSES
from pcpnet_ros.range_image import KITTI_HDL64, SensorGeometry
from pcpnet_ros.semantics.bonnetal import CHANNELS
from pcpnet_ros.semantics.rangenet import BACKBONES, RangeNetConfig
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.run_control import RunControl

__all__ = [
    "CHANNEL_CHOICES",
    "CLASSES",
    "EXACT_FIELDS",
    "IMG_MEANS",
    "IMG_STDS",
    "OPTIMIZERS",
    "SemanticTrainingConfig",
]

CHANNEL_CHOICES = {"range": 1, "geometry": 4, "all": len(CHANNELS)}
"""--channels: range only; range, x, y, z (geometry: no remission, which the simulator does not
match); or range, x, y, z, remission. Always the first ones of CHANNELS."""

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
    "pixel_drop",
    "seed",
    "val_scans",
)
"""Fields a resumed run must share with its checkpoint to continue it exactly."""

CLASSES = len(TRAINING_CLASSES)

OPTIMIZERS = ("sgd", "adam")
"""--optimizer: lidar-bonnetal's SGD with momentum, or Adam (far fewer steps on a small budget)."""


@dataclass(frozen=True, kw_only=True)
class SemanticTrainingConfig(RunControl):
    """A RangeNet++ training run: the run control, the network, its input, the class weights
    and the optimiser (batch 8 in lidar-bonnetal, 2 here for CPUs). A step is one optimiser
    step of batch_size x processes scans."""

    SOURCES: ClassVar[str] = "labelled scans"

    epochs: int = 150
    lr: float = 0.002
    backbone: str = "squeezesegV2"
    channels: str = "range"
    geometry: SensorGeometry = KITTI_HDL64
    dropout: float = 0.01
    optimizer: str = "sgd"
    momentum: float = 0.9
    weight_decay: float = 0.0001
    epsilon_w: float = 0.001
    crop_width: int | None = None
    pixel_drop: float = 0.0
    val_scans: int = 32
    init: Path | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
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
        if not self.lr > 0 or not 0 < self.gamma <= 1 or not self.epsilon_w > 0:
            raise TrainingError(
                f"need --lr > 0, 0 < --gamma <= 1 and --epsilon-w > 0; got {self.lr}, "
                f"{self.gamma} and {self.epsilon_w}"
            )
        if not 0 <= self.pixel_drop < 1:
            raise TrainingError(f"--pixel-drop {self.pixel_drop}: give a fraction in [0, 1)")
        if self.optimizer not in OPTIMIZERS:
            raise TrainingError(f"--optimizer {self.optimizer}: choose from {OPTIMIZERS}")
        if not 0 <= self.dropout < 1 or self.momentum < 0 or self.weight_decay < 0:
            raise TrainingError(
                f"need 0 <= --dropout < 1, --momentum >= 0 and --weight-decay >= 0; got "
                f"{self.dropout}, {self.momentum} and {self.weight_decay}"
            )

    def counts(self) -> dict[str, int]:
        """The run's counts, with the validation scans."""
        return {**super().counts(), "--val-scans": self.val_scans}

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
