"""LiDAR odometry for scans without poses: KISS-ICP (Vizzo et al., RA-L 2023), its Python API,
run once over a stream (`StreamOdometry`, what the node and evaluation use) or over a list."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.scan_period import PAUSE_PERIODS

__all__ = [
    "CONVERGENCE",
    "MAX_ITERATIONS",
    "MAX_STEP_DEVIATION",
    "MAX_STEP_ROTATION",
    "MAX_STEP_TRANSLATION",
    "MIN_POINTS",
    "ODOMETRY_VERSION",
    "QUICK_DEVIATION",
    "QUICK_ITERATIONS",
    "SETTLED_SCANS",
    "OdometryError",
    "StreamOdometry",
    "check_registrable",
    "kiss_icp_poses",
    "scan_xyz",
    "step_size",
    "track_breaks",
]

MAX_RANGE = 100.0
"""Metres: farther returns are dropped (an HDL-64E's are sparse and noisy beyond)."""

MIN_RANGE = 3.0
"""Metres: nearer returns are dropped (the ego vehicle and its roof rack)."""

VOXEL_SIZE = 1.0
"""Metres: KISS-ICP's map voxel, its own choice of max_range / 100 for a 64-beam car LiDAR."""

ODOMETRY_VERSION = 3
"""Bumped whenever StreamOdometry's poses change (training caches hold priors made from them)."""

CONVERGENCE = 1e-3
"""ICP stops once an iteration moves the pose less than this (KISS-ICP's default: 1e-4). On
the real sample the poses move by at most 5 mm (a tenth of a pixel at 30 m) and a
registration takes about 70 % of the time (README, Ego-motion)."""

MAX_ITERATIONS = 50
"""ICP gives up after this many iterations (KISS-ICP's default: 500). Every scan of the real
sample and of simulated drives converges well before (their poses are those of 500); a scan
that does not (a jump in the stream) took up to 1.5 s on a busy 2-core CPU, holding up every
scan behind it, and about 0.2 s with 50. On a settled track a probe now gives up once the pose
leaves MAX_STEP_DEVIATION (`StreamOdometry._align`; the looped sample's jump back: 145 -> 53
ms)."""


QUICK_ITERATIONS = 4
"""ICP iterations tried first once a track has a velocity to guess from (two scans registered since
its start; coasting keeps it): where they move the constant-velocity guess by at most
QUICK_DEVIATION the step is taken from them, else ICP goes on from there up to MAX_ITERATIONS
(KISS-ICP's first steps on a moving car, a jump in the stream). The default model's Chamfer
distance with these poses against those of full ICP (1 point in 2, as the node registers): real
sample +0.9 %, windows 6-17 of five simulated drives -1.9 to +0.5 %, their first 6 windows -5.7 to
+1.4 %; a settled registration 31 -> 18-28 ms on the sample, 50 -> 29-36 ms on a simulated drive
(Zen 3). Capped at 4 without going on, KISS-ICP's first steps on a moving car caught up over ten
scans instead of five (a traffic drive's first 6 windows 1.27 instead of 0.83), and the looped
sample's jump back moved only 0.10-0.26 m, inside MAX_STEP_DEVIATION."""

QUICK_DEVIATION = 0.05
"""Metres: the most QUICK_ITERATIONS may move the guess for the step to be taken from them (the
real sample's settled steps: 0.01-0.05 m; its looped jump back: 0.10-0.13 m after 4 iterations,
0.52-0.58 m once ICP converged, which MAX_STEP_DEVIATION refuses)."""

MIN_POINTS = 100
"""A scan with fewer points between MIN_RANGE and MAX_RANGE cannot be registered."""

MAX_STEP_TRANSLATION = 5.0
"""Metres: a registration that moves the sensor farther between two scans (50 m/s at 10 Hz) is
a failure or a jump in the stream (a bag that loops), not motion."""

MAX_STEP_ROTATION = math.radians(30.0)
"""Radians: the same for the rotation between two scans."""

MAX_STEP_DEVIATION = 0.3
"""Metres: once a track is settled, a step that moves the sensor this much farther than the last
step predicted (30 m/s² at 10 Hz, three times a braking car's) is a registration gone wrong or a
jump in the stream, not motion: the real sample looped (the sensor 7 m back at every loop) gives
0.52-0.58 m, and registered, such a step corrupts the map (the place held twice, every later
registration slower and worse), so the track starts over instead. Settled steps deviate by at
most 0.19 m on simulated drives at 7-11 m/s and 0.05 m on the real sample."""

SETTLED_SCANS = 8
"""Scans registered in a row (none coasted) before MAX_STEP_DEVIATION applies: KISS-ICP's first
steps on a moving car come out short (no velocity yet) and are corrected within the first six
scans, by up to 1.2 m; a registration after coasted scans corrects the coast (the sample's after
five: 0.31 m), and the step after it inherits that correction."""


class OdometryError(PcpnetError, ValueError):
    """Scans odometry cannot run on (wrong shapes, too few points) or a step it cannot trust."""


def _deviation(guess: npt.NDArray[np.float64], pose: npt.NDArray[np.float64]) -> float:
    """Metres between the positions of two poses [4, 4], in the guess's frame."""
    return float(np.linalg.norm(np.linalg.solve(guess, pose)[:3, 3]))


def _still(pose: npt.NDArray[np.float64], moved: npt.NDArray[np.float64]) -> bool:
    """Whether ICP's iterations from `pose` to `moved` moved it by less than CONVERGENCE (its
    first step was below the criterion: it had converged)."""
    translation, rotation = step_size(np.asarray(np.linalg.solve(pose, moved), dtype=np.float64))
    return translation + rotation < CONVERGENCE


def step_size(step: npt.NDArray[np.float64]) -> tuple[float, float]:
    """(translation in metres, rotation angle in radians) of a 4x4 rigid step."""
    cosine = (np.trace(step[:3, :3]) - 1.0) / 2.0
    return float(np.linalg.norm(step[:3, 3])), float(np.arccos(np.clip(cosine, -1.0, 1.0)))


class StreamOdometry:
    """One KISS-ICP odometry over a stream of scans, each registered once, in order: `register`
    returns the newest scan's pose [4, 4] in the first scan's frame; `reset` starts over (a new
    map, the next scan the identity). A scan with too few points, a step larger than
    MAX_STEP_TRANSLATION / MAX_STEP_ROTATION or one deviating from the last step by more than
    MAX_STEP_DEVIATION (after SETTLED_SCANS in a row) raises OdometryError and resets."""

    def __init__(
        self,
        max_range: float = MAX_RANGE,
        min_range: float = MIN_RANGE,
        voxel_size: float = VOXEL_SIZE,
    ) -> None:
        from kiss_icp.config import KISSConfig
        from kiss_icp.config.config import DataConfig, MappingConfig, RegistrationConfig

        # One registration thread: TBB's parallel reductions are not order-stable, so more
        # threads give poses that differ in the last bits from run to run (and evaluate
        # promises identical results for any number of workers).
        self._config = KISSConfig(
            data=DataConfig(max_range=max_range, min_range=min_range, deskew=False),
            mapping=MappingConfig(voxel_size=voxel_size),
            registration=RegistrationConfig(
                max_num_iterations=MAX_ITERATIONS,
                max_num_threads=1,
                convergence_criterion=CONVERGENCE,
            ),
        )
        self.min_range, self.max_range = min_range, max_range
        from kiss_icp.registration import Registration

        self._quick = Registration(QUICK_ITERATIONS, CONVERGENCE, max_num_threads=1)
        self.reset()

    def reset(self) -> None:
        """Forget the map: the next scan registered is the identity."""
        from kiss_icp.kiss_icp import KissICP

        self._odometry = KissICP(self._config)
        self.scans = 0
        self._in_a_row = 0  # scans registered since the last reset or coast
        self._velocity = False  # last_delta is a step between two poses of this track

    def register(self, points: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The pose [4, 4] of the scan `points` [N, >=3] (x, y, z first) after the ones before."""
        try:
            xyz = scan_xyz(points).astype(np.float64)
            check_registrable(xyz, self.min_range, self.max_range)
        except OdometryError:
            self.reset()
            raise
        odometry = self._odometry  # KissICP.register_frame's steps, the map updated last
        previous = odometry.last_pose.copy()
        predicted = previous @ odometry.last_delta
        frame = odometry.preprocessor.preprocess(xyz, np.zeros(0), odometry.last_delta)
        source, frame_downsample = odometry.voxelize(frame)
        settled = self._in_a_row >= SETTLED_SCANS
        pose = self._align(source, predicted, quick=self._velocity, watched=settled)
        step, correction = np.linalg.solve(previous, pose), np.linalg.solve(predicted, pose)
        translation, rotation = step_size(step)
        if translation > MAX_STEP_TRANSLATION or rotation > MAX_STEP_ROTATION:
            self.reset()
            raise OdometryError(
                f"odometry jumped {translation:.1f} m and {math.degrees(rotation):.0f} deg "
                "between two scans (a degenerate scan or a jump in the stream)"
            )
        deviation = float(np.linalg.norm(correction[:3, 3]))
        if self._in_a_row >= SETTLED_SCANS and deviation > MAX_STEP_DEVIATION:
            self.reset()
            raise OdometryError(
                f"odometry's step differs by {deviation:.3f} m from the last one (more than "
                f"{MAX_STEP_DEVIATION:g} m: a jump in the stream or a registration gone wrong)"
            )
        odometry.adaptive_threshold.update_model_deviation(correction)
        odometry.local_map.update(frame_downsample, pose)
        odometry.last_delta = step
        odometry.last_pose = pose
        self._velocity = self.scans > 0
        self.scans += 1
        self._in_a_row += 1
        return pose

    def _align(
        self,
        source: npt.NDArray[np.float64],
        guess: npt.NDArray[np.float64],
        quick: bool,
        watched: bool,
    ) -> npt.NDArray[np.float64]:
        """ICP of the voxelised scan against the map from `guess`: with `quick`
        QUICK_ITERATIONS first, the step taken from them where they moved the guess by at most
        QUICK_DEVIATION, else ICP's own from there. `watched` (a settled track) probes first,
        QUICK_ITERATIONS at a time, and returns the probe's pose as soon as it is more than
        MAX_STEP_DEVIATION from the guess, for `register` to refuse (a jump back in the
        stream, which ICP took 50 iterations to give up on); a probe that settles is dropped,
        so every pose kept is ICP's own."""
        pose = guess
        if quick:
            pose = self._icp(self._quick, source, guess)
            if _deviation(guess, pose) <= QUICK_DEVIATION:
                return pose
        if watched:
            probe = pose
            for _ in range(QUICK_ITERATIONS, MAX_ITERATIONS, QUICK_ITERATIONS):
                moved = self._icp(self._quick, source, probe)
                if _deviation(guess, moved) > MAX_STEP_DEVIATION:
                    return moved
                if _still(probe, moved):
                    break
                probe = moved
        return self._icp(self._odometry.registration, source, pose)

    def _icp(
        self, registration: Any, source: npt.NDArray[np.float64], start: npt.NDArray[np.float64]
    ) -> npt.NDArray[np.float64]:
        """`registration`'s ICP of `source` against the map from the pose `start`."""
        odometry = self._odometry
        sigma = odometry.adaptive_threshold.get_threshold()
        pose = registration.align_points_to_map(
            points=source,
            voxel_map=odometry.local_map,
            initial_guess=start,
            max_correspondance_distance=3 * sigma,
            kernel=sigma,
        )
        return np.asarray(pose, dtype=np.float64)

    @property
    def can_coast(self) -> bool:
        """Whether `coast` can extrapolate: two scans registered since the last reset."""
        return self.scans >= 2

    def guess(self) -> npt.NDArray[np.float64] | None:
        """The next scan's pose at the last step's motion (where ICP starts from) once the
        track has a velocity (two scans registered since the last reset; coasting keeps it),
        else None."""
        if not self._velocity:
            return None
        return np.array(self._odometry.last_pose @ self._odometry.last_delta, dtype=np.float64)

    def coast(self) -> npt.NDArray[np.float64]:
        """The pose of a scan not registered (a node shedding work), extrapolated at the last
        step's motion; the next `register` starts from one step further, so the track goes on,
        its quick ICP first (a coasted step is the constant-velocity guess: registering the
        next scan from it in full cost 4x a settled step, and a node behind the stream fell
        further behind)."""
        if not self.can_coast:
            raise OdometryError("coasting needs two registered scans")
        pose: npt.NDArray[np.float64] = self._odometry.last_pose @ self._odometry.last_delta
        self._odometry.last_pose = pose
        self.scans += 1
        self._in_a_row = 0
        return np.array(pose, dtype=np.float64)


def check_registrable(
    xyz: npt.NDArray[Any], min_range: float = MIN_RANGE, max_range: float = MAX_RANGE
) -> None:
    """OdometryError unless the points [N, 3] hold MIN_POINTS between min_range and max_range:
    what a registration needs, checked before one starts."""
    squared = (xyz * xyz) @ np.ones(3, dtype=xyz.dtype)  # squared ranges, cheaper than einsum
    kept = np.count_nonzero((squared > min_range * min_range) & (squared < max_range * max_range))
    if kept < MIN_POINTS:
        raise OdometryError(
            f"a scan has {kept} points between {min_range:g} and {max_range:g} m "
            f"(odometry needs {MIN_POINTS})"
        )


def scan_xyz(points: npt.ArrayLike) -> npt.NDArray[Any]:
    """The x, y, z columns (a view) of a scan's points [N, >=3]; OdometryError for another
    shape."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] < 3:
        raise OdometryError(f"a scan must be an (N, >=3) array, got shape {array.shape}")
    return array[:, :3]


def track_breaks(
    last: tuple[str, int] | None, frame_id: str, stamp_ns: int, period_ns: int | None
) -> bool:
    """Whether an odometry must start over before the scan (`frame_id`, `stamp_ns`) that follows
    the last one registered (`last`: its frame and stamp; None: none yet): another frame, an
    earlier stamp (a bag that loops) or a pause of more than PAUSE_PERIODS scan periods, breaks
    no map spans. A lost or rejected scan does not: the sensor's track goes on. The node and
    `evaluation_windows` share this rule."""
    if last is None:
        return False
    last_frame, last_stamp_ns = last
    paused = period_ns is not None and stamp_ns - last_stamp_ns > PAUSE_PERIODS * period_ns
    return frame_id != last_frame or stamp_ns < last_stamp_ns or paused


def kiss_icp_poses(
    scans: Sequence[npt.ArrayLike],
    max_range: float = MAX_RANGE,
    min_range: float = MIN_RANGE,
    voxel_size: float = VOXEL_SIZE,
) -> npt.NDArray[np.float64]:
    """LiDAR poses [N, 4, 4] of scans [N_i, >=3] (x, y, z first) in the first scan's frame, the
    first being the identity; no deskewing (KITTI's scans are motion-compensated already).
    OdometryError names the scan that failed."""
    odometry = StreamOdometry(max_range, min_range, voxel_size)
    poses = np.empty((len(scans), 4, 4))
    for number, scan in enumerate(scans):
        try:
            poses[number] = odometry.register(scan)
        except OdometryError as error:
            raise OdometryError(f"scan {number}: {error}") from None
    return poses
