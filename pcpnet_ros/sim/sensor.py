"""Spinning LiDAR beam model: ring geometry, firing times, self-occlusion, noise and dropouts.

The default is the Velodyne HDL-64E of KITTI. It has two blocks of 32 lasers: the upper block fans
from about +2 to -8.5 deg in 1/3 deg steps, the lower block from about -9 to -24.9 deg in about
1/2 deg steps (the defaults are fitted to the real sample). The emitters sit a little above the
sensor origin (about 0.20 m for the upper block and 0.12 m for the lower one), so the elevation
seen from the origin depends on range: near points look higher. Each ring also wobbles with
azimuth: the spin axis is tilted by about 0.23 deg in the sensor frame (an error ~ sin(azimuth))
and the steeper lasers have an error ~ sin(2 azimuth) of up to about 0.75 deg. Both were measured
on the real sample by a least-squares fit of elevation against 1 / range and the sine and cosine
of the azimuth and of twice the azimuth, ring by ring; together they spread a ring over 2-4 rows
of the KITTI range image as in real scans. The head spins clockwise seen from above at 10 Hz: the
sweep starts behind the car, passes the left side, faces forward at the scan time and ends behind
the car. SENSORS holds other sensors (evenly spaced beams from the origin, no tilt or wobble)
mounted in the same place on the same car, for pre-training at their geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["BEAMS", "SENSORS", "Returns", "SensorConfig", "detect"]

BEAMS = 64
"""Lasers of the HDL-64E, the default sensor."""

Float = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SensorConfig:
    """A spinning LiDAR with two blocks of `lasers_per_block` lasers each, by default the HDL-64E
    as mounted on the KITTI car. Heights are above the sensor origin (m), which is
    `mount_height` above the road: KITTI quotes 1.73 m, but the ground returns of the real
    sample lie 1.78 m below the origin on average, and 1.78 m reproduces its near-range
    statistics. `ego_boxes` (x_min, x_max, y_min, y_max, z_min, z_max in the sensor frame) are
    the car's own body (boot, rear roof, bonnet) and a rig mount on the right, which hide parts
    of the lowest rings as on the KITTI car. A white target at normal incidence at
    `reference_range` is detected half the time (`detection_spread` is the width of that
    threshold in log power)."""

    lasers_per_block: int = 32
    upper_elevation_deg: tuple[float, float] = (2.1, -8.5)
    lower_elevation_deg: tuple[float, float] = (-9.0, -24.9)
    upper_emitter_height: float = 0.20
    lower_emitter_height: float = 0.12
    axis_tilt_deg: float = 0.23
    ring_wobble_deg: float = 0.75
    azimuth_steps: int = 2155
    rate_hz: float = 10.0
    mount_height: float = 1.78
    min_range: float = 0.9
    max_range: float = 120.0
    range_noise: float = 0.02
    random_drop: float = 0.01
    reference_range: float = 180.0
    detection_spread: float = 0.35
    ego_boxes: tuple[tuple[float, float, float, float, float, float], ...] = (
        (-2.75, -0.9, -0.95, 0.95, -1.73, -0.73),
        (-1.0, -0.2, -0.9, 0.9, -1.73, -0.38),
        (0.6, 1.8, -0.45, 0.45, -1.73, -0.6),
        (0.35, 0.6, -1.15, -0.9, -0.45, -0.22),
    )
    motion_distortion: bool = True

    def __post_init__(self) -> None:
        if self.lasers_per_block < 1:
            raise ValueError(f"need at least 1 laser per block, got {self.lasers_per_block}")
        if self.azimuth_steps < 16 or self.rate_hz <= 0:
            raise ValueError("azimuth_steps must be >= 16 and rate_hz positive")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError("need 0 <= min_range < max_range")

    @property
    def beams(self) -> int:
        """Lasers of both blocks."""
        return 2 * self.lasers_per_block

    @property
    def period(self) -> float:
        """Seconds per revolution."""
        return 1.0 / self.rate_hz

    def elevations(self) -> Float:
        """Nominal elevation of each laser in radians [beams], highest first."""
        upper = np.linspace(*self.upper_elevation_deg, self.lasers_per_block)
        lower = np.linspace(*self.lower_elevation_deg, self.lasers_per_block)
        return np.asarray(np.radians(np.concatenate([upper, lower])), dtype=np.float64)

    def beam_elevations(self) -> Float:
        """Actual elevation [beams, A] of each laser at each firing column, wobble included."""
        nominal = self.elevations()
        top, bottom = nominal[0], nominal[-1]
        wobble = math.radians(self.ring_wobble_deg) * ((top - nominal) / (top - bottom)) ** 1.5
        azimuth = self.column_azimuths()
        tilt = math.radians(self.axis_tilt_deg) * np.sin(azimuth)
        elevation: Float = nominal[:, None] - tilt[None, :]
        elevation -= wobble[:, None] * np.sin(2.0 * azimuth)[None, :]
        return elevation

    def emitter_heights(self) -> Float:
        """Height of each laser's emitter above the sensor origin [beams]."""
        heights = [self.upper_emitter_height, self.lower_emitter_height]
        return np.repeat(np.array(heights, dtype=np.float64), self.lasers_per_block)

    def column_azimuths(self) -> Float:
        """Azimuth atan2(y, x) of each firing column in the sensor frame [A], in firing order:
        from just below +pi (behind, turning left) down to just above -pi."""
        steps = self.azimuth_steps
        return math.pi - (np.arange(steps, dtype=np.float64) + 0.5) * (2.0 * math.pi / steps)

    def column_times(self) -> Float:
        """Firing time of each column relative to the scan time [A]: 0 when facing forward."""
        steps = self.azimuth_steps
        return ((np.arange(steps, dtype=np.float64) + 0.5) / steps - 0.5) * self.period

    def ego_blocked(self) -> npt.NDArray[np.bool_]:
        """Rays [beams, A] that would hit the car itself; drivers drop them, so do we."""
        elevation = self.beam_elevations()
        azimuth = self.column_azimuths()[None, :]
        direction = (
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        )
        shape = (self.beams, self.azimuth_steps)
        zero = np.zeros((self.beams, 1))
        origin = (zero, zero, self.emitter_heights()[:, None])
        blocked = np.zeros(shape, dtype=np.bool_)
        for box in self.ego_boxes:
            enter = np.zeros(shape)
            leave = np.full(shape, np.inf)
            with np.errstate(divide="ignore", invalid="ignore"):
                for axis, (start, step) in enumerate(zip(origin, direction, strict=True)):
                    t_low, t_high = (
                        (box[2 * axis] - start) / step,
                        (box[2 * axis + 1] - start) / step,
                    )
                    enter = np.maximum(enter, np.fmin(t_low, t_high))
                    leave = np.minimum(leave, np.fmax(t_low, t_high))
            blocked |= enter < leave
        return blocked


def _uniform(
    lasers: int,
    top_deg: float,
    bottom_deg: float,
    azimuth_steps: int,
    range_limits: tuple[float, float],
    range_noise: float,
    reference_range: float,
) -> SensorConfig:
    """`lasers` (even) beams evenly spaced from top_deg down to bottom_deg, all from the sensor
    origin, without tilt or wobble: two blocks of the same spacing."""
    half = lasers // 2
    step = (top_deg - bottom_deg) / (lasers - 1)
    return SensorConfig(
        lasers_per_block=half,
        upper_elevation_deg=(top_deg, top_deg - (half - 1) * step),
        lower_elevation_deg=(top_deg - half * step, bottom_deg),
        upper_emitter_height=0.0,
        lower_emitter_height=0.0,
        axis_tilt_deg=0.0,
        ring_wobble_deg=0.0,
        azimuth_steps=azimuth_steps,
        min_range=range_limits[0],
        max_range=range_limits[1],
        range_noise=range_noise,
        reference_range=reference_range,
    )


def _ouster(lasers: int, half_fov_deg: float, columns: int, long_range: bool) -> SensorConfig:
    """An Ouster OS1 (OS2 when long_range) with uniform beams in the middle of the rows of a
    +-half_fov_deg image, firing `columns` times per turn (its lidar_mode)."""
    top = half_fov_deg * (1.0 - 1.0 / lasers)
    if long_range:  # OS2: 0.8-240 m, white at normal incidence seen to about 280 m
        return _uniform(lasers, top, -top, columns, (0.8, 240.0), 0.03, 280.0)
    return _uniform(lasers, top, -top, columns, (0.5, 120.0), 0.03, 140.0)  # OS1


SENSORS: dict[str, SensorConfig] = {
    "kitti_hdl64": SensorConfig(),
    "hdl32": _uniform(32, 10.67, -30.67, 2170, (1.0, 100.0), 0.02, 120.0),
    "os1_32": _ouster(32, 22.5, 1024, long_range=False),
    "os1_64": _ouster(64, 22.5, 1024, long_range=False),
    "os1_128": _ouster(128, 22.5, 1024, long_range=False),
    "os1_128_2048": _ouster(128, 22.5, 2048, long_range=False),
    "os2_128": _ouster(128, 11.25, 2048, long_range=True),
}
"""`simulate --sensor` presets; each name is also a pcpnet_ros.range_image.PRESETS geometry, the
range image the sensor's scans are meant for. hdl32: Velodyne HDL-32E, +10.67 to -30.67 deg,
2170 firings per turn at 10 Hz, 1-100 m, 2 cm noise. os1_*: Ouster OS1, 45 deg, 0.5-120 m, 3 cm
noise; os2_128: OS2-128, 22.5 deg, 0.8-240 m. Detection thresholds follow the datasheets' ranges
(OS1: 10 % reflectance at about 45 m, 80 % at about 120 m)."""


@dataclass(frozen=True)
class Returns:
    """What the receiver makes of the rays that hit something: which give a point, the measured
    range (with noise) and the reflectance (0..1 in steps of 0.01, as KITTI stores it)."""

    keep: npt.NDArray[np.bool_]
    range: Float
    reflectance: npt.NDArray[np.float32]


def detect(
    config: SensorConfig,
    ranges: Float,
    reflectance: Float,
    cos_incidence: Float,
    rng: np.random.Generator,
) -> Returns:
    """Decide returns for hits at true `ranges` on surfaces of `reflectance` seen at
    `cos_incidence`: beyond max range or too weak (power ~ reflectance * sqrt(cos) / range^2,
    thresholded with a log-normal spread) there is no point, and `random_drop` of the rest are
    missed at random. Kept ranges get Gaussian noise of `range_noise` m."""
    count = len(ranges)
    cos = np.clip(cos_incidence, 1e-3, 1.0)
    log_power = np.log(reflectance * np.sqrt(cos)) - 2.0 * np.log(ranges / config.reference_range)
    strong = log_power + config.detection_spread * rng.standard_normal(count) > 0.0
    keep = strong & (ranges >= config.min_range) & (ranges <= config.max_range)
    keep &= rng.random(count) >= config.random_drop
    noisy = ranges + config.range_noise * rng.standard_normal(count)
    falloff = np.exp(-ranges / 90.0) * (0.55 + 0.45 * cos)
    measured = reflectance * falloff * (1.0 + 0.2 * rng.standard_normal(count))
    quantised = np.round(np.clip(measured, 0.0, 0.99) * 100.0) / 100.0
    return Returns(keep=keep, range=noisy, reflectance=quantised.astype(np.float32))
