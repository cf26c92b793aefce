"""What a PCPNet training run does, as one frozen dataclass; checked before anything is read."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from pcpnet_ros.model.config import DEFAULT, PCPNetConfig
from pcpnet_ros.precision import PRECISIONS
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.run_control import RunControl

__all__ = ["EXACT_FIELDS", "PRECISIONS", "PRIOR_POSES", "TrainingConfig"]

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
    "max_grad_norm",
    "prior_poses",
    "min_step",
)
"""Fields a resumed run must share with its checkpoint to continue it exactly."""

PRIOR_POSES = ("source", "kiss_icp")
"""Where a prior's poses come from: the source's own (simulator truth, a bag's odometry;
KISS-ICP where it has none), or KISS-ICP over every source, the odometry the node runs."""


@dataclass(frozen=True, kw_only=True)
class TrainingConfig(RunControl):
    """A PCPNet training run: the run control, the network, loss, Adam's step and mixed
    precision. A step is one optimiser step of batch_size x accumulate x processes windows;
    with min_step, training and validation leave out the windows whose last step moved less
    (those the pipeline predicts without the network: predictor.STANDING_STEP)."""

    SOURCES: ClassVar[str] = "training scans"

    epochs: int = 50
    lr: float = 1e-3
    model: PCPNetConfig = DEFAULT
    init: Path | None = None
    accumulate: int = 1
    chamfer_weight: float = 0.0
    chamfer_points: int = 4096
    val_windows: int = 32
    precision: str = "fp32"
    semantic_model: Path | None = None
    semantic_weight: float | None = None
    max_grad_norm: float = 0.0
    prior_poses: str = "source"
    min_step: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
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
        if not self.max_grad_norm >= 0:
            raise TrainingError(f"--max-grad-norm {self.max_grad_norm}: need 0 (off) or more")
        if self.prior_poses not in PRIOR_POSES:
            raise TrainingError(f"--prior-poses {self.prior_poses}: choose from {PRIOR_POSES}")
        if self.prior_poses != "source" and not self.model.prior and self.init is None:
            raise TrainingError("--prior-poses: only a network with a prior uses poses")
        if not self.min_step >= 0 or (self.min_step and not self.model.prior and self.init is None):
            raise TrainingError(
                f"--min-step {self.min_step}: need 0 (every window) or, for a network with a "
                "prior (whose windows have step motions), more"
            )
        if self.precision not in PRECISIONS:
            raise TrainingError(f"--precision {self.precision}: choose from {PRECISIONS}")
        if self.precision != "fp32" and not self.device.startswith("cuda"):
            raise TrainingError(f"--precision {self.precision}: mixed precision needs CUDA")

    def counts(self) -> dict[str, int]:
        """The run's counts, with accumulation, Chamfer points and validation windows."""
        return {
            **super().counts(),
            "--accumulate": self.accumulate,
            "--chamfer-points": self.chamfer_points,
            "--val-windows": self.val_windows,
        }

    def to_dict(self) -> dict[str, Any]:
        """Plain values (lists, strings, numbers), as stored in checkpoints."""
        return {**super().to_dict(), "model": self.model.to_dict()}
