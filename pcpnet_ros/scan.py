"""The unit every data source yields: one LiDAR sweep with its time, frame and pose."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class Scan:
    """One sweep: stamp_ns (integer ns, exact), frame_id, points [N, >=3] float32 (x, y, z first,
    then e.g. intensity), optional per-point SemanticKITTI labels [N] uint32 and optional LiDAR
    pose [4, 4] float64 in the frame of the sequence's first scan."""

    stamp_ns: int
    frame_id: str
    points: npt.NDArray[np.float32]
    labels: npt.NDArray[np.uint32] | None = None
    pose: npt.NDArray[np.float64] | None = None

    @property
    def stamp(self) -> float:
        """The stamp in seconds (float, for arithmetic; stamp_ns is the exact value)."""
        return self.stamp_ns / 1e9

    @property
    def xyz(self) -> npt.NDArray[np.float32]:
        """x, y, z columns, a view."""
        return self.points[:, :3]
