"""The package's one base error: every subpackage derives its own errors from `PcpnetError`, so a
command-line tool can turn any of them into one line naming the file or parameter at fault."""

from __future__ import annotations

__all__ = ["PcpnetError"]


class PcpnetError(Exception):
    """Something pcpnet_ros cannot work with; the message names the input at fault."""
