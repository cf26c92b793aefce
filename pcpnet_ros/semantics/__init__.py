"""RangeNet++ semantic segmentation of range images: lidar-bonnetal models, export, runtime."""

from pcpnet_ros.semantics.errors import BonnetalError, SemanticModelError, SemanticsError

__all__ = ["BonnetalError", "SemanticModelError", "SemanticsError"]
