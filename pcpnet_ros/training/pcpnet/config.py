"""What a PCPNet training run (train) does, as one frozen dataclass whose fields are its
command-line options (training/options.py); checked before anything is read."""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

from pcpnet_ros.model.checkpoint import read_checkpoint
from pcpnet_ros.model.config import DEFAULT, PRESETS, PCPNetConfig
from pcpnet_ros.precision import PRECISIONS
from pcpnet_ros.prior import PRIORS
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.options import flag, flag_name, option
from pcpnet_ros.training.run_control import RunControl

__all__ = ["NETWORK_FLAGS", "PRECISIONS", "PRIOR_POSES", "TrainingConfig", "network"]

PRIOR_POSES = ("source", "kiss_icp")
"""Where a prior's poses come from: the source's own (simulator truth, a bag's odometry;
KISS-ICP where it has none), or KISS-ICP over every source, the odometry the node runs."""

NETWORK_FLAGS = (
    flag(
        "--preset",
        "network",
        choices=sorted(PRESETS),
        default="default",
        help="network size (default: the published one)",
    ),
    flag("--model-config", "network", type=Path, help="PCPNetConfig as JSON (to_dict form)"),
    flag(
        "--residual",
        action="store_true",
        help="predict the change to the newest scan (starts at repeat-last; with --preset)",
    ),
    flag(
        "--prior",
        choices=PRIORS,
        help="condition the network on ego-motion: predict around this prior, rendered from "
        "the sources' poses (starts at the prior; with --preset, or with --init of a "
        "conditioned checkpoint: the prior it goes on learning around)",
    ),
    flag(
        "--motion-input",
        action="store_true",
        help="give the network with a prior the step's motion as an input (with --prior, or "
        "with --init: its network gains the input with zero weights)",
    ),
    flag(
        "--aligned-input",
        action="store_true",
        help="give the network with a prior the past scans rendered into the newest scan's "
        "frame as an input (with --prior, or with --init: its network gains the input with "
        "zero weights)",
    ),
    flag(
        "--column-group",
        type=int,
        metavar="N",
        help="run the network's layers at 1/N of the width, N adjacent columns as channels "
        "(with --preset, or with --init: its ungrouped network's weights as the start)",
    ),
)
"""The flags the trained network is made of (with --init, the checkpoint's)."""


def network(args: argparse.Namespace) -> PCPNetConfig:
    """The network of the parsed NETWORK_FLAGS and --init; TrainingError where they clash."""
    chosen = [name for name in ("residual", "prior") if getattr(args, name)]
    if args.init is not None and args.residual:
        raise TrainingError("--residual goes with --preset (--init keeps its checkpoint's network)")
    grows = args.motion_input or args.aligned_input or args.column_group or args.prior
    if args.init is not None and grows:
        initial = read_checkpoint(args.init).config  # the checkpoint's network, grown
        for name in ("motion_input", "aligned_input", "prior"):
            if getattr(args, name) and not initial.prior:
                raise TrainingError(
                    f"{flag_name(name)}: {args.init} is not conditioned on ego-motion (no prior)"
                )
        group = args.column_group or initial.column_group  # train() checks it can regroup
        return replace(
            initial,
            prior=args.prior or initial.prior,  # a conditioned network predicts around any prior
            motion_input=initial.motion_input or args.motion_input,
            aligned_input=initial.aligned_input or args.aligned_input,
            column_group=group,
        )
    if args.model_config is None:
        return replace(
            PRESETS[args.preset],
            residual=args.residual,
            prior=args.prior or "",
            motion_input=args.motion_input,
            aligned_input=args.aligned_input,
            column_group=args.column_group or 1,
        )
    for name in ("motion_input", "aligned_input", "column_group"):
        if getattr(args, name):
            raise TrainingError(
                f"{flag_name(name)} goes with --preset; set {name} in --model-config"
            )
    if chosen:
        raise TrainingError(f"--{chosen[0]} goes with --preset; set {chosen[0]} in --model-config")
    try:
        return PCPNetConfig.from_dict(json.loads(args.model_config.read_text()))
    except (OSError, json.JSONDecodeError) as error:
        raise TrainingError(f"--model-config {args.model_config}: {error}") from None


@dataclass(frozen=True, kw_only=True)
class TrainingConfig(RunControl):
    """A PCPNet training run: the run control, the network, loss, Adam's step and mixed
    precision. A step is one optimiser step of batch_size x accumulate x processes windows;
    with min_step, training and validation leave out the windows whose last step moved less
    (those the pipeline predicts without the network: predictor.STANDING_STEP)."""

    SOURCES: ClassVar[str] = "training scans"
    HELP: ClassVar[dict[str, str]] = {
        "train": "training source: bag, KITTI sequence folder or sim:... (repeat)",
        "val": "validation source (repeat); none: no validation",
        "batch_size": "windows per process and pass",
        "lr": "Adam learning rate",
        "cache": "range-image cache folder (default %(default)s)",
        "export": "write the TorchScript model.pt at the end",
        "flip": "mirror windows (y -> -y) with probability 1/2",
        "roll": "rotate windows about z by a random number of columns",
    }

    epochs: int = 50
    lr: float = 1e-3
    model: PCPNetConfig = field(
        default=DEFAULT, metadata=option(exact=True, flags=NETWORK_FLAGS, build=network)
    )
    init: Path | None = field(
        default=None,
        metadata=option(
            group="network",
            metavar="CKPT",
            help="start from the network and weights of this checkpoint file (fine-tuning)",
        ),
    )
    accumulate: int = field(
        default=1, metadata=option(at_least=1, exact=True, help="passes per optimiser step")
    )
    chamfer_weight: float = field(
        default=0.0,
        metadata=option(exact=True, help="alpha_C: 0 for pre-training, 1 for fine-tuning"),
    )
    chamfer_points: int = field(
        default=4096,
        metadata=option(at_least=1, exact=True, help="points sampled per cloud for L_C"),
    )
    val_windows: int = field(
        default=32,
        metadata=option(
            at_least=1, exact=True, help="validation windows, evenly spaced over the --val sources"
        ),
    )
    precision: str = field(
        default="fp32",
        metadata=option(choices=PRECISIONS, exact=True, help="bf16 / fp16: mixed precision (CUDA)"),
    )
    semantic_model: Path | None = field(
        default=None,
        metadata=option(
            help="L_S with this frozen RangeNet++ file reading no remission (export of "
            "train_semantic --channels range or geometry)"
        ),
    )
    semantic_weight: float | None = field(
        default=None, metadata=option(exact=True, help="alpha_S (default 1 with --semantic-model)")
    )
    mover_weight: float = field(
        default=0.0,
        metadata=option(
            exact=True,
            help="alpha_V: weight of the range error on the true scans' moving objects (needs "
            "labelled sources: simulated drives, SemanticKITTI; 0: off)",
        ),
    )
    prior_error_weight: float = field(
        default=0.0,
        metadata=option(
            exact=True,
            help="alpha_W: weight of the range and mask errors on the pixels where the "
            "rigid-world prior is wrong (a network with a prior; no labels needed; 0: off)",
        ),
    )
    max_grad_norm: float = field(
        default=0.0,
        metadata=option(
            exact=True, help="clip the gradient to this norm before each step (0: off)"
        ),
    )
    prior_poses: str = field(
        default="source",
        metadata=option(
            choices=PRIOR_POSES,
            exact=True,
            help="the prior's poses: the sources' own (KISS-ICP where a source has none) or "
            "KISS-ICP over every source, as the node runs it, its errors included",
        ),
    )
    min_step: float = field(
        default=0.0,
        metadata=option(
            exact=True,
            help="metres: train and validate a network with a prior only on windows whose last "
            "step moved at least this far (0: all; the pipeline predicts those below its "
            "standing step without the network)",
        ),
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.chamfer_weight < 0:
            raise TrainingError(f"--chamfer-weight {self.chamfer_weight}: need 0 or more")
        if self.semantic_model is None and self.semantic_weight is not None:
            raise TrainingError("--semantic-weight: give the network with --semantic-model")
        if self.semantic_model is not None:  # alpha_S = 1 as the authors' PCPNet-Semantic
            weight = 1.0 if self.semantic_weight is None else self.semantic_weight
            if not weight >= 0:
                raise TrainingError(f"--semantic-weight {weight}: need 0 or more")
            object.__setattr__(self, "semantic_weight", weight)
        if not self.mover_weight >= 0:
            raise TrainingError(f"--mover-weight {self.mover_weight}: need 0 (off) or more")
        if not self.prior_error_weight >= 0:
            raise TrainingError(
                f"--prior-error-weight {self.prior_error_weight}: need 0 (off) or more"
            )
        if self.prior_error_weight and not self.model.prior and self.init is None:
            raise TrainingError("--prior-error-weight: only a network with a prior has one")
        if not self.max_grad_norm >= 0:
            raise TrainingError(f"--max-grad-norm {self.max_grad_norm}: need 0 (off) or more")
        if self.prior_poses != "source" and not self.model.prior and self.init is None:
            raise TrainingError("--prior-poses: only a network with a prior uses poses")
        if not self.min_step >= 0 or (self.min_step and not self.model.prior and self.init is None):
            raise TrainingError(
                f"--min-step {self.min_step}: need 0 (every window) or, for a network with a "
                "prior (whose windows have step motions), more"
            )
        if self.precision != "fp32" and not self.device.startswith("cuda"):
            raise TrainingError(f"--precision {self.precision}: mixed precision needs CUDA")

    def to_dict(self) -> dict[str, Any]:
        """Plain values (lists, strings, numbers), as stored in checkpoints."""
        return {**super().to_dict(), "model": self.model.to_dict()}
