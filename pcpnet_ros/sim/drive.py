"""The ego car: a route through the road grid and a speed profile like a human driver's.

The route follows the outermost travel lane (right-hand traffic) and goes straight, left or right
at each junction (turns are smooth curves from lane to lane). Along it the car keeps a cruise
speed per road (up to 15 m/s), slows for curves to a lateral acceleration limit, brakes to stop
lines at some junctions, waits there and accelerates away again; acceleration is jerk-limited.
The LiDAR pose follows from it: position on the lane, yaw along the path, pitch from
acceleration (squat and dive), roll from lateral acceleration, plus a small mount tilt and road
unevenness. Road level is z = 0 and the sensor is `mount_height` above it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pcpnet_ros.sim.streets import Road, RoadNetwork

__all__ = ["Drive", "DriveConfig", "Junction", "Leg", "Route", "plan_drive"]

Float = npt.NDArray[np.float64]


@dataclass(frozen=True)
class DriveConfig:
    """Driver behaviour (speeds m/s, accelerations m/s^2, jerk m/s^3, times s, angles rad).
    `cross_fall` is the largest sideways slope of a lane (rad): the world is flat, so a lane's
    camber is modelled as a roll of the car, constant along a leg, which tilts the road seen from
    the sensor as on real cambered streets."""

    cruise_speed: tuple[float, float] = (7.0, 15.0)
    acceleration: tuple[float, float] = (1.2, 2.5)
    braking: float = 2.2
    max_braking: float = 4.0
    jerk: float = 4.0
    lateral_acceleration: float = 2.0
    turn_probability: float = 0.45
    stop_probability: float = 0.3
    stop_duration: tuple[float, float] = (1.0, 6.0)
    standing_start_probability: float = 0.25
    mount_tilt: float = math.radians(0.25)
    cross_fall: float = 0.03
    pitch_per_acceleration: float = 0.003
    roll_per_lateral_acceleration: float = 0.004
    timestep: float = 0.02

    def __post_init__(self) -> None:
        low, high = self.cruise_speed
        if not 0.0 < low <= high <= 15.0:
            raise ValueError(
                f"cruise_speed must satisfy 0 < low <= high <= 15, got {self.cruise_speed}"
            )


@dataclass(frozen=True)
class Leg:
    """A stretch of the route on one road: direction (+1 along the road's axis, -1 against), the
    lateral offset of the ego lane from the centre line (negative: right of the direction) and the
    arc-length interval on the route."""

    road: Road
    direction: int
    lane_offset: float
    s_start: float
    s_end: float


@dataclass(frozen=True)
class Junction:
    """A junction on the route: centre, route arc length nearest to it, the crossing road, the
    turn taken there (-1 right, 0 straight, +1 left) and where the car would stop."""

    center: tuple[float, float]
    s: float
    crossing: Road
    turn: int
    stop_s: float


@dataclass(frozen=True)
class Route:
    """Dense polyline of the route: points [P, 2], arc length, unwrapped heading and curvature."""

    points: Float
    s: Float
    heading: Float
    curvature: Float
    legs: tuple[Leg, ...]
    junctions: tuple[Junction, ...]


def _unit(direction: int) -> Float:
    """Unit vector of compass direction 0 (+x), 1 (+y), 2 (-x), 3 (-y)."""
    angle = direction * math.pi / 2
    return np.array([round(math.cos(angle)), round(math.sin(angle))], dtype=np.float64)


def _right(vector: Float) -> Float:
    return np.array([vector[1], -vector[0]])


def _lane_offset(road: Road) -> float:
    """Offset of the outermost travel lane's centre, to the right of the direction of travel."""
    return (road.lanes - 0.5) * road.lane_width


def _straight(start: Float, end: Float) -> Float:
    count = max(2, math.ceil(float(np.hypot(*(end - start)))) + 1)
    return start + np.linspace(0.0, 1.0, count)[:, None] * (end - start)


def _bezier(start: Float, control: Float, end: Float) -> Float:
    t = np.linspace(0.0, 1.0, 60)[:, None]
    return (1 - t) ** 2 * start + 2 * (1 - t) * t * control + t**2 * end


def _plan_route(
    network: RoadNetwork, rng: np.random.Generator, config: DriveConfig, length: float
) -> Route:
    """Drive from just past the junction at the origin along +x until the route is `length` long."""
    direction = 0
    road = network.along_x[int(np.argmin(np.abs(network.offsets(0))))]
    offset = _lane_offset(road)
    position = np.array([road.half_width + float(rng.uniform(8.0, 25.0)), road.offset - offset])
    pieces: list[Float] = [position[None, :]]
    total = 0.0
    leg_start = 0.0
    legs: list[Leg] = []
    junctions: list[tuple[Float, float, Road, int, float]] = []
    while total < length:
        axis = direction % 2
        heading = _unit(direction)
        sign = 1.0 if direction < 2 else -1.0
        crossings = network.roads(1 - axis)
        along = position[axis] * sign
        ahead = [c for c in crossings if c.offset * sign > along + c.half_width]
        if not ahead:
            raise RuntimeError("the route left the generated road grid")
        crossing = min(ahead, key=lambda c: c.offset * sign)
        center = position.copy()
        center[axis] = crossing.offset
        center[1 - axis] = road.offset
        turn = 0
        if rng.random() < config.turn_probability:
            turn = 1 if rng.random() < 0.5 else -1
        stop_point = position.copy()
        stop_point[axis] = crossing.offset - sign * (crossing.half_width + 3.0)
        if turn == 0:
            end = position.copy()
            end[axis] = crossing.offset + sign * (crossing.half_width + 1.0)
            segment = _straight(position, end)
        else:
            new_direction = (direction + turn) % 4
            new_heading = _unit(new_direction)
            new_offset = _lane_offset(crossing)
            lane_in = position
            lane_out = center + _right(new_heading) * new_offset
            solve = np.linalg.solve(np.column_stack([heading, -new_heading]), lane_out - lane_in)
            corner = lane_in + solve[0] * heading
            radius = float(rng.uniform(7.0, 10.0) if turn < 0 else rng.uniform(10.0, 14.0))
            entry, leave = corner - radius * heading, corner + radius * new_heading
            segment = np.concatenate(
                [_straight(position, entry), _bezier(entry, corner, leave)[1:]]
            )
        steps = np.hypot(*np.diff(segment, axis=0).T)
        s_values = total + np.concatenate([[0.0], np.cumsum(steps)])
        nearest = int(np.argmin(np.hypot(*(segment - center).T)))
        stop_index = int(np.argmin(np.hypot(*(segment - stop_point).T)))
        junctions.append(
            (center, float(s_values[nearest]), crossing, turn, float(s_values[stop_index]))
        )
        pieces.append(segment[1:])
        total = float(s_values[-1])
        position = segment[-1]
        if turn != 0:
            legs.append(
                Leg(road, 1 if direction < 2 else -1, -offset, leg_start, float(s_values[nearest]))
            )
            leg_start = float(s_values[nearest])
            direction, road, offset = (direction + turn) % 4, crossing, _lane_offset(crossing)
    legs.append(Leg(road, 1 if direction < 2 else -1, -offset, leg_start, total))
    points = np.concatenate(pieces)
    steps = np.hypot(*np.diff(points, axis=0).T)
    keep = np.concatenate([[True], steps > 1e-6])
    points = points[keep]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
    delta = np.diff(points, axis=0)
    heading = np.unwrap(np.arctan2(delta[:, 1], delta[:, 0]))
    heading = np.concatenate([heading, heading[-1:]])
    curvature = np.gradient(heading, s)
    curvature = np.convolve(curvature, np.ones(5) / 5, mode="same")
    return Route(
        points=points,
        s=s,
        heading=heading,
        curvature=curvature,
        legs=tuple(legs),
        junctions=tuple(
            Junction((float(c[0]), float(c[1])), sj, r, t, st) for c, sj, r, t, st in junctions
        ),
    )


@dataclass(frozen=True)
class Drive:
    """The ego drive: its route, the time series (t, s, acceleration) of its speed profile, the
    mount tilt, the unevenness of the road (sinusoids in arc length) and the lane camber [2, K]
    (arc length, roll) interpolated along the route."""

    route: Route
    time: Float
    s: Float
    speed: Float
    acceleration: Float
    mount_height: float
    mount_pitch: float
    mount_roll: float
    config: DriveConfig
    bumps: Float
    camber: Float

    def arc_length(self, times: Float) -> Float:
        """Route arc length at `times`."""
        return np.interp(times, self.time, self.s)

    def time_at(self, s: float) -> float:
        """First time the car reaches arc length `s`."""
        index = min(int(np.searchsorted(self.s, s)), len(self.s) - 1)
        return float(self.time[index])

    def poses(self, times: Float) -> Float:
        """LiDAR poses [N, 4, 4] in the world at `times`: R = Rz(yaw) Ry(pitch) Rx(roll)."""
        s = self.arc_length(times)
        x = np.interp(s, self.route.s, self.route.points[:, 0])
        y = np.interp(s, self.route.s, self.route.points[:, 1])
        yaw = np.interp(s, self.route.s, self.route.heading)
        curvature = np.interp(s, self.route.s, self.route.curvature)
        speed = np.interp(times, self.time, self.speed)
        acceleration = np.interp(times, self.time, self.acceleration)
        amplitude, wavelength, phase = self.bumps
        rough = amplitude[:, None] * np.sin(
            2 * math.pi * s[None, :] / wavelength[:, None] + phase[:, None]
        )
        pitch = (
            self.mount_pitch
            - self.config.pitch_per_acceleration * acceleration
            + rough[0]
            + rough[1]
        )
        roll = (
            self.mount_roll
            + self.config.roll_per_lateral_acceleration * speed**2 * curvature
            + rough[2]
        )
        roll = roll + np.interp(s, self.camber[0], self.camber[1])
        z = self.mount_height + 20.0 * rough[3]
        cy, sy, cp, sp, cr, sr = (
            np.cos(yaw),
            np.sin(yaw),
            np.cos(pitch),
            np.sin(pitch),
            np.cos(roll),
            np.sin(roll),
        )
        poses = np.zeros((len(times), 4, 4))
        poses[:, 0, 0], poses[:, 0, 1], poses[:, 0, 2] = (
            cy * cp,
            cy * sp * sr - sy * cr,
            cy * sp * cr + sy * sr,
        )
        poses[:, 1, 0], poses[:, 1, 1], poses[:, 1, 2] = (
            sy * cp,
            sy * sp * sr + cy * cr,
            sy * sp * cr - cy * sr,
        )
        poses[:, 2, 0], poses[:, 2, 1], poses[:, 2, 2] = -sp, cp * sr, cp * cr
        poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3] = x, y, z
        poses[:, 3, 3] = 1.0
        return poses


def _speed_limits(
    route: Route, rng: np.random.Generator, config: DriveConfig
) -> tuple[Float, Float]:
    """Allowed speed on a 0.5 m grid of arc length: cruise speed per leg, curve limit, and the
    braking envelope in front of each limit."""
    grid = np.arange(0.0, route.s[-1], 0.5)
    limit = np.full(len(grid), config.cruise_speed[1])
    for leg in route.legs:
        inside = (grid >= leg.s_start) & (grid <= leg.s_end)
        limit[inside] = rng.uniform(*config.cruise_speed)
    curvature = np.abs(np.interp(grid, route.s, route.curvature))
    limit = np.minimum(limit, np.sqrt(config.lateral_acceleration / np.maximum(curvature, 1e-4)))
    for index in range(len(grid) - 2, -1, -1):
        limit[index] = min(
            limit[index], math.sqrt(limit[index + 1] ** 2 + 2 * config.braking * 0.5)
        )
    return grid, limit


def plan_drive(
    network: RoadNetwork,
    rng: np.random.Generator,
    config: DriveConfig,
    duration: float,
    mount_height: float,
) -> Drive:
    """Plan a drive of `duration` seconds on `network`."""
    route = _plan_route(network, rng, config, length=config.cruise_speed[1] * duration + 100.0)
    grid, limit = _speed_limits(route, rng, config)
    stops = [
        (j.stop_s, float(rng.uniform(*config.stop_duration)))
        for j in route.junctions
        if rng.random() < config.stop_probability
    ]
    max_acceleration = float(rng.uniform(*config.acceleration))
    dt = config.timestep
    count = math.ceil(duration / dt) + 2
    time = np.arange(count, dtype=np.float64) * dt
    s_series, v_series, a_series = np.zeros(count), np.zeros(count), np.zeros(count)
    standing = rng.random() < config.standing_start_probability
    wait = float(rng.uniform(0.5, 3.0)) if standing else 0.0
    s = 0.0
    v = 0.0 if standing else float(np.interp(0.0, grid, limit)) * float(rng.uniform(0.5, 1.0))
    a = 0.0
    for step in range(count):
        s_series[step], v_series[step], a_series[step] = s, v, a
        while stops and stops[0][0] < s - 1.0:
            stops.pop(0)
        if wait > 0.0:
            wait -= dt
            a, v = 0.0, 0.0
            continue
        allowed = float(np.interp(s + 0.5 * v, grid, limit))
        if stops:
            allowed = min(
                allowed, math.sqrt(max(0.0, 2 * config.braking * (stops[0][0] - s - 0.3)))
            )
        target = min(max(1.5 * (allowed - v), -config.max_braking), max_acceleration)
        a += min(max(target - a, -config.jerk * dt), config.jerk * dt)
        v = max(0.0, v + a * dt)
        s += v * dt
        if stops and v < 0.3 and stops[0][0] - s < 1.0:
            wait = stops.pop(0)[1]
    bumps = np.stack(
        [
            rng.uniform(0.0004, 0.0015, 4),
            rng.uniform(4.0, 30.0, 4),
            rng.uniform(0.0, 2 * math.pi, 4),
        ]
    )
    bumps[0, 3] *= 0.5
    camber_s = np.array([[leg.s_start + 5.0, leg.s_end - 5.0] for leg in route.legs]).ravel()
    camber_roll = np.repeat(rng.uniform(-config.cross_fall, config.cross_fall, len(route.legs)), 2)
    return Drive(
        route=route,
        time=time,
        s=s_series,
        speed=v_series,
        acceleration=a_series,
        mount_height=mount_height,
        mount_pitch=float(rng.normal(0.0, config.mount_tilt)),
        mount_roll=float(rng.normal(0.0, config.mount_tilt)),
        config=config,
        bumps=bumps,
        camber=np.stack([camber_s, camber_roll]),
    )
