"""The bags subpackage's error."""

from __future__ import annotations

from pcpnet_ros.sources.base import SourceError

__all__ = ["BagError"]


class BagError(SourceError):
    """A bag that cannot be read or written, or an input to it that is malformed; the message
    names the file at fault. A SourceError (hence a ValueError), so that whoever opens a source
    catches a bag's faults as those of any other source."""
