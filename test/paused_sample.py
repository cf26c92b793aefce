"""The real sample played twice, the second time after a pause: a source whose windows must not
span the break (a reset of the window and of the odometry)."""

from __future__ import annotations

from pathlib import Path


def paused_sample(sample: Path, folder: Path) -> Path:
    """A KITTI sequence folder in `folder` holding the sample's ten scans (symlinks) at 0.0-0.9 s
    and again at 5.0-5.9 s."""
    (folder / "velodyne").mkdir(parents=True)
    for number, scan in enumerate([*sorted((sample / "velodyne").glob("*.bin"))] * 2):
        (folder / "velodyne" / f"{number:06d}.bin").symlink_to(scan)
    times = [0.1 * k for k in range(10)] + [5.0 + 0.1 * k for k in range(10)]
    (folder / "times.txt").write_text("".join(f"{t:.6f}\n" for t in times))
    return folder
