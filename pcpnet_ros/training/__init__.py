"""Training PCPNet on any scan sources (self-supervised: every drive is training data), alone or
under torchrun, with exact resumption; see trainer.train and cli/train.py."""

from pcpnet_ros.training.config import TrainingConfig
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.trainer import TrainingResult, train

__all__ = ["TrainingConfig", "TrainingError", "TrainingResult", "train"]
