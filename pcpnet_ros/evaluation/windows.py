"""Windows of a source with the scans that really came next, for scoring and training:
`evaluation_windows` walks a source through the same ScanWindow the node uses (its resets hold),
projecting each scan once, and gives each full window its F true future scans, their labels and
mover pixels, and the poses of the source or of one stream odometry."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from pcpnet_ros.labels import label_classes, moving_pixels, pixel_labels
from pcpnet_ros.odometry import OdometryError, track_breaks
from pcpnet_ros.range_image import SensorGeometry, reproject, scan_channels
from pcpnet_ros.scan import Scan
from pcpnet_ros.window import ScanWindow, Window, project_scan

if TYPE_CHECKING:
    from pcpnet_ros.odometry import StreamOdometry

__all__ = ["EvaluationWindow", "evaluation_windows"]


@dataclass(frozen=True)
class EvaluationWindow:
    """A full window and the F scans that really came next, all P + F consecutive in the source.

    `indices` are the source indices of the P past then the F future scans; `past` is the Window
    a predictor sees and `past_points` its scans' points [N_i, >=3] (for constant velocity);
    `future_range` holds the true future range images [F, H, W] and `future_points` their
    re-projected pixels [M_k, 3], the truth treated as a prediction is; `poses` [P + F, 4, 4]
    are the scans' poses in one frame when every one of them has one (the source's, or with
    `odometry` true the stream odometry's), else None; `past.poses` those of the P past scans.
    `future_labels` [F, H, W]
    (label_image of each future scan) and `future_movers` [F, H, W] (its pixels whose winning
    point has a moving class) when every future scan has labels; `future_channels`
    [F, 5, H, W] (scan_channels, for a labelling network) when asked for and some future scan
    has no labels.
    """

    indices: tuple[int, ...]
    past: Window
    past_points: tuple[npt.NDArray[np.float32], ...]
    future_range: npt.NDArray[np.float32]
    future_points: tuple[npt.NDArray[np.float32], ...]
    poses: npt.NDArray[np.float64] | None
    future_labels: npt.NDArray[np.uint8] | None = None
    future_movers: npt.NDArray[np.bool_] | None = None
    future_channels: npt.NDArray[np.float32] | None = None
    odometry: bool = False

    @property
    def past_poses(self) -> npt.NDArray[np.float64] | None:
        """Poses [P, 4, 4] of the past scans in one frame (what a predictor sees), or None."""
        return self.past.poses


@dataclass(frozen=True)
class _Entry:
    """One accepted scan of the current run, with the window that ended at it (None if not full),
    its label image and mover pixels when it has labels and its channels when asked for and it
    has none; `frame`
    numbers the odometry run its pose comes from (-1: the source's pose, or none)."""

    index: int
    points: npt.NDArray[np.float32]
    pose: npt.NDArray[np.float64] | None
    range: npt.NDArray[np.float32]
    truth: npt.NDArray[np.float32]
    window: Window | None
    labels: npt.NDArray[np.uint8] | None
    movers: npt.NDArray[np.bool_] | None
    channels: npt.NDArray[np.float32] | None
    frame: int = -1


def _stacked(images: list[npt.NDArray[Any] | None]) -> npt.NDArray[Any] | None:
    """The images stacked, or None unless every one is there."""
    present = [image for image in images if image is not None]
    return np.stack(present) if present and len(present) == len(images) else None


def _poses(entries: list[_Entry]) -> npt.NDArray[np.float64] | None:
    """The entries' poses stacked when each has one and all are in one frame, else None."""
    poses = [entry.pose for entry in entries if entry.pose is not None]
    frames = {entry.frame for entry in entries}
    return np.stack(poses) if len(poses) == len(entries) and len(frames) == 1 else None


def evaluation_windows(
    scans: Iterable[Scan],
    past_steps: int,
    future_steps: int,
    geometry: SensorGeometry,
    scan_period: float = 0.0,
    max_gap_factor: float = 1.5,
    channels: bool = False,
    odometry: StreamOdometry | None = None,
) -> Iterator[EvaluationWindow]:
    """Every window of `scans` (in order, each projected once) whose next `future_steps` scans
    arrive without resetting the ScanWindow(past_steps, scan_period, max_gap_factor), in order;
    duplicates are dropped as the ScanWindow drops them, so a window never spans a reset. With
    `channels`, windows whose future scans lack labels carry `future_channels`. With `odometry`,
    each accepted scan without a pose of its own is registered once, in order, the odometry
    starting over where the node's does (`odometry.track_breaks`); windows wholly inside one
    odometry run get its poses (a scan it fails on has none)."""
    scan_window = ScanWindow(past_steps, scan_period, max_gap_factor)
    run: deque[_Entry] = deque(maxlen=past_steps + future_steps)
    frame = 0  # the odometry run: a new one after every start-over
    registered: tuple[str, int] | None = None  # the last scan registered
    for index, scan in enumerate(scans):
        projected = project_scan(scan, geometry)
        projection, remission = projected.projection, projected.remission
        image = projection.range
        period_ns = scan_window.scan_period_ns
        arrival = scan_window.push_scan(projected)
        if arrival.duplicate:
            continue
        if arrival.reset is not None:  # the window kept only its newest scans: so does the run
            for _ in range(len(run) - len(scan_window) + 1):
                run.popleft()
        truth = reproject(image, geometry)
        raw = None if scan.labels is None else pixel_labels(projection.index, scan.labels)
        labels = None if raw is None else label_classes(raw)
        movers = None if raw is None else moving_pixels(raw)
        inputs = scan_channels(projection, remission) if channels and labels is None else None
        window = scan_window.window()
        pose, pose_frame = scan.pose, -1
        if odometry is not None and pose is None:
            if odometry.scans and track_breaks(registered, scan.frame_id, scan.stamp_ns, period_ns):
                odometry.reset()
                frame += 1
            registered = (scan.frame_id, scan.stamp_ns)
            try:
                pose, pose_frame = odometry.register(scan.points), frame
            except OdometryError:  # it reset itself: the next scan starts a new run
                frame += 1
        entry = _Entry(
            index, scan.points, pose, image, truth, window, labels, movers, inputs, pose_frame
        )
        run.append(entry)
        if len(run) == run.maxlen:
            past, future = list(run)[:past_steps], list(run)[past_steps:]
            last = past[-1].window
            assert last is not None  # the run's first P scans filled the window
            past_poses = _poses(past)
            from_odometry = past_poses is not None and past[0].frame >= 0
            yield EvaluationWindow(
                indices=tuple(entry.index for entry in run),
                past=replace(last, poses=past_poses) if from_odometry else last,
                past_points=tuple(entry.points for entry in past),
                future_range=np.stack([entry.range for entry in future]),
                future_points=tuple(entry.truth for entry in future),
                poses=_poses(list(run)),
                future_labels=_stacked([entry.labels for entry in future]),
                future_movers=_stacked([entry.movers for entry in future]),
                future_channels=_stacked([entry.channels for entry in future]),
                odometry=from_odometry,
            )
