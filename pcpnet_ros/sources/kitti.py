"""KITTI Odometry / SemanticKITTI sequences on disk (also what `simulate` writes).

SEQUENCE/velodyne/NNNNNN.bin   float32 x, y, z, reflectance per point
SEQUENCE/labels/NNNNNN.label   uint32 per point (optional)
SEQUENCE/times.txt             seconds per scan (optional: 10 Hz from 0 without it)
SEQUENCE/calib.txt             Tr (LiDAR -> cam0), needed with poses
SEQUENCE/poses.txt or ROOT/poses/NN.txt   cam0 poses, 3x4 row-major per line (optional)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

from pcpnet_ros.scan import Scan
from pcpnet_ros.sources.base import ScanSource, SourceError, relative_poses, stamps_ns

__all__ = ["SCAN_PERIOD", "KittiError", "KittiSequence", "read_labels", "read_velodyne"]

SCAN_PERIOD = 0.1
"""Seconds between scans when a sequence has no times.txt (the HDL-64E spins at 10 Hz)."""


class KittiError(SourceError):
    """A KITTI folder or file that is missing or malformed; the message names the path."""


def read_velodyne(path: Path) -> npt.NDArray[np.float32]:
    """Points [N, 4] (x, y, z, reflectance) of one velodyne .bin file."""
    try:
        size = path.stat().st_size
        if size % 16:
            raise KittiError(f"{path}: size {size} bytes is not a multiple of 16 (x, y, z, r)")
        return np.fromfile(path, dtype="<f4").astype(np.float32, copy=False).reshape(-1, 4)
    except OSError as error:
        raise KittiError(f"{path}: cannot read ({error.strerror or error})") from None


def read_labels(path: Path, points: int) -> npt.NDArray[np.uint32]:
    """Labels [points] of one .label file; the count must match the scan's."""
    try:
        size = path.stat().st_size
        if size != 4 * points:
            raise KittiError(f"{path}: {size} bytes, need {points} labels x 4 bytes for the scan")
        return np.fromfile(path, dtype="<u4").astype(np.uint32, copy=False)
    except OSError as error:
        raise KittiError(f"{path}: cannot read ({error.strerror or error})") from None


def _read_numbers(path: Path, columns: int | None = None) -> npt.NDArray[np.float64]:
    """A text file of numbers as float64 [lines, columns] ([lines] when columns is None)."""
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=1 if columns is None else 2)
    except (OSError, ValueError) as error:
        raise KittiError(f"{path}: not a table of numbers ({error})") from None
    if columns is not None and values.shape[1] != columns:
        raise KittiError(f"{path}: expected {columns} numbers per line, got {values.shape[1]}")
    if columns is None and values.ndim != 1:
        raise KittiError(f"{path}: expected one number per line")
    return values


def _read_matrices(path: Path) -> npt.NDArray[np.float64]:
    """Rows of 12 numbers (3x4 row-major) as [N, 4, 4] homogeneous matrices."""
    values = _read_numbers(path, 12)
    matrices = np.tile(np.eye(4), (len(values), 1, 1))
    matrices[:, :3, :] = values.reshape(-1, 3, 4)
    return matrices


def read_calibration(path: Path) -> dict[str, npt.NDArray[np.float64]]:
    """calib.txt as name -> 4x4 matrix (P0..P3, Tr) for its lines of 12 numbers."""
    calibration = {}
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise KittiError(f"{path}: cannot read ({error})") from None
    for number, line in enumerate(lines, 1):
        name, _, numbers = line.partition(":")
        try:
            values = np.array(numbers.split(), dtype=np.float64)
        except ValueError:
            raise KittiError(f"{path}: line {number} is not 'NAME: numbers'") from None
        if values.size == 12:
            matrix = np.eye(4)
            matrix[:3, :] = values.reshape(3, 4)
            calibration[name.strip()] = matrix
    return calibration


class KittiSequence(ScanSource):
    """One sequence: `root/sequences/sequence`, or the folder `root` itself when `sequence` is
    None. Scans carry labels when labels/NNNNNN.label exists and LiDAR poses when poses exist."""

    def __init__(
        self, root: Path | str, sequence: str | None = None, frame_id: str = "velodyne"
    ) -> None:
        self.path = Path(root) if sequence is None else Path(root) / "sequences" / sequence
        self.sequence = self.path.name
        self.frame_id = frame_id
        velodyne = self.path / "velodyne"
        if not velodyne.is_dir():
            raise KittiError(f"{velodyne}: no such folder (expected the KITTI Odometry layout)")
        self.scan_files = sorted(velodyne.glob("*.bin"))
        if not self.scan_files:
            raise KittiError(f"{velodyne}: no .bin scans")
        self.times = self._read_times()
        """Seconds per scan (float64 [N])."""
        self.stamps_ns = stamps_ns(self.times)
        """Exact stamps per scan (int64 ns [N]), the times rounded to nanoseconds."""
        self.poses = self._read_poses()
        """LiDAR poses [N, 4, 4] in the first scan's LiDAR frame, or None."""

    @classmethod
    def sequences(cls, root: Path | str) -> list[str]:
        """Names of the sequences under `root/sequences` that hold scans."""
        folder = Path(root) / "sequences"
        if not folder.is_dir():
            return []
        return sorted(p.name for p in folder.iterdir() if (p / "velodyne").is_dir())

    def __str__(self) -> str:
        return str(self.path)

    def _read_times(self) -> npt.NDArray[np.float64]:
        path = self.path / "times.txt"
        if not path.is_file():
            return np.arange(len(self.scan_files), dtype=np.float64) * SCAN_PERIOD
        times = _read_numbers(path)
        if len(times) != len(self.scan_files):
            raise KittiError(f"{path}: {len(times)} times for {len(self.scan_files)} scans")
        return times

    def _read_poses(self) -> npt.NDArray[np.float64] | None:
        """LiDAR poses relative to the first: inv(Tr) @ cam0 pose @ Tr, then inv(L0) @ Li."""
        candidates = [self.path / "poses.txt"]
        if self.path.parent.name == "sequences":
            candidates.append(self.path.parent.parent / "poses" / f"{self.sequence}.txt")
        path = next((p for p in candidates if p.is_file()), None)
        if path is None:
            return None
        poses = _read_matrices(path)
        if len(poses) != len(self.scan_files):
            raise KittiError(f"{path}: {len(poses)} poses for {len(self.scan_files)} scans")
        calib = self.path / "calib.txt"
        if not calib.is_file():
            raise KittiError(
                f"{calib}: missing, needed to turn the cam0 poses of {path} into LiDAR poses"
            )
        tr = read_calibration(calib).get("Tr")
        if tr is None:
            raise KittiError(f"{calib}: no Tr line (LiDAR -> cam0), needed with {path}")
        return relative_poses(np.linalg.inv(tr) @ poses @ tr)

    def __len__(self) -> int:
        return len(self.scan_files)

    def _read(self, index: int) -> Scan:
        path = self.scan_files[index]
        points = read_velodyne(path)
        label_path = self.path / "labels" / f"{path.stem}.label"
        labels = read_labels(label_path, len(points)) if label_path.is_file() else None
        pose = None if self.poses is None else self.poses[index]
        return Scan(int(self.stamps_ns[index]), self.frame_id, points, labels, pose)
