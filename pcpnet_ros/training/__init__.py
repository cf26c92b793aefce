"""Training PCPNet on any scan sources (self-supervised: every drive is training data) and a
RangeNet++ on labelled ones, alone or under torchrun, with exact resumption: one loop (loop.py)
driven by a task each (trainer.py, semantic.py); see cli/train.py and cli/train_semantic.py."""

from pcpnet_ros.training.config import TrainingConfig
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.trainer import TrainingResult, train

__all__ = ["TrainingConfig", "TrainingError", "TrainingResult", "train"]
