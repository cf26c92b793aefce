"""Exceptions of the semantic (RangeNet++) package, each naming the file or setting at fault."""

from __future__ import annotations

from pcpnet_ros.errors import PcpnetError

__all__ = ["BonnetalError", "SemanticModelError", "SemanticsError"]


class SemanticsError(PcpnetError):
    """A semantic network, model directory or model file that cannot be used."""


class BonnetalError(SemanticsError):
    """A lidar-bonnetal model directory that is missing, corrupt, unsafe or unsupported."""


class SemanticModelError(SemanticsError):
    """An exported semantic model file (or an export) that is missing, corrupt or inconsistent."""
