"""The training subpackage's error."""

from __future__ import annotations

from pcpnet_ros.errors import PcpnetError

__all__ = ["TrainingError"]


class TrainingError(PcpnetError, ValueError):
    """A training run that cannot start or go on as asked; the message names the option, source
    or checkpoint at fault."""
