"""Training PCPNet on any scan sources (self-supervised: every drive is training data) and a
RangeNet++ on labelled ones, alone or under torchrun, with exact resumption: one loop (loop.py)
driven by a task each (pcpnet/task.py, rangenet/task.py), one command line (command.py, its
options declared once on the config fields: options.py); see cli/train.py and
cli/train_semantic.py."""

from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.pcpnet.config import TrainingConfig
from pcpnet_ros.training.pcpnet.task import TrainingResult, train

__all__ = ["TrainingConfig", "TrainingError", "TrainingResult", "train"]
