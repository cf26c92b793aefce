"""Other road users: moving cars, cyclists and pedestrians, each on a straight lane line.

Agents are placed so that the ego car meets them: an oncoming car (or a cyclist, or a car in
another lane of the ego's direction) is beside the ego at a chosen time while the ego drives a
leg; cars crossing a junction do so a few seconds before or after the ego passes it, never in
the lane the ego turns into. Pedestrians walk along the sidewalks of the route. Each agent moves
with its own speed plus a slow speed wobble, and is labelled with SemanticKITTI's moving classes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pcpnet_ros import labels as semantic
from pcpnet_ros.sim.drive import Drive
from pcpnet_ros.sim.primitives import Kind, Primitives
from pcpnet_ros.sim.streets import Road

__all__ = ["Traffic", "TrafficConfig", "plan_traffic"]

Float = npt.NDArray[np.float64]

CAR, CYCLIST, PEDESTRIAN = 0, 1, 2
FIRST_INSTANCE = 30000
"""Instance ids of agents start here, above those of parked things."""


@dataclass(frozen=True)
class TrafficConfig:
    """Traffic density (agents per second of the ego's driving, or per metre of sidewalk) and
    speeds (m/s). Cars in the ego's direction pass it, or are passed, at least `passing_speed`
    faster or slower, so that none keeps pace beside it; crossing cars keep `junction_margin`
    seconds from the ego's passage of a junction."""

    oncoming_rate: float = 0.05
    same_direction_rate: float = 0.05
    crossing_cars: float = 1.0
    cyclist_rate: float = 0.03
    pedestrian_density: float = 0.03
    car_speed: tuple[float, float] = (5.0, 14.0)
    cyclist_speed: tuple[float, float] = (3.0, 7.0)
    walking_speed: tuple[float, float] = (0.8, 1.7)
    junction_margin: float = 3.0
    passing_speed: float = 3.0


@dataclass(frozen=True)
class Traffic:
    """N agents: kind, position at t = 0 [N, 2], unit direction [N, 2], speed and speed wobble
    (amplitude m, angular frequency rad/s, phase), size (length, width, height) [N, 3]."""

    kind: npt.NDArray[np.int8]
    anchor: Float
    direction: Float
    speed: Float
    wobble: Float
    size: Float

    def __len__(self) -> int:
        return len(self.kind)

    def state(self, time: float) -> tuple[Float, Float]:
        """Positions [N, 2] and velocities [N, 2] at `time`."""
        amplitude, frequency, phase = self.wobble.T
        travel = self.speed * time + amplitude * np.sin(frequency * time + phase)
        speed = self.speed + amplitude * frequency * np.cos(frequency * time + phase)
        return self.anchor + travel[:, None] * self.direction, speed[:, None] * self.direction

    def primitives(self, time: float, near: Float, radius: float) -> Primitives:
        """The agents within `radius` of `near` at `time` as primitives (cars: body and cabin
        boxes; cyclists: bicycle box and rider cylinder; pedestrians: a cylinder)."""
        position, velocity = self.state(time)
        (index,) = np.nonzero(np.hypot(*(position - near).T) < radius)
        kind, size = self.kind[index], self.size[index]
        position, velocity = position[index], velocity[index]
        yaw = np.arctan2(self.direction[index, 1], self.direction[index, 0])
        heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
        instance = (FIRST_INSTANCE + index).astype(np.uint16)
        car, cyclist, walker = kind == CAR, kind == CYCLIST, kind == PEDESTRIAN
        zeros = np.zeros(len(index))
        parts = [
            # car body, cabin (set back a little), bicycle, rider, pedestrian
            (
                Kind.BOX,
                car,
                position,
                yaw,
                size[:, :2] / 2,
                zeros + 0.2,
                size[:, 2] * 0.62,
                semantic.MOVING_CAR,
            ),
            (
                Kind.BOX,
                car,
                position - 0.08 * size[:, :1] * heading,
                yaw,
                np.stack([0.28 * size[:, 0], size[:, 1] / 2 - 0.08], axis=1),
                size[:, 2] * 0.62,
                size[:, 2],
                semantic.MOVING_CAR,
            ),
            (
                Kind.BOX,
                cyclist,
                position,
                yaw,
                size[:, :2] / 2,
                zeros + 0.3,
                zeros + 1.05,
                semantic.MOVING_BICYCLIST,
            ),
            (
                Kind.CYLINDER,
                cyclist,
                position,
                yaw,
                np.full((len(index), 2), 0.25),
                zeros + 1.0,
                size[:, 2],
                semantic.MOVING_BICYCLIST,
            ),
            (
                Kind.CYLINDER,
                walker,
                position,
                yaw,
                size[:, 1:2].repeat(2, axis=1) / 2,
                zeros,
                size[:, 2],
                semantic.MOVING_PERSON,
            ),
        ]
        shapes = []
        for shape, mask, center, angle, half, low, high, label in parts:
            count = int(mask.sum())
            shapes.append(
                Primitives(
                    kind=np.full(count, shape, dtype=np.int8),
                    center=center[mask],
                    yaw=angle[mask],
                    half=half[mask],
                    z_min=low[mask],
                    z_max=high[mask],
                    label=np.full(count, label, dtype=np.uint16),
                    instance=instance[mask],
                    opacity=np.ones(count, dtype=np.float32),
                    facade=np.full(count, -1, dtype=np.int32),
                    velocity=velocity[mask],
                )
            )
        return Primitives.concatenate(shapes)


def _road_point(road: Road, along: float, lateral: float) -> Float:
    """World point `along` the road's axis, `lateral` metres from its centre line towards +y (roads
    along x) or +x (roads along y)."""
    if road.axis == 0:
        return np.array([along, road.offset + lateral])
    return np.array([road.offset + lateral, along])


def _lane_point(road: Road, sign: int, along: float, right: float) -> Float:
    """World point `along` the road's axis, `right` metres to the right of direction `sign`."""
    return _road_point(road, along, -sign * right if road.axis == 0 else sign * right)


def _axis_vector(road: Road, sign: int) -> Float:
    vector = np.zeros(2)
    vector[road.axis] = sign
    return vector


class _Planner:
    """Collects agent rows (see Traffic) for one drive."""

    def __init__(
        self, drive: Drive, rng: np.random.Generator, config: TrafficConfig, duration: float
    ) -> None:
        self.drive, self.rng, self.config, self.duration = drive, rng, config, duration
        self.rows: list[tuple[float, ...]] = []

    def add(
        self,
        kind: int,
        position: Float,
        direction: Float,
        speed: float,
        when: float,
        size: tuple[float, float, float],
    ) -> None:
        """An agent that is at `position` at time `when`."""
        amplitude = float(self.rng.uniform(0.0, 0.08)) * speed
        frequency = float(self.rng.uniform(0.1, 0.4))
        phase = float(self.rng.uniform(0.0, 2 * math.pi))
        travel = speed * when + amplitude * math.sin(frequency * when + phase)
        anchor = position - travel * direction
        self.rows.append((kind, *anchor, *direction, speed, amplitude, frequency, phase, *size))

    def car_size(self) -> tuple[float, float, float]:
        """Length, width and height of a random car."""
        return (
            float(self.rng.uniform(4.0, 4.9)),
            float(self.rng.uniform(1.7, 1.9)),
            float(self.rng.uniform(1.4, 1.6)),
        )

    def ego_along(self, road: Road, when: float) -> float:
        """The ego's coordinate along `road`'s axis at time `when`."""
        pose = self.drive.poses(np.array([when]))[0]
        return float(pose[road.axis, 3])

    def meet(
        self,
        kind: int,
        road: Road,
        sign: int,
        right: float,
        speed: float,
        when: float,
        size: tuple[float, float, float],
    ) -> None:
        """An agent driving direction `sign` on `road`, `right` of its centre line, that is
        beside the ego at time `when`."""
        along = self.ego_along(road, when) + float(self.rng.uniform(-3.0, 3.0))
        self.add(
            kind, _lane_point(road, sign, along, right), _axis_vector(road, sign), speed, when, size
        )

    def passing_speed(self, when: float) -> float:
        """Speed of a car in the ego's direction that passes it, or that it passes, at `when`."""
        config = self.config
        ego = float(np.interp(when, self.drive.time, self.drive.speed))
        difference = config.passing_speed * float(self.rng.uniform(1.0, 1.5))
        can_pass = ego + difference <= config.car_speed[1] + config.passing_speed
        if can_pass and (ego - difference < config.car_speed[0] or self.rng.random() < 0.5):
            return ego + difference
        return ego - difference

    def legs(self) -> None:
        """Oncoming and passing cars, cyclists and pedestrians along each leg of the route."""
        config = self.config
        for leg in self.drive.route.legs:
            start = self.drive.time_at(leg.s_start)
            end = min(self.drive.time_at(leg.s_end), self.duration)
            if start >= self.duration:
                break
            span = end - start + 1.0
            road, sign = leg.road, leg.direction
            for _ in range(int(self.rng.poisson(config.oncoming_rate * span))):
                right = (int(self.rng.integers(road.lanes)) + 0.5) * road.lane_width
                speed = float(self.rng.uniform(*config.car_speed))
                when = float(self.rng.uniform(start, end))
                self.meet(CAR, road, -sign, right, speed, when, self.car_size())
            if road.lanes > 1:
                for _ in range(int(self.rng.poisson(config.same_direction_rate * span))):
                    right = (int(self.rng.integers(road.lanes - 1)) + 0.5) * road.lane_width
                    when = float(self.rng.uniform(start, end))
                    speed = self.passing_speed(when)
                    self.meet(CAR, road, sign, right, speed, when, self.car_size())
            if road.bike_lane > 0.0:
                for _ in range(int(self.rng.poisson(config.cyclist_rate * span))):
                    direction = sign if self.rng.random() < 0.5 else -sign
                    speed = float(self.rng.uniform(*config.cyclist_speed))
                    right = road.lanes * road.lane_width + road.bike_lane / 2
                    size = (1.7, 0.5, float(self.rng.uniform(1.65, 1.85)))
                    when = float(self.rng.uniform(start, end))
                    self.meet(CYCLIST, road, direction, right, speed, when, size)
            length = leg.s_end - leg.s_start + 100.0
            first = self.ego_along(road, start) - sign * 50.0
            for _ in range(int(self.rng.poisson(config.pedestrian_density * 2 * length))):
                side = 1 if self.rng.random() < 0.5 else -1
                lateral = road.half_width + road.sidewalk * float(self.rng.uniform(0.35, 0.85))
                along = first + sign * float(self.rng.uniform(0.0, length))
                direction = 1 if self.rng.random() < 0.5 else -1
                speed = float(self.rng.uniform(*config.walking_speed))
                width = float(self.rng.uniform(0.4, 0.55))
                size = (width, width, float(self.rng.uniform(1.55, 1.9)))
                when = float(self.rng.uniform(0.0, self.duration))
                self.add(
                    PEDESTRIAN,
                    _road_point(road, along, side * lateral),
                    _axis_vector(road, direction),
                    speed,
                    when,
                    size,
                )

    def junctions(self) -> None:
        """Cars crossing the junctions of the route before or after the ego passes them."""
        config = self.config
        turns = 0
        for junction in self.drive.route.junctions:
            passing = self.drive.time_at(junction.s)
            if passing >= self.duration + 5.0:
                break
            crossing = junction.crossing
            ego_sign = 0
            if junction.turn != 0:
                turns += 1
                ego_sign = self.drive.route.legs[turns].direction
            for _ in range(int(self.rng.poisson(config.crossing_cars))):
                sign = 1 if self.rng.random() < 0.5 else -1
                lane = int(self.rng.integers(crossing.lanes))
                if sign == ego_sign and lane == crossing.lanes - 1:
                    continue
                offset = float(self.rng.uniform(config.junction_margin, 15.0))
                when = passing + (offset if self.rng.random() < 0.5 else -offset)
                along = junction.center[crossing.axis]
                point = _lane_point(crossing, sign, along, (lane + 0.5) * crossing.lane_width)
                speed = float(self.rng.uniform(*config.car_speed))
                self.add(CAR, point, _axis_vector(crossing, sign), speed, when, self.car_size())


def plan_traffic(
    drive: Drive, rng: np.random.Generator, config: TrafficConfig, duration: float
) -> Traffic:
    """Agents for the first `duration` seconds of `drive`."""
    planner = _Planner(drive, rng, config, duration)
    planner.legs()
    planner.junctions()
    table = np.array(planner.rows, dtype=np.float64).reshape(-1, 12)
    return Traffic(
        kind=table[:, 0].astype(np.int8),
        anchor=table[:, 1:3].copy(),
        direction=table[:, 3:5].copy(),
        speed=table[:, 5].copy(),
        wobble=table[:, 6:9].copy(),
        size=table[:, 9:12].copy(),
    )
