"""Sources of scans behind one interface, `ScanSource`, one file each: `kitti` (a KITTI Odometry /
SemanticKITTI folder), `bag` (a rosbag2 bag), `simulated` (a drive simulated in memory).
`open_source` picks the right one for a path or spec."""

from __future__ import annotations

from pathlib import Path

from pcpnet_ros.sources.base import ScanSource, SourceError
from pcpnet_ros.sources.kitti import KittiSequence

__all__ = ["ScanSource", "SourceError", "open_source"]


def open_source(
    spec: str | Path, *, topic: str | None = None, odometry_topic: str | None = None
) -> ScanSource:
    """The source for `spec`, which is one of:

    - a rosbag2 bag: its folder (with metadata.yaml) or one .mcap / .db3 file; `topic` and
      `odometry_topic` name the PointCloud2 and Odometry topics when the bag has several;
    - a KITTI sequence folder (holding velodyne/, e.g. `.../sequences/08`), or a dataset root
      whose sequences/ holds exactly one sequence;
    - `sim` or `sim:seed=S,scans=M,sequence=K` (any subset; defaults seed 0, 60 scans, sequence
      0): a drive simulated in memory.

    Raises SourceError (or the source's own error) naming the spec when it is none of these.
    """
    if isinstance(spec, str) and spec.partition(":")[0] == "sim":
        from pcpnet_ros.sources.simulated import SimulatedSource

        return SimulatedSource.from_spec(spec)
    path = Path(spec)
    if (path / "metadata.yaml").is_file() or (path.is_file() and path.suffix in {".mcap", ".db3"}):
        from pcpnet_ros.sources.bag import BagSource

        return BagSource(path, topic, odometry_topic)
    if (path / "velodyne").is_dir():
        return KittiSequence(path)
    sequences = KittiSequence.sequences(path) if path.is_dir() else []
    if len(sequences) == 1:
        return KittiSequence(path, sequences[0])
    if sequences:
        raise SourceError(
            f"{path}: holds sequences {sequences}; give one folder, e.g. {path}/sequences/"
            f"{sequences[0]}"
        )
    problem = "not a source of scans" if path.exists() else "no such file or folder"
    raise SourceError(
        f"{path}: {problem}; expected a rosbag2 bag (folder with metadata.yaml, .mcap, .db3), a "
        "KITTI sequence folder (velodyne/) or root (sequences/NN), or sim:seed=1,scans=60"
    )
