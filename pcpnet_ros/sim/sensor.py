"""Velodyne HDL-64E beam model: ring geometry, firing times, self-occlusion, noise and dropouts.

The HDL-64E has two blocks of 32 lasers: the upper block fans from about +2 to -8.5 deg in
1/3 deg steps, the lower block from about -9 to -24.9 deg in about 1/2 deg steps (the defaults
are fitted to the real sample). The emitters sit a little above the sensor origin (about 0.20 m
for the upper block and 0.12 m for the lower one), so the elevation seen from the origin depends
on range: near points look higher. Each ring also wobbles with azimuth: the spin axis is tilted
by about 0.23 deg in the sensor frame (an error ~ sin(azimuth)) and the steeper lasers have an
error ~ sin(2 azimuth) of up to about 0.75 deg. Both were measured on the real sample by a
least-squares fit of elevation against 1 / range and the sine and cosine of the azimuth and of
twice the azimuth, ring by ring; together they spread a ring over 2-4 rows of the KITTI range
image as in real scans. The head spins clockwise seen from above at 10 Hz: the sweep starts
behind the car, passes the left side, faces forward at the scan time and ends behind the car.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["BEAMS", "Returns", "SensorConfig", "detect"]

BEAMS = 64
"""Lasers of the HDL-64E."""

Float = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SensorConfig:
    """HDL-64E as mounted on the KITTI car. Heights are above the sensor origin (m), which is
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
        if 2 * self.lasers_per_block != BEAMS:
            raise ValueError(f"the HDL-64E has {BEAMS} lasers, not {2 * self.lasers_per_block}")
        if self.azimuth_steps < 16 or self.rate_hz <= 0:
            raise ValueError("azimuth_steps must be >= 16 and rate_hz positive")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError("need 0 <= min_range < max_range")

    @property
    def period(self) -> float:
        """Seconds per revolution."""
        return 1.0 / self.rate_hz

    def elevations(self) -> Float:
        """Nominal elevation of each laser in radians [64], highest first."""
        upper = np.linspace(*self.upper_elevation_deg, self.lasers_per_block)
        lower = np.linspace(*self.lower_elevation_deg, self.lasers_per_block)
        return np.asarray(np.radians(np.concatenate([upper, lower])), dtype=np.float64)

    def beam_elevations(self) -> Float:
        """Actual elevation [64, A] of each laser at each firing column, wobble included."""
        nominal = self.elevations()
        top, bottom = nominal[0], nominal[-1]
        wobble = math.radians(self.ring_wobble_deg) * ((top - nominal) / (top - bottom)) ** 1.5
        azimuth = self.column_azimuths()
        tilt = math.radians(self.axis_tilt_deg) * np.sin(azimuth)
        elevation: Float = nominal[:, None] - tilt[None, :]
        elevation -= wobble[:, None] * np.sin(2.0 * azimuth)[None, :]
        return elevation

    def emitter_heights(self) -> Float:
        """Height of each laser's emitter above the sensor origin [64]."""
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
        """Rays [64, A] that would hit the car itself; drivers drop them, so do we."""
        elevation = self.beam_elevations()
        azimuth = self.column_azimuths()[None, :]
        direction = (
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        )
        zero = np.zeros((BEAMS, 1))
        origin = (zero, zero, self.emitter_heights()[:, None])
        blocked = np.zeros((BEAMS, self.azimuth_steps), dtype=np.bool_)
        for box in self.ego_boxes:
            enter = np.zeros((BEAMS, self.azimuth_steps))
            leave = np.full((BEAMS, self.azimuth_steps), np.inf)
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
