"""Exceptions of the PCPNet model package, each naming the file or setting at fault."""

from __future__ import annotations

__all__ = ["CheckpointError", "ConfigError", "ModelError"]


class ModelError(Exception):
    """A PCPNet model file, checkpoint or configuration that cannot be used."""


class ConfigError(ModelError, ValueError):
    """A PCPNet configuration the architecture cannot be built from."""


class CheckpointError(ModelError):
    """A checkpoint that is missing, corrupt, truncated, foreign or unsafe to unpickle."""
