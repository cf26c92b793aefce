"""Exceptions of the PCPNet model package, each naming the file or setting at fault."""

from __future__ import annotations

from pcpnet_ros.errors import PcpnetError

__all__ = ["CheckpointError", "ConfigError", "ModelError"]


class ModelError(PcpnetError):
    """A PCPNet model file, checkpoint or configuration that cannot be used."""


class ConfigError(ModelError, ValueError):
    """A PCPNet configuration the architecture cannot be built from."""


class CheckpointError(ModelError):
    """A checkpoint that is missing, corrupt, truncated, foreign or unsafe to unpickle."""
