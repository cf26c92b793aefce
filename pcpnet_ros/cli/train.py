"""`train`: PCPNet trained on scan sources (self-supervised), alone or under torchrun.

train --train SOURCE [--train SOURCE ...] [--val SOURCE ...] --out DIR
      [--preset default|small|realtime | --model-config JSON | --init CKPT]
      [--epochs N] [--max-steps N] [--batch-size B] [--accumulate N] [--lr LR] [--gamma G]
      [--chamfer-weight A] [--semantic-model FILE [--semantic-weight A]]
      [--checkpoint-every N] [--val-every N] [--resume CKPT] ...
torchrun --nproc-per-node 2 -m pcpnet_ros.cli.train ...   (DDP: gloo on CPU, NCCL on CUDA)

SOURCE is a rosbag2 bag, a KITTI sequence folder or sim:seed=S,scans=M. Writes last.ckpt (the
authors' Lightning layout), best.ckpt (the same at the best validation), training.csv,
curves.png and model.pt (TorchScript, of the last step) into DIR.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import torch

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.model.checkpoint import read_checkpoint
from pcpnet_ros.model.config import PRESETS, PCPNetConfig
from pcpnet_ros.prior import PRIORS
from pcpnet_ros.training import TrainingConfig, TrainingError, train
from pcpnet_ros.training.config import PRECISIONS, PRIOR_POSES
from pcpnet_ros.training.options import RunHelp, add_run_options, config_defaults, run_options

__all__ = ["main"]

HELP = RunHelp(
    train="training source: bag, KITTI sequence folder or sim:... (repeat)",
    val="validation source (repeat); none: no validation",
    batch_size="windows per process and pass",
    lr="Adam learning rate",
    cache="range-image cache folder (default %(default)s)",
    export="write the TorchScript model.pt at the end",
    flip="mirror windows (y -> -y) with probability 1/2",
    roll="rotate windows about z by a random number of columns",
)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="train",
        description="Train PCPNet on windows of P past and F future scans: L = L_R + L_M + "
        "alpha_S L_S + alpha_C L_C, Adam with exponential decay per epoch, exact resumption.",
    )
    add_run_options(parser, TrainingConfig, HELP)
    default = config_defaults(TrainingConfig)
    model = parser.add_mutually_exclusive_group()
    model.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        default="default",
        help="network size (default: the published one)",
    )
    model.add_argument("--model-config", type=Path, help="PCPNetConfig as JSON (to_dict form)")
    model.add_argument("--init", type=Path, help="start from these weights (fine-tuning)")
    parser.add_argument(
        "--residual",
        action="store_true",
        help="predict the change to the newest scan (starts at repeat-last; with --preset)",
    )
    parser.add_argument(
        "--prior",
        choices=PRIORS,
        help="condition the network on ego-motion: predict around this prior, rendered from "
        "the sources' poses (starts at the prior; with --preset)",
    )
    parser.add_argument(
        "--motion-input",
        action="store_true",
        help="give the network with a prior the step's motion as an input (with --prior, or "
        "with --init: its network gains the input with zero weights)",
    )
    parser.add_argument(
        "--accumulate", type=int, default=default["accumulate"], help="passes per optimiser step"
    )
    parser.add_argument(
        "--chamfer-weight",
        type=float,
        default=default["chamfer_weight"],
        help="alpha_C: 0 for pre-training, 1 for fine-tuning",
    )
    parser.add_argument(
        "--chamfer-points",
        type=int,
        default=default["chamfer_points"],
        help="points sampled per cloud for L_C",
    )
    parser.add_argument(
        "--val-windows",
        type=int,
        default=default["val_windows"],
        help="validation windows, evenly spaced over the --val sources",
    )
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=default["precision"],
        help="bf16 / fp16: mixed precision (CUDA)",
    )
    parser.add_argument(
        "--semantic-model",
        type=Path,
        help="L_S with this frozen RangeNet++ file reading no remission (export of train_semantic "
        "--channels range or geometry)",
    )
    parser.add_argument(
        "--semantic-weight", type=float, help="alpha_S (default 1 with --semantic-model)"
    )
    parser.add_argument(
        "--max-grad-norm",
        type=float,
        default=default["max_grad_norm"],
        help="clip the gradient to this norm before each step (0: off)",
    )
    parser.add_argument(
        "--prior-poses",
        choices=PRIOR_POSES,
        default=default["prior_poses"],
        help="the prior's poses: the sources' own (KISS-ICP where a source has none) or "
        "KISS-ICP over every source, as the node runs it, its errors included",
    )
    parser.add_argument(
        "--min-step",
        type=float,
        default=default["min_step"],
        help="metres: train and validate a network with a prior only on windows whose last "
        "step moved at least this far (0: all; the pipeline predicts those below its "
        "standing step without the network)",
    )
    return parser


def _model_config(args: argparse.Namespace) -> PCPNetConfig:
    chosen = [name for name in ("residual", "prior") if getattr(args, name)]
    if args.init is not None and chosen:
        raise TrainingError(
            f"--{chosen[0]} goes with --preset (--init keeps its checkpoint's network)"
        )
    if args.init is not None and args.motion_input:  # the checkpoint's network, grown by it
        initial = read_checkpoint(args.init).config
        if not initial.prior:
            raise TrainingError(f"--motion-input: {args.init} has no prior to go with it")
        return replace(initial, motion_input=True)
    if args.model_config is None:
        return replace(
            PRESETS[args.preset],
            residual=args.residual,
            prior=args.prior or "",
            motion_input=args.motion_input,
        )
    if args.motion_input:
        raise TrainingError("--motion-input goes with --preset; set motion_input in --model-config")
    if chosen:
        raise TrainingError(f"--{chosen[0]} goes with --preset; set {chosen[0]} in --model-config")
    try:
        return PCPNetConfig.from_dict(json.loads(args.model_config.read_text()))
    except (OSError, json.JSONDecodeError) as error:
        raise TrainingError(f"--model-config {args.model_config}: {error}") from None


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (2 with one line on stderr on a bad input)."""
    args = _parser().parse_args(argv)
    try:
        config = TrainingConfig(
            **run_options(args),
            model=_model_config(args),
            init=args.init,
            accumulate=args.accumulate,
            chamfer_weight=args.chamfer_weight,
            chamfer_points=args.chamfer_points,
            val_windows=args.val_windows,
            precision=args.precision,
            semantic_model=args.semantic_model,
            semantic_weight=args.semantic_weight,
            max_grad_norm=args.max_grad_norm,
            prior_poses=args.prior_poses,
            min_step=args.min_step,
        )
        result = train(config)
        speaking = not torch.distributed.is_initialized() or torch.distributed.get_rank() == 0
    except PcpnetError as error:
        print(f"train: error: {error}", file=sys.stderr)
        return 2
    finally:
        if torch.distributed.is_initialized():  # started by train under torchrun
            torch.distributed.destroy_process_group()
    if not speaking:  # under torchrun, rank 0 reports
        return 0
    if result.scores is not None:
        chamfer = result.scores.mean("chamfer")
        shown = "undefined" if chamfer is None else f"{chamfer:.4f} m^2"
        print(f"[val] Chamfer distance {shown} (mean over steps)")
    written = [result.checkpoint, result.log, result.curves, result.model_file]
    print(f"[done] step {result.position.step}: wrote {', '.join(str(p) for p in written if p)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
