"""`train_semantic`: a RangeNet++ trained on labelled scans, alone or under torchrun.

train_semantic --train SOURCE [--train SOURCE ...] [--val SOURCE ...] --out DIR
      [--backbone squeezesegV2|squeezeseg] [--channels range|geometry|all]
      [--pixel-drop P] [--init BONNETAL_DIR] [--sensor PRESET] [--size HxW]
      [--epochs N] [--max-steps N] [--batch-size B] [--lr LR] [--gamma G] [--resume CKPT] ...
torchrun --nproc-per-node 2 -m pcpnet_ros.cli.train_semantic ...   (DDP: gloo on CPU)

SOURCE is a labelled KITTI (SemanticKITTI) sequence folder, a bag with a label field or
sim:seed=S,scans=M. Writes last.ckpt, semantic.csv, semantic_curves.png, the lidar-bonnetal
model directory rangenet/ and its TorchScript export semantic.pt (for `train --semantic-model`
and the node) into DIR.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import replace
from pathlib import Path

import torch

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.range_image import PRESETS, SensorGeometry
from pcpnet_ros.semantics.rangenet import BACKBONES
from pcpnet_ros.training import TrainingError
from pcpnet_ros.training.options import RunHelp, add_run_options, config_defaults, run_options
from pcpnet_ros.training.semantic import train_semantic
from pcpnet_ros.training.semantic_config import (
    CHANNEL_CHOICES,
    OPTIMIZERS,
    SemanticTrainingConfig,
)

__all__ = ["main"]

HELP = RunHelp(
    train="labelled training source: KITTI folder with labels/, bag or sim:... (repeat)",
    val="validation source (repeat)",
    batch_size="scans per process and step",
    lr="learning rate",
    cache="cache folder (default %(default)s)",
    export="write rangenet/ and semantic.pt at the end",
)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="train_semantic",
        description="Train a RangeNet++ on labelled scans as lidar-bonnetal does: class-weighted "
        "cross-entropy, SGD with momentum, exact resumption; exports semantic.pt at the end.",
    )
    add_run_options(parser, SemanticTrainingConfig, HELP)
    default = config_defaults(SemanticTrainingConfig)
    parser.add_argument("--backbone", choices=BACKBONES, default=default["backbone"])
    parser.add_argument(
        "--channels",
        choices=sorted(CHANNEL_CHOICES),
        default=default["channels"],
        help="range only (for train --semantic-model), geometry: range, x, y, z, or all: "
        "range, x, y, z, remission",
    )
    parser.add_argument(
        "--sensor", choices=sorted(PRESETS), default="kitti_hdl64", help="image geometry"
    )
    parser.add_argument("--size", metavar="HxW", help="another image size, the sensor's fov")
    parser.add_argument("--dropout", type=float, default=default["dropout"])
    parser.add_argument(
        "--optimizer",
        choices=OPTIMIZERS,
        default=default["optimizer"],
        help="sgd (with momentum, as lidar-bonnetal) or adam",
    )
    parser.add_argument("--momentum", type=float, default=default["momentum"], help="SGD momentum")
    parser.add_argument("--weight-decay", type=float, default=default["weight_decay"])
    parser.add_argument(
        "--epsilon-w",
        type=float,
        default=default["epsilon_w"],
        help="class weight 1 / (frequency + epsilon_w), as lidar-bonnetal",
    )
    parser.add_argument(
        "--crop-width",
        type=int,
        help="train on this many consecutive columns from a random azimuth (multiple of 16; "
        "validation and the exported network use the full width)",
    )
    parser.add_argument(
        "--init",
        type=Path,
        metavar="DIR",
        help="start from this lidar-bonnetal model folder's weights (an earlier run's "
        "rangenet/, or the published ones) instead of random ones",
    )
    parser.add_argument(
        "--pixel-drop",
        type=float,
        default=default["pixel_drop"],
        help="empty up to this fraction of each training scan's points (drawn per scan), as "
        "real sensors miss more isolated returns than the simulator does",
    )
    parser.add_argument(
        "--val-scans",
        type=int,
        default=default["val_scans"],
        help="validation scans, evenly spaced",
    )
    return parser


def _geometry(args: argparse.Namespace) -> SensorGeometry:
    geometry = PRESETS[args.sensor]
    if args.size is None:
        return geometry
    match = re.fullmatch(r"(\d+)x(\d+)", args.size)
    if match is None or min(int(match[1]), int(match[2])) < 1:
        raise TrainingError(f"--size {args.size}: give HxW, e.g. 64x2048")
    return replace(geometry, height=int(match[1]), width=int(match[2]))


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (2 with one line on stderr on a bad input)."""
    args = _parser().parse_args(argv)
    try:
        config = SemanticTrainingConfig(
            **run_options(args),
            backbone=args.backbone,
            channels=args.channels,
            geometry=_geometry(args),
            dropout=args.dropout,
            optimizer=args.optimizer,
            momentum=args.momentum,
            weight_decay=args.weight_decay,
            epsilon_w=args.epsilon_w,
            crop_width=args.crop_width,
            pixel_drop=args.pixel_drop,
            init=args.init,
            val_scans=args.val_scans,
        )
        result = train_semantic(config)
        speaking = not torch.distributed.is_initialized() or torch.distributed.get_rank() == 0
    except PcpnetError as error:
        print(f"train_semantic: error: {error}", file=sys.stderr)
        return 2
    finally:
        if torch.distributed.is_initialized():  # started by train_semantic under torchrun
            torch.distributed.destroy_process_group()
    if not speaking:
        return 0
    if result.scores is not None:
        miou = result.scores.miou
        print(f"[val] mean IoU {'undefined' if miou is None else f'{miou:.4f}'}")
    written = [result.checkpoint, result.log, result.curves, result.model_dir, result.model_file]
    print(f"[done] step {result.position.step}: wrote {', '.join(str(p) for p in written if p)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
