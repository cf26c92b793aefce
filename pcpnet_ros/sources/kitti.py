"""KITTI Odometry / SemanticKITTI sequences on disk (also what `simulate` writes)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import numpy.typing as npt

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.scan import Scan

__all__ = ["SHARED_SAMPLE", "KittiError", "KittiSequence", "read_velodyne"]

SHARED_SAMPLE = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "kitti_sample"
"""The ten real KITTI scans of a development checkout (../shared beside the repository); absent in
an installed package, where tools fall back to simulated scans or need a path."""

SCAN_PERIOD = 0.1
"""Seconds between scans when a sequence has no times.txt (the HDL-64E spins at 10 Hz)."""


class KittiError(PcpnetError, ValueError):
    """A KITTI folder or file that is missing or malformed; the message names the path."""


def read_velodyne(path: Path) -> npt.NDArray[np.float32]:
    """Points [N, 4] (x, y, z, reflectance) of one velodyne .bin file."""
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise KittiError(f"{path}: size {raw.size * 4} bytes is not a multiple of 16 (x, y, z, r)")
    return raw.reshape(-1, 4)


def _read_matrices(path: Path) -> npt.NDArray[np.float64]:
    """Rows of 12 numbers (3x4 row-major) as [N, 4, 4] homogeneous matrices."""
    values = np.loadtxt(path, dtype=np.float64, ndmin=2)
    if values.shape[1] != 12:
        raise KittiError(f"{path}: expected 12 numbers per line, got {values.shape[1]}")
    matrices = np.tile(np.eye(4), (len(values), 1, 1))
    matrices[:, :3, :] = values.reshape(-1, 3, 4)
    return matrices


def _read_calibration(path: Path) -> dict[str, npt.NDArray[np.float64]]:
    """calib.txt as name -> 4x4 matrix (P0..P3, Tr)."""
    calibration = {}
    for line in path.read_text().splitlines():
        name, _, numbers = line.partition(":")
        values = np.array(numbers.split(), dtype=np.float64)
        if values.size == 12:
            matrix = np.eye(4)
            matrix[:3, :] = values.reshape(3, 4)
            calibration[name.strip()] = matrix
    return calibration


class KittiSequence:
    """One sequence `root/sequences/NN`: scans, optional labels, times and LiDAR poses."""

    def __init__(self, root: Path | str, sequence: str, frame_id: str = "velodyne") -> None:
        self.root = Path(root)
        self.sequence = sequence
        self.frame_id = frame_id
        self.path = self.root / "sequences" / sequence
        velodyne = self.path / "velodyne"
        if not velodyne.is_dir():
            raise KittiError(f"{velodyne}: no such folder (expected the KITTI Odometry layout)")
        self.scan_files = sorted(velodyne.glob("*.bin"))
        if not self.scan_files:
            raise KittiError(f"{velodyne}: no .bin scans")
        self.times = self._read_times()
        self.poses = self._read_poses()

    @classmethod
    def sequences(cls, root: Path | str) -> list[str]:
        """Names of the sequences under `root/sequences` that hold scans."""
        folder = Path(root) / "sequences"
        return sorted(p.name for p in folder.iterdir() if (p / "velodyne").is_dir())

    def _read_times(self) -> npt.NDArray[np.float64]:
        path = self.path / "times.txt"
        if not path.is_file():
            return np.arange(len(self.scan_files), dtype=np.float64) * SCAN_PERIOD
        times = np.loadtxt(path, dtype=np.float64, ndmin=1)
        if len(times) != len(self.scan_files):
            raise KittiError(f"{path}: {len(times)} times for {len(self.scan_files)} scans")
        return times

    def _read_poses(self) -> npt.NDArray[np.float64] | None:
        """LiDAR poses [N, 4, 4] in the first LiDAR frame: inv(Tr) @ cam0 pose @ Tr."""
        candidates = [self.path / "poses.txt", self.root / "poses" / f"{self.sequence}.txt"]
        path = next((p for p in candidates if p.is_file()), None)
        if path is None:
            return None
        poses = _read_matrices(path)
        if len(poses) != len(self.scan_files):
            raise KittiError(f"{path}: {len(poses)} poses for {len(self.scan_files)} scans")
        calib = self.path / "calib.txt"
        tr = _read_calibration(calib).get("Tr", np.eye(4)) if calib.is_file() else np.eye(4)
        return np.linalg.inv(tr) @ poses @ tr

    def __len__(self) -> int:
        return len(self.scan_files)

    def scan(self, index: int) -> Scan:
        """Scan number `index` with its labels when labels/NNNNNN.label exists."""
        path = self.scan_files[index]
        points = read_velodyne(path)
        label_path = self.path / "labels" / f"{path.stem}.label"
        labels = None
        if label_path.is_file():
            labels = np.fromfile(label_path, dtype=np.uint32)
            if len(labels) != len(points):
                raise KittiError(f"{label_path}: {len(labels)} labels for {len(points)} points")
        return Scan(float(self.times[index]), self.frame_id, points, labels)

    def __iter__(self) -> Iterator[Scan]:
        return (self.scan(i) for i in range(len(self)))
