"""Writes simulated sequences in the KITTI Odometry / SemanticKITTI layout.

    DIR/sequences/NN/velodyne/NNNNNN.bin   float32 x, y, z, reflectance per point
    DIR/sequences/NN/labels/NNNNNN.label   uint32 per point: instance << 16 | SemanticKITTI id
    DIR/sequences/NN/times.txt             seconds since the first scan, one line per scan
    DIR/sequences/NN/calib.txt             P0..P3 (3x4 camera projections) and Tr (LiDAR -> cam0)
    DIR/sequences/NN/poses.txt             cam0 pose per scan in the first cam0 frame (3x4 rows)
    DIR/poses/NN.txt                       the same poses, where KITTI keeps them

Poses are camera poses as in KITTI, C_i = Tr L_i inv(Tr) with L_i the LiDAR pose relative to the
first scan, so a reader that computes inv(Tr) C_i Tr gets the LiDAR pose back. The calibration
is a plausible KITTI-like rig (not any real one): cam0 looks forward, 0.27 m ahead of the LiDAR
and 0.08 m below it, and the colour and grey stereo pairs have a 0.54 m baseline.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

__all__ = ["CALIBRATION_TR", "KittiWriter", "camera_poses"]

Float = npt.NDArray[np.float64]

CALIBRATION_TR: Float = np.array(
    [
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0, -0.08],
        [1.0, 0.0, 0.0, -0.27],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
"""LiDAR -> cam0 (x right, y down, z forward) of the simulated rig."""

_FOCAL, _CENTRE_U, _CENTRE_V, _BASELINE = 720.0, 610.0, 175.0, 0.54
_CAMERA_OFFSETS = {"P0": 0.0, "P1": -_BASELINE, "P2": 0.06, "P3": 0.06 - _BASELINE}


def camera_poses(lidar_poses: Float) -> Float:
    """KITTI cam0 poses [N, 4, 4] for LiDAR poses [N, 4, 4] (any world frame)."""
    relative = np.linalg.inv(lidar_poses[0]) @ lidar_poses
    return CALIBRATION_TR @ relative @ np.linalg.inv(CALIBRATION_TR)


def _matrix_line(name: str, matrix: Float) -> str:
    return f"{name}: " + " ".join(f"{v:.12e}" for v in matrix[:3, :4].ravel())


def _calibration_text() -> str:
    lines = []
    for name, offset in _CAMERA_OFFSETS.items():
        projection = np.array(
            [
                [_FOCAL, 0.0, _CENTRE_U, _FOCAL * offset],
                [0.0, _FOCAL, _CENTRE_V, 0.0],
                [0.0, 0.0, 1.0, 0.0],
            ]
        )
        lines.append(_matrix_line(name, projection))
    lines.append(_matrix_line("Tr", CALIBRATION_TR))
    return "\n".join(lines) + "\n"


class KittiWriter:
    """Writes one sequence `name` (two digits) under `root`; scans first, then `finish`."""

    def __init__(self, root: Path, name: str) -> None:
        self.root = root
        self.name = name
        self.path = root / "sequences" / name
        (self.path / "velodyne").mkdir(parents=True, exist_ok=True)
        (self.path / "labels").mkdir(parents=True, exist_ok=True)
        (root / "poses").mkdir(parents=True, exist_ok=True)

    def scan(
        self, index: int, points: npt.NDArray[np.float32], labels: npt.NDArray[np.uint32]
    ) -> None:
        """Write scan `index`: points [N, 4] float32 and labels [N] uint32."""
        if points.ndim != 2 or points.shape[1] != 4 or len(labels) != len(points):
            raise ValueError(
                f"need points [N, 4] and N labels, got {points.shape} and {labels.shape}"
            )
        points.astype("<f4", copy=False).tofile(self.path / "velodyne" / f"{index:06d}.bin")
        labels.astype("<u4", copy=False).tofile(self.path / "labels" / f"{index:06d}.label")

    def finish(self, times: Float, lidar_poses: Float) -> None:
        """Write times.txt, calib.txt and the poses of all scans."""
        (self.path / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
        (self.path / "calib.txt").write_text(_calibration_text())
        rows = camera_poses(lidar_poses)[:, :3, :4].reshape(len(times), 12)
        text = "".join(" ".join(f"{v:.12e}" for v in row) + "\n" for row in rows)
        (self.path / "poses.txt").write_text(text)
        (self.root / "poses" / f"{self.name}.txt").write_text(text)
