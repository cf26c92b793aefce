"""The bags subpackage's error."""

from __future__ import annotations

from pcpnet_ros.errors import PcpnetError

__all__ = ["BagError"]


class BagError(PcpnetError, ValueError):
    """A bag that cannot be read or written, or an input to it that is malformed; the message
    names the file at fault (a ValueError). Reading a bag as a source raises
    sources.bag.BagSourceError, both a BagError and a SourceError."""
