"""`train_semantic`: a RangeNet++ trained on labelled scans, alone or under torchrun.

train_semantic --train SOURCE [--train SOURCE ...] [--val SOURCE ...] --out DIR
      [--backbone squeezesegV2|squeezeseg] [--channels range|geometry|all]
      [--pixel-drop P] [--init BONNETAL_DIR] [--sensor PRESET] [--size HxW]
      [--epochs N] [--max-steps N] [--batch-size B] [--lr LR] [--gamma G] [--resume CKPT] ...
torchrun --nproc-per-node 2 -m pcpnet_ros.cli.train_semantic ...   (DDP: gloo on CPU)

SOURCE is a labelled KITTI (SemanticKITTI) sequence folder, a bag with a label field or
sim:seed=S,scans=M; BONNETAL_DIR a lidar-bonnetal model folder (a run's rangenet/), not a
checkpoint file. Writes last.ckpt, best.ckpt, semantic.csv, semantic_curves.png, the
lidar-bonnetal model directory rangenet/ and its TorchScript export semantic.pt (for `train
--semantic-model` and the node) into DIR. The options are SemanticTrainingConfig's fields
(training/rangenet/config.py).
"""

from __future__ import annotations

import sys

from pcpnet_ros.training.command import Command
from pcpnet_ros.training.rangenet.config import SemanticTrainingConfig
from pcpnet_ros.training.rangenet.task import train_semantic

__all__ = ["COMMAND", "main"]

COMMAND = Command(
    "train_semantic",
    "Train a RangeNet++ on labelled scans as lidar-bonnetal does: class-weighted "
    "cross-entropy, SGD with momentum, exact resumption; exports semantic.pt at the end.",
    SemanticTrainingConfig,
    train_semantic,
)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (2 with one line on stderr on a bad input)."""
    return COMMAND.main(argv)


if __name__ == "__main__":
    sys.exit(main())
