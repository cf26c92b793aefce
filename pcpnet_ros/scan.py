"""The unit every data source yields: one LiDAR sweep with its time and frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class Scan:
    """One sweep: stamp (s), frame_id, points [N, >=3] (x, y, z first, then e.g. intensity) and
    optional per-point SemanticKITTI labels [N]."""

    stamp: float
    frame_id: str
    points: npt.NDArray[np.float32]
    labels: npt.NDArray[np.uint32] | None = None

    @property
    def xyz(self) -> npt.NDArray[np.float32]:
        """x, y, z columns, a view."""
        return self.points[:, :3]
