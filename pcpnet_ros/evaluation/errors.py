"""The evaluation subpackage's error."""

from __future__ import annotations

from pcpnet_ros.errors import PcpnetError

__all__ = ["EvaluationError"]


class EvaluationError(PcpnetError, ValueError):
    """An evaluation that cannot run as asked (no complete window, a window or method that does
    not exist); the message names the source or argument at fault."""
