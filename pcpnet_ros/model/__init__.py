"""PCPNet: the network (trains and exports), safe checkpoint loading, TorchScript export and the
runtime the node uses. See README_SECTION.md / README.md for the model-file contract."""

from pcpnet_ros.model.checkpoint import Checkpoint, load_model, read_checkpoint
from pcpnet_ros.model.config import DEFAULT, SMALL, PCPNetConfig
from pcpnet_ros.model.errors import CheckpointError, ConfigError, ModelError
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.model.runtime import ModelMetadata, ModelRuntime, default_model_path, read_metadata

__all__ = [
    "DEFAULT",
    "SMALL",
    "Checkpoint",
    "CheckpointError",
    "ConfigError",
    "ModelError",
    "ModelMetadata",
    "ModelRuntime",
    "PCPNet",
    "PCPNetConfig",
    "default_model_path",
    "load_model",
    "read_checkpoint",
    "read_metadata",
]
