"""KISS-ICP against a source's own poses (simulator truth, a bag's or KITTI's odometry): the
error of each step as the node's odometry would register it (one StreamOdometry over the
drive), so the odometry noise a conditioned model sees is measured, not guessed."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from pcpnet_ros.errors import PcpnetError

__all__ = ["odometry_errors", "odometry_rows"]


def odometry_errors(
    truth: npt.NDArray[np.float64], estimate: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Per step of poses [N, 4, 4]: |estimated - true translation| (m), the angle of the
    rotation between them (rad) and the true speed of the step (m per step)."""
    true_steps = np.linalg.solve(truth[:-1], truth[1:])
    estimated_steps = np.linalg.solve(estimate[:-1], estimate[1:])
    translation = np.linalg.norm(true_steps[:, :3, 3] - estimated_steps[:, :3, 3], axis=1)
    difference = np.linalg.solve(true_steps, estimated_steps)
    cosine = (np.trace(difference[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0
    rotation = np.arccos(np.clip(cosine, -1.0, 1.0))
    return translation, rotation, np.linalg.norm(true_steps[:, :3, 3], axis=1)


def odometry_rows(specs: Sequence[str]) -> list[str]:
    """Printable rows: KISS-ICP's step errors against each source's poses (PcpnetError for a
    source without poses)."""
    from pcpnet_ros.benchmarks.core import cpu_description
    from pcpnet_ros.odometry import kiss_icp_poses
    from pcpnet_ros.sources import open_source

    rows = [f"KISS-ICP against the sources' poses, one odometry per drive; {cpu_description()}"]
    for spec in specs:
        with open_source(spec) as source:
            scans = list(source)
        if len(scans) < 2 or any(scan.pose is None for scan in scans):
            raise PcpnetError(f"{spec}: needs >= 2 scans, each with a pose of its own")
        truth = np.stack([scan.pose for scan in scans if scan.pose is not None])
        estimate = kiss_icp_poses([scan.xyz for scan in scans])
        translation, rotation, speed = odometry_errors(truth, estimate)
        rows.append(
            f"  {spec}: {len(scans)} scans, {speed.min():.2f}-{speed.max():.2f} m a step; step "
            f"error median {np.median(translation) * 1e3:.1f} mm, "
            f"90th percentile {np.percentile(translation, 90) * 1e3:.1f} mm, max "
            f"{translation.max() * 1e3:.1f} mm (step {int(translation.argmax()) + 1}); rotation "
            f"median {math.degrees(float(np.median(rotation))):.3f} deg"
        )
    return rows
