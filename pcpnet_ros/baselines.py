"""The hand-made predictors PCPNet must beat: repeat the last scan, move it at constant velocity,
and the rigid world, the strongest (the newest two scans moved at constant velocity, holes
filled from their neighbours and the newest range image). Each returns range images [F, H, W]
(-1 empty), the form of `predictor.Prediction.range`, so re-projection and metrics are shared
with the model path."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.range_image import KITTI_HDL64, SensorGeometry, project

__all__ = [
    "NEIGHBOURS",
    "BaselineError",
    "constant_velocity",
    "fill_empty_holes",
    "fill_holes",
    "last_motion",
    "nearest_neighbour",
    "predict_constant_velocity",
    "repeat_last",
    "rigid_world",
]


NEIGHBOURS = (1, 3)
"""Rows and columns around a hole of the rigid world whose nearest range fills it: chosen by
measurement on the real sample and three simulated drives (README, Evaluation)."""


class BaselineError(PcpnetError, ValueError):
    """Inputs a baseline cannot predict from (wrong shapes, too few past scans or poses)."""


def _check_steps(future_steps: int) -> None:
    if future_steps < 1:
        raise BaselineError(f"future_steps must be >= 1, got {future_steps}")


def repeat_last(past_range: npt.ArrayLike, future_steps: int) -> npt.NDArray[np.float32]:
    """The last range image of a window [P, H, W], repeated: [F, H, W]."""
    _check_steps(future_steps)
    past = np.asarray(past_range, dtype=np.float32)
    if past.ndim != 3 or not len(past):
        raise BaselineError(f"past_range must be a [P, H, W] array, got shape {past.shape}")
    return np.repeat(past[-1:], future_steps, axis=0)


def last_motion(poses: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """T_{t-1 -> t} = inv(pose_{t-1}) @ pose_t of the last two of poses [P, 4, 4]: the newest
    sensor frame expressed in the one before."""
    matrices = np.asarray(poses, dtype=np.float64)
    if matrices.ndim != 3 or matrices.shape[1:] != (4, 4) or len(matrices) < 2:
        raise BaselineError(f"poses must be [P >= 2, 4, 4], got shape {matrices.shape}")
    motion: npt.NDArray[np.float64] = np.linalg.solve(matrices[-2], matrices[-1])
    return motion


def constant_velocity(
    last_points: npt.ArrayLike,
    motion: npt.ArrayLike,
    future_steps: int,
    geometry: SensorGeometry = KITTI_HDL64,
) -> npt.NDArray[np.float32]:
    """Range images [F, H, W] of the last scan's points [N, >=3] seen from the sensor after the
    step T_{t-1 -> t} (4x4) repeats k = 1..F times: points_k = inv(T)^k @ points (static world)."""
    _check_steps(future_steps)
    points = np.asarray(last_points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise BaselineError(f"last_points must be an (N, >=3) array, got shape {points.shape}")
    step = np.asarray(motion, dtype=np.float64)
    if step.shape != (4, 4):
        raise BaselineError(f"motion must be a 4x4 matrix, got shape {step.shape}")
    inverse = np.linalg.inv(step)
    xyz = points[:, :3].astype(np.float64)
    transform = np.eye(4)
    images = np.empty((future_steps, *geometry.shape), dtype=np.float32)
    for k in range(future_steps):
        transform = inverse @ transform
        moved = xyz @ transform[:3, :3].T + transform[:3, 3]
        images[k] = project(moved.astype(np.float32), geometry).range
    return images


def predict_constant_velocity(
    past_points: Sequence[npt.ArrayLike],
    future_steps: int,
    poses: npt.ArrayLike | None = None,
    geometry: SensorGeometry = KITTI_HDL64,
) -> npt.NDArray[np.float32]:
    """`constant_velocity` of a window's scans [N_i, >=3] (oldest first), with the last step's
    motion from the LiDAR poses [P, 4, 4] when given, else from KISS-ICP run over the scans."""
    if len(past_points) < 2:
        raise BaselineError(f"constant velocity needs >= 2 past scans, got {len(past_points)}")
    if poses is None:
        from pcpnet_ros.odometry import kiss_icp_poses

        poses = kiss_icp_poses(past_points)
    return constant_velocity(past_points[-1], last_motion(poses), future_steps, geometry)


def _in_newest_frame(
    points: npt.ArrayLike, pose: npt.NDArray[np.float64], newest: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    xyz = np.asarray(points)[:, :3].astype(np.float64)
    relative = np.linalg.solve(newest, pose)  # this scan's frame -> the newest scan's
    transformed: npt.NDArray[np.float64] = xyz @ relative[:3, :3].T + relative[:3, 3]
    return transformed


def _nearest_or_inf(
    images: npt.NDArray[np.float32], rows: int, columns: int
) -> npt.NDArray[np.float32]:
    """`nearest_neighbour` with inf where there is none."""
    return _nearest_of_ranges(np.where(images > 0, images, np.float32(np.inf)), rows, columns)


def _nearest_of_ranges(
    along_row: npt.NDArray[np.float32], rows: int, columns: int
) -> npt.NDArray[np.float32]:
    """`nearest_neighbour` of range images [F, H, W] that are inf where empty, inf where there
    is none (a new array). The columns' minimum runs over the row padded by its wrapped ends,
    its window doubling with each step (slices, no rolled copies)."""
    reach, height = min(columns, along_row.shape[2]), along_row.shape[1]
    if reach:
        window, span = 2 * reach + 1, 1
        wrapped = np.concatenate([along_row[..., -reach:], along_row, along_row[..., :reach]], 2)
        while span < window:  # wrapped[..., i] is the minimum of span padded columns from i
            step = min(span, window - span)
            wrapped = np.minimum(wrapped[..., :-step], wrapped[..., step:])
            span += step
        along_row = wrapped
    nearest = along_row.copy()
    for row in range(1, min(rows, height - 1) + 1):  # rows do not wrap
        np.minimum(nearest[:, row:], along_row[:, :-row], out=nearest[:, row:])
        np.minimum(nearest[:, :-row], along_row[:, row:], out=nearest[:, :-row])
    return nearest


def nearest_neighbour(
    images: npt.NDArray[np.float32], rows: int, columns: int
) -> npt.NDArray[np.float32]:
    """For each pixel of range images [F, H, W] (-1 empty) the smallest range among the
    non-empty pixels at most `rows` rows and `columns` columns away, itself included (columns
    wrap: a full turn), -1 where there is none: the surface nearest the sensor around it, as a
    z-buffer sees it. A separable minimum."""
    nearest = _nearest_or_inf(images, rows, columns)
    nearest[np.isinf(nearest)] = -1.0
    return nearest


def rigid_world(
    past_points: Sequence[npt.ArrayLike],
    poses: npt.ArrayLike,
    future_steps: int,
    geometry: SensorGeometry = KITTI_HDL64,
    scans: int = 2,
    newest_range: npt.ArrayLike | None = None,
    neighbours: tuple[int, int] = NEIGHBOURS,
) -> npt.NDArray[np.float32]:
    """Range images [F, H, W] of a static world: the newest `scans` of past_points [N_i, >=3]
    (oldest first) brought into the newest scan's frame by their poses [P, 4, 4], then seen
    from the sensor after the last step's motion repeats k = 1..F times (nearest point wins).
    With the newest range image [H, W] (`newest_range`, -1 empty), a pixel left empty where it
    has a point is a hole, not a sky: it takes the nearest range among its neighbours up to
    `neighbours` (rows, columns) away (the moved points spread apart as the car nears them;
    (0, 0): none),
    else the newest image's (what moves with the car, its own rings and the road right around
    it, stays where it was). Pixels the newest scan saw empty stay empty."""
    _check_steps(future_steps)
    matrices = np.asarray(poses, dtype=np.float64)
    if len(past_points) < 2 or len(matrices) < len(past_points):
        raise BaselineError(
            f"rigid_world needs >= 2 past scans with a pose each, got {len(past_points)} scans "
            f"and {len(matrices)} poses"
        )
    if not 1 <= scans <= len(past_points):
        raise BaselineError(f"scans must be 1..{len(past_points)}, got {scans}")
    if min(neighbours) < 0:
        raise BaselineError(f"neighbours must be >= 0 rows and columns, got {neighbours}")
    matrices = matrices[: len(past_points)]
    newest = matrices[-1]
    older = zip(past_points[-scans:-1], matrices[-scans:-1], strict=True)
    newest_points = np.asarray(past_points[-1])[:, :3].astype(np.float64)
    cloud = np.concatenate(
        [*(_in_newest_frame(points, pose, newest) for points, pose in older), newest_points]
    )
    images = constant_velocity(cloud, last_motion(matrices), future_steps, geometry)
    if newest_range is not None:
        last = np.asarray(newest_range, dtype=np.float32)
        if last.shape != geometry.shape:
            raise BaselineError(f"newest_range must be {geometry.shape}, got {last.shape}")
        fill_holes(images, last, neighbours)
    return images


def fill_holes(
    images: npt.NDArray[np.float32],
    newest_range: npt.NDArray[np.float32],
    neighbours: tuple[int, int] = NEIGHBOURS,
) -> None:
    """Fill, in place, the holes of moved range images [F, H, W]: pixels left empty where the
    newest range image [H, W] has a point take the nearest range among their neighbours up to
    `neighbours` (rows, columns) away, else the newest image's; the rigid world's last step."""
    holes = (images < 0) & (newest_range > 0)
    nearest = _nearest_or_inf(images, *neighbours) if any(neighbours) else None
    _fill(images, holes, nearest, newest_range)


def fill_empty_holes(
    ranges: npt.NDArray[np.float32],
    newest_range: npt.NDArray[np.float32],
    neighbours: tuple[int, int] = NEIGHBOURS,
) -> None:
    """`fill_holes` of range images [F, H, W] that are inf where empty (the prior's render
    buffers, spared a conversion), in place."""
    holes = np.isinf(ranges) & (newest_range > 0)
    nearest = _nearest_of_ranges(ranges, *neighbours) if any(neighbours) else None
    _fill(ranges, holes, nearest, newest_range)


def _fill(
    images: npt.NDArray[np.float32],
    holes: npt.NDArray[np.bool_],
    nearest: npt.NDArray[np.float32] | None,
    newest_range: npt.NDArray[np.float32],
) -> None:
    """Fill the `holes` of `images` in place with the `nearest` range among their neighbours
    (inf where none; a new array, overwritten here), else (or without any) the newest image's;
    masked copies, no index arrays."""
    if nearest is None:
        np.copyto(images, newest_range, where=holes)
        return
    np.copyto(nearest, newest_range, where=np.isinf(nearest))
    np.putmask(images, holes, nearest)
