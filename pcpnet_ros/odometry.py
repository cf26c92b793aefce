"""LiDAR odometry for scans without poses: KISS-ICP (Vizzo et al., RA-L 2023), its Python API."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from pcpnet_ros.errors import PcpnetError

__all__ = ["OdometryError", "kiss_icp_poses"]

MAX_RANGE = 100.0
"""Metres: farther returns are dropped (an HDL-64E's are sparse and noisy beyond)."""

MIN_RANGE = 3.0
"""Metres: nearer returns are dropped (the ego vehicle and its roof rack)."""

VOXEL_SIZE = 1.0
"""Metres: KISS-ICP's map voxel, its own choice of max_range / 100 for a 64-beam car LiDAR."""


class OdometryError(PcpnetError, ValueError):
    """Scans odometry cannot run on (wrong shapes, too few points)."""


def kiss_icp_poses(
    scans: Sequence[npt.ArrayLike],
    max_range: float = MAX_RANGE,
    min_range: float = MIN_RANGE,
    voxel_size: float = VOXEL_SIZE,
) -> npt.NDArray[np.float64]:
    """LiDAR poses [N, 4, 4] of scans [N_i, >=3] (x, y, z first) in the first scan's frame, the
    first being the identity; no deskewing (KITTI's scans are motion-compensated already)."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.config.config import DataConfig, MappingConfig, RegistrationConfig
    from kiss_icp.kiss_icp import KissICP

    # One registration thread: TBB's parallel reductions are not order-stable, so more threads
    # give poses that differ in the last bits from run to run (and evaluate promises identical
    # results for any number of workers).
    config = KISSConfig(
        data=DataConfig(max_range=max_range, min_range=min_range, deskew=False),
        mapping=MappingConfig(voxel_size=voxel_size),
        registration=RegistrationConfig(max_num_threads=1),
    )
    odometry = KissICP(config)
    poses = np.empty((len(scans), 4, 4))
    for number, scan in enumerate(scans):
        points = np.asarray(scan)
        if points.ndim != 2 or points.shape[1] < 3:
            raise OdometryError(f"scan {number} must be an (N, >=3) array, got {points.shape}")
        xyz = points[:, :3].astype(np.float64)
        kept = np.linalg.norm(xyz, axis=1)
        if np.count_nonzero((kept > min_range) & (kept < max_range)) < 100:
            raise OdometryError(
                f"scan {number} has fewer than 100 points between {min_range} and {max_range} m"
            )
        odometry.register_frame(xyz, np.zeros(0))
        poses[number] = odometry.last_pose
    return poses
