"""`train`: PCPNet trained on scan sources (self-supervised), alone or under torchrun.

train --train SOURCE [--train SOURCE ...] [--val SOURCE ...] --out DIR
      [--preset default|small|realtime | --model-config JSON | --init CKPT]
      [--epochs N] [--max-steps N] [--batch-size B] [--accumulate N] [--lr LR] [--gamma G]
      [--chamfer-weight A] [--semantic-model FILE [--semantic-weight A]]
      [--checkpoint-every N] [--val-every N] [--resume CKPT] ...
torchrun --nproc-per-node 2 -m pcpnet_ros.cli.train ...   (DDP: gloo on CPU, NCCL on CUDA)

SOURCE is a rosbag2 bag, a KITTI sequence folder or sim:seed=S,scans=M; CKPT a checkpoint file
(--init: this tool's or the authors'). Writes last.ckpt (the authors' Lightning layout),
best.ckpt (the same at the best validation), training.csv, curves.png and model.pt
(TorchScript, of the last step) into DIR. The options are TrainingConfig's fields
(training/pcpnet/config.py).
"""

from __future__ import annotations

import sys

from pcpnet_ros.training import TrainingConfig, train
from pcpnet_ros.training.command import Command

__all__ = ["COMMAND", "main"]

COMMAND = Command(
    "train",
    "Train PCPNet on windows of P past and F future scans: L = L_R + L_M + alpha_S L_S + "
    "alpha_C L_C, Adam with exponential decay per epoch, exact resumption.",
    TrainingConfig,
    train,
)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (2 with one line on stderr on a bad input)."""
    return COMMAND.main(argv)


if __name__ == "__main__":
    sys.exit(main())
