"""Procedural streets: a grid of roads of varied widths and the city blocks between them.

Roads run along x or along y. Across a road, from its centre line outwards on each side: the
travel lanes, an optional bike lane, a parking lane or else a plain shoulder, the kerb; then the
block begins with its sidewalk. A block is urban (perimeter buildings with window grids,
balconies and set-back top floors), suburban (houses set back behind fences or hedges in gardens
with trees) or a parking lot. Street furniture stands along the kerbs: lamp poles, traffic
signs, street trees; parked cars line the parking lanes. Everything is a labelled upright
primitive; the road surface itself is the plane z = 0, labelled by `RoadNetwork.ground_labels`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pcpnet_ros import labels as semantic
from pcpnet_ros.sim.primitives import Facades, PrimitiveBuilder, Primitives

__all__ = ["Road", "RoadNetwork", "SceneConfig", "World", "generate_network", "populate"]

Float = npt.NDArray[np.float64]

JUNCTION_CLEARANCE = 6.0
"""Metres beyond a crossing road's kerb without parking, so that junctions stay clear."""


@dataclass(frozen=True)
class SceneConfig:
    """Sizes and densities of the generated streets (lengths in m, probabilities per item)."""

    block_length: tuple[float, float] = (60.0, 140.0)
    lane_width: tuple[float, float] = (3.2, 3.7)
    main_road_probability: float = 0.35
    bike_lane_probability: float = 0.4
    bike_lane_width: float = 1.5
    parking_probability: float = 0.8
    parking_width: float = 2.2
    shoulder_width: tuple[float, float] = (0.8, 2.0)
    sidewalk_width: tuple[float, float] = (2.5, 4.5)
    kerb_height: tuple[float, float] = (0.10, 0.16)
    urban_probability: float = 0.6
    parking_lot_probability: float = 0.08
    storeys: tuple[int, int] = (3, 7)
    storey_height: tuple[float, float] = (2.8, 3.6)
    building_width: tuple[float, float] = (8.0, 28.0)
    building_gap_probability: float = 0.06
    parked_car_probability: float = 0.1
    driveway_car_probability: float = 0.5
    lot_car_probability: float = 0.6
    street_tree_probability: float = 0.8
    tree_spacing: tuple[float, float] = (6.0, 12.0)
    gap_tree_probability: float = 0.5
    garden_trees: int = 2
    fence_probability: float = 0.4
    hedge_probability: float = 0.35
    street_lamps: bool = True
    lamp_spacing: tuple[float, float] = (22.0, 35.0)
    sign_probability: float = 0.5
    pedestrian_density: float = 0.02
    backyard_tree_density: float = 0.004
    populate_radius: float = 140.0
    front_hedge_probability: float = 0.0

    def __post_init__(self) -> None:
        low, high = self.block_length
        if not 30.0 <= low <= high:
            raise ValueError(
                f"block_length must satisfy 30 <= low <= high, got {self.block_length}"
            )


@dataclass(frozen=True)
class Road:
    """One straight road of the grid: runs along x (axis 0, centre line at y = offset) or along y
    (axis 1, at x = offset). Widths are per side."""

    axis: int
    offset: float
    lanes: int
    lane_width: float
    bike_lane: float
    shoulder: float
    parking: float
    sidewalk: float
    kerb: float

    @property
    def half_width(self) -> float:
        """Centre line to kerb."""
        return self.lanes * self.lane_width + self.bike_lane + self.shoulder + self.parking


@dataclass(frozen=True)
class RoadNetwork:
    """The grid: `along_x` roads sorted by their y offset, `along_y` roads by their x offset."""

    along_x: tuple[Road, ...]
    along_y: tuple[Road, ...]

    def roads(self, axis: int) -> tuple[Road, ...]:
        """Roads running along `axis`."""
        return self.along_x if axis == 0 else self.along_y

    def offsets(self, axis: int) -> Float:
        """Centre-line offsets of the roads along `axis`."""
        return np.array([road.offset for road in self.roads(axis)])

    def _nearest(self, axis: int, across: Float) -> tuple[Float, Float, Float, Float, Float]:
        """For coordinates across roads along `axis`: signed offset from the nearest road's centre
        line, and that road's half width, parking width, lane width and lanes."""
        roads = self.roads(axis)
        offsets = self.offsets(axis)
        index = np.clip(np.searchsorted(offsets, across), 1, len(offsets) - 1)
        index = np.where(
            np.abs(across - offsets[index - 1]) < np.abs(across - offsets[index]), index - 1, index
        )

        def column(name: str) -> Float:
            return np.array([getattr(road, name) for road in roads], dtype=np.float64)[index]

        half = np.array([road.half_width for road in roads])[index]
        return (
            across - offsets[index],
            half,
            column("parking"),
            column("lane_width"),
            column("lanes"),
        )

    def ground_labels(self, xy: Float) -> tuple[npt.NDArray[np.uint16], npt.NDArray[np.bool_]]:
        """SemanticKITTI label of the road plane at points [N, 2] (road, parking lanes away from
        junctions, terrain off the roads) and whether a point lies on a painted lane marking."""
        dy, half_x, park_x, lane_x, lanes_x = self._nearest(0, xy[:, 1])
        dx, half_y, park_y, lane_y, lanes_y = self._nearest(1, xy[:, 0])
        on_x, on_y = np.abs(dy) < half_x, np.abs(dx) < half_y
        labels = np.full(len(xy), semantic.TERRAIN, dtype=np.uint16)
        labels[on_x | on_y] = semantic.ROAD
        clear_x = np.abs(dx) > half_y + JUNCTION_CLEARANCE
        clear_y = np.abs(dy) > half_x + JUNCTION_CLEARANCE
        labels[on_x & clear_x & (np.abs(dy) > half_x - park_x)] = semantic.PARKING
        labels[on_y & clear_y & (np.abs(dx) > half_y - park_y)] = semantic.PARKING
        marking = np.zeros(len(xy), dtype=np.bool_)
        for offset, along, lane, lanes, on, clear in (
            (dy, xy[:, 0], lane_x, lanes_x, on_x, ~on_y),
            (dx, xy[:, 1], lane_y, lanes_y, on_y, ~on_x),
        ):
            lateral = np.abs(offset) / lane
            boundary = np.abs(lateral - np.round(lateral)) * lane < 0.08
            dashed = (np.round(lateral) == 0) | (np.mod(along, 9.0) < 3.0)
            marking |= on & clear & boundary & (np.round(lateral) <= lanes) & dashed
        return labels, marking


def _road(rng: np.random.Generator, config: SceneConfig, axis: int, offset: float) -> Road:
    lanes = 2 if rng.random() < config.main_road_probability else 1
    parking = config.parking_width if rng.random() < config.parking_probability else 0.0
    return Road(
        axis=axis,
        offset=offset,
        lanes=lanes,
        lane_width=float(rng.uniform(*config.lane_width)),
        bike_lane=config.bike_lane_width if rng.random() < config.bike_lane_probability else 0.0,
        shoulder=0.0 if parking else float(rng.uniform(*config.shoulder_width)),
        parking=parking,
        sidewalk=float(rng.uniform(*config.sidewalk_width)),
        kerb=float(rng.uniform(*config.kerb_height)),
    )


def generate_network(rng: np.random.Generator, config: SceneConfig, extent: float) -> RoadNetwork:
    """A road grid covering at least [-extent, extent] in x and y, with a road along x at y = 0
    and one along y at x = 0 (the drive starts between them)."""
    grids = []
    for axis in (0, 1):
        lines = [0.0]
        while lines[-1] < extent + config.block_length[1]:
            lines.append(lines[-1] + float(rng.uniform(*config.block_length)))
        while lines[0] > -extent - config.block_length[1]:
            lines.insert(0, lines[0] - float(rng.uniform(*config.block_length)))
        grids.append(tuple(_road(rng, config, axis, offset) for offset in lines))
    return RoadNetwork(along_x=grids[0], along_y=grids[1])


@dataclass(frozen=True)
class World:
    """The static scene of one drive: primitives, their facade table and the road network."""

    network: RoadNetwork
    primitives: Primitives
    facades: Facades


class _Generator:
    """Fills blocks with primitives; keeps the running instance id and the facade rows."""

    def __init__(self, rng: np.random.Generator, config: SceneConfig) -> None:
        self.rng = rng
        self.config = config
        self.shapes = PrimitiveBuilder()
        self.facade_rows: list[tuple[float, ...]] = []
        self.instance = 0

    def next_instance(self) -> int:
        self.instance += 1
        return self.instance

    def uniform(self, low: float, high: float) -> float:
        return float(self.rng.uniform(low, high))

    def facade(self, storey: float) -> int:
        """A new window grid for a building with storeys of `storey` m; returns its row."""
        spacing = self.uniform(2.2, 4.5)
        self.facade_rows.append(
            (
                spacing,
                spacing * self.uniform(0.35, 0.7),
                storey,
                self.uniform(0.7, 1.0),
                self.uniform(1.2, min(1.8, storey - 1.1)),
                float(self.rng.random() < 0.5),
                self.uniform(0.4, 0.9),
                self.uniform(0.1, 0.5),
                self.uniform(0.0, spacing),
            )
        )
        return len(self.facade_rows) - 1

    def facades(self) -> Facades:
        table = np.array(self.facade_rows, dtype=np.float64).reshape(-1, 9)
        return Facades(
            spacing=table[:, 0].copy(),
            width=table[:, 1].copy(),
            floor_height=table[:, 2].copy(),
            sill=table[:, 3].copy(),
            height=table[:, 4].copy(),
            shop=table[:, 5] > 0.5,
            glass_drop=table[:, 6].copy(),
            recess=table[:, 7].copy(),
            phase=table[:, 8].copy(),
        )

    # -- things --------------------------------------------------------------------------------

    def car(self, center: tuple[float, float], yaw: float) -> None:
        length, width = self.uniform(4.0, 4.9), self.uniform(1.7, 1.9)
        body_top, roof = self.uniform(0.85, 1.05), self.uniform(1.4, 1.55)
        instance = self.next_instance()
        self.shapes.box(
            center, yaw, (length / 2, width / 2), (0.2, body_top), semantic.CAR, instance=instance
        )
        back = -0.08 * length
        cabin = (center[0] + back * math.cos(yaw), center[1] + back * math.sin(yaw))
        self.shapes.box(
            cabin,
            yaw,
            (0.28 * length, width / 2 - 0.08),
            (body_top, roof),
            semantic.CAR,
            instance=instance,
        )

    def tree(self, center: tuple[float, float], small: bool = False) -> None:
        scale = 0.6 if small else 1.0
        trunk_top = self.uniform(1.8, 3.2) * scale
        radius = self.uniform(1.5, 3.2) * scale
        height = self.uniform(1.2, 1.8) * radius
        self.shapes.cylinder(
            center, self.uniform(0.12, 0.28) * scale, (0.0, trunk_top + 0.5), semantic.TRUNK
        )
        self.shapes.ellipsoid(
            center,
            radius,
            (trunk_top, trunk_top + 2 * height),
            semantic.VEGETATION,
            opacity=self.uniform(0.7, 0.92),
        )

    def lamp(self, center: tuple[float, float], toward: float) -> None:
        height = self.uniform(5.0, 9.0)
        self.shapes.cylinder(center, self.uniform(0.07, 0.12), (0.0, height), semantic.POLE)
        arm = (center[0] + 0.8 * math.cos(toward), center[1] + 0.8 * math.sin(toward))
        self.shapes.box(arm, toward, (0.8, 0.06), (height - 0.25, height - 0.1), semantic.POLE)

    def sign(self, center: tuple[float, float], facing: float) -> None:
        top = self.uniform(2.3, 3.0)
        self.shapes.cylinder(center, 0.035, (0.0, top - 0.1), semantic.POLE)
        plate = self.uniform(0.3, 0.45)
        self.shapes.box(
            center, facing, (0.02, plate), (top - 2 * plate, top), semantic.TRAFFIC_SIGN
        )

    def person(self, center: tuple[float, float]) -> None:
        self.shapes.cylinder(
            center,
            self.uniform(0.2, 0.28),
            (0.0, self.uniform(1.55, 1.9)),
            semantic.PERSON,
            instance=self.next_instance(),
        )

    def bicycle(self, center: tuple[float, float], yaw: float) -> None:
        self.shapes.box(
            center, yaw, (0.85, 0.25), (0.3, 1.05), semantic.BICYCLE, instance=self.next_instance()
        )

    # -- block contents --------------------------------------------------------------------------

    def building(self, center: tuple[float, float], yaw: float, half: tuple[float, float]) -> None:
        """A building whose front faces along yaw + pi/2 at distance half[1] from its centre."""
        storey = self.uniform(*self.config.storey_height)
        storeys = int(self.rng.integers(self.config.storeys[0], self.config.storeys[1] + 1))
        height = storey * storeys + self.uniform(0.3, 1.5)
        facade = self.facade(storey)
        self.shapes.box(center, yaw, half, (0.0, height), semantic.BUILDING, facade=facade)
        normal = (math.cos(yaw + math.pi / 2), math.sin(yaw + math.pi / 2))
        if storeys >= 4 and self.rng.random() < 0.3:
            setback = self.uniform(1.5, 3.0)
            top = (center[0] - normal[0] * setback / 2, center[1] - normal[1] * setback / 2)
            self.shapes.box(
                top,
                yaw,
                (half[0], half[1] - setback / 2),
                (height, height + storey * 1.5),
                semantic.BUILDING,
                facade=facade,
            )
        if storeys >= 3 and self.rng.random() < 0.3:
            spacing = self.facade_rows[facade][0] * 2
            count = max(1, int(2 * half[0] / spacing))
            depth = self.uniform(0.8, 1.4)
            for index in range(count):
                along = -half[0] + (index + 0.5) * (2 * half[0] / count)
                x = center[0] + along * math.cos(yaw) + normal[0] * (half[1] + depth / 2)
                y = center[1] + along * math.sin(yaw) + normal[1] * (half[1] + depth / 2)
                for floor in range(1, storeys):
                    z = floor * storey
                    self.shapes.box((x, y), yaw, (0.9, depth / 2), (z, z + 1.0), semantic.BUILDING)

    @staticmethod
    def edge(start: Float, end: Float) -> tuple[float, float]:
        """Length and yaw of a block edge from `start` to `end` (kerb side on the right of the
        direction of travel, block interior on the left)."""
        delta = end - start
        return float(np.hypot(*delta)), math.atan2(delta[1], delta[0])

    @staticmethod
    def point(start: Float, yaw: float, along: float, inward: float) -> tuple[float, float]:
        """The point `along` an edge from `start` with direction `yaw`, `inward` to its left."""
        return (
            float(start[0] + along * math.cos(yaw) - inward * math.sin(yaw)),
            float(start[1] + along * math.sin(yaw) + inward * math.cos(yaw)),
        )

    def urban_edge(self, start: Float, end: Float, depth_limit: float) -> None:
        length, yaw = self.edge(start, end)
        along = 0.0
        while along < length - 4.0:
            width = min(self.uniform(*self.config.building_width), length - along)
            if self.rng.random() < self.config.building_gap_probability:
                gap = min(self.uniform(3.0, 8.0), width)
                if self.rng.random() < self.config.gap_tree_probability:
                    self.tree(
                        self.point(start, yaw, along + gap / 2, self.uniform(2.0, 5.0)), small=True
                    )
                along += gap
                continue
            depth = min(self.uniform(10.0, 18.0), depth_limit)
            setback = self.uniform(0.0, 2.5) if self.rng.random() < 0.3 else 0.0
            hedged = self.config.front_hedge_probability > 0.0  # no draw by default
            if hedged and self.rng.random() < self.config.front_hedge_probability:
                setback = self.front_hedge(start, yaw, along, width, depth_limit - depth)
            center = self.point(start, yaw, along + width / 2, setback + depth / 2)
            self.building(center, yaw + math.pi, (width / 2, depth / 2))
            along += width

    def front_hedge(
        self, start: Float, yaw: float, along: float, width: float, room: float
    ) -> float:
        """A hedge (or row of bushes) along the front of a building `width` long from `along`,
        between the sidewalk and the facade; returns the building's setback behind it."""
        thickness = self.uniform(0.6, 1.6)
        inward = self.uniform(0.0, 0.8)
        self.shapes.box(
            self.point(start, yaw, along + width / 2, inward + thickness / 2),
            yaw,
            (width / 2 - self.uniform(0.0, 1.0), thickness / 2),
            (0.0, self.uniform(1.0, 2.8)),
            semantic.VEGETATION,
            opacity=self.uniform(0.85, 0.97),
        )
        return min(inward + thickness + self.uniform(1.0, 4.0), max(room, 0.0))

    def suburban_edge(self, start: Float, end: Float, depth_limit: float) -> None:
        length, yaw = self.edge(start, end)
        boundary = self.rng.random()
        along = 0.0
        while along < length - 6.0:
            plot = min(self.uniform(14.0, 24.0), length - along)
            drive = self.uniform(3.0, 4.0)
            if boundary < self.config.fence_probability:
                self.shapes.box(
                    self.point(start, yaw, along + (plot - drive) / 2, 0.3),
                    yaw,
                    ((plot - drive) / 2, 0.05),
                    (0.0, self.uniform(1.0, 1.8)),
                    semantic.FENCE,
                )
            elif boundary < self.config.fence_probability + self.config.hedge_probability:
                self.shapes.box(
                    self.point(start, yaw, along + (plot - drive) / 2, 0.6),
                    yaw,
                    ((plot - drive) / 2, 0.45),
                    (0.0, self.uniform(1.0, 2.0)),
                    semantic.VEGETATION,
                    opacity=0.85,
                )
            yard = self.uniform(4.0, 9.0)
            width = plot - drive - self.uniform(2.0, 5.0)
            depth = min(self.uniform(8.0, 12.0), depth_limit - yard)
            if width > 6.0 and depth > 5.0:
                center = self.point(start, yaw, along + width / 2 + 1.0, yard + depth / 2)
                storey = self.uniform(2.7, 3.1)
                walls = storey * int(self.rng.integers(1, 3)) + 0.3
                facade = self.facade(storey)
                self.shapes.box(
                    center,
                    yaw + math.pi,
                    (width / 2, depth / 2),
                    (0.0, walls),
                    semantic.BUILDING,
                    facade=facade,
                )
                self.shapes.box(
                    center,
                    yaw + math.pi,
                    (width / 2, depth / 4),
                    (walls, walls + self.uniform(1.5, 3.0)),
                    semantic.BUILDING,
                )
            if self.rng.random() < self.config.driveway_car_probability:
                self.car(
                    self.point(start, yaw, along + plot - drive / 2, self.uniform(3.0, 6.0)),
                    yaw + math.pi / 2,
                )
            for _ in range(int(self.rng.integers(0, self.config.garden_trees + 1))):
                self.tree(
                    self.point(
                        start, yaw, along + self.uniform(1.0, plot - 1.0), self.uniform(1.5, yard)
                    )
                )
            along += plot

    def parking_lot(self, low: Float, high: Float) -> None:
        center = (float(low[0] + high[0]) / 2, float(low[1] + high[1]) / 2)
        half = (float(high[0] - low[0]) / 2, float(high[1] - low[1]) / 2)
        self.shapes.box(center, 0.0, half, (-0.3, 0.03), semantic.PARKING)
        for x in np.arange(low[0] + 3.0, high[0] - 3.0, 2.6):
            for y in np.arange(low[1] + 4.0, high[1] - 4.0, 14.0):
                for row in (0.0, 5.5):
                    if self.rng.random() < self.config.lot_car_probability:
                        self.car(
                            (float(x), float(y + row)), math.pi / 2 + self.uniform(-0.05, 0.05)
                        )

    def kerbside(self, road: Road, start: Float, end: Float) -> None:
        """Parked cars on `road`'s parking lane and furniture on the sidewalk along one block
        edge from `start` to `end` (kerb line, block on the left)."""
        length, yaw = self.edge(start, end)
        sidewalk = road.sidewalk
        clear = JUNCTION_CLEARANCE
        if road.parking > 0.0:
            along = clear + self.uniform(0.0, 3.0)
            while along < length - clear - 4.5:
                slot = self.uniform(5.5, 7.0)
                if self.rng.random() < self.config.parked_car_probability:
                    self.car(
                        self.point(
                            start,
                            yaw,
                            along + slot / 2,
                            -road.parking / 2 + self.uniform(-0.15, 0.1),
                        ),
                        yaw + math.pi * float(self.rng.integers(0, 2)) + self.uniform(-0.04, 0.04),
                    )
                along += slot
        if self.config.street_lamps:
            along = self.uniform(2.0, 10.0)
            while along < length - 2.0:
                self.lamp(self.point(start, yaw, along, 0.5), yaw - math.pi / 2)
                along += self.uniform(*self.config.lamp_spacing)
        if self.rng.random() < self.config.street_tree_probability:
            along = self.uniform(4.0, 8.0)
            while along < length - 4.0:
                self.tree(self.point(start, yaw, along, min(1.2, sidewalk / 2)))
                along += self.uniform(*self.config.tree_spacing)
        for corner in (2.0, length - 2.0):
            if self.rng.random() < self.config.sign_probability:
                self.sign(self.point(start, yaw, corner, 0.4), yaw + self.uniform(-0.3, 0.3))
        # people keep 0.5 m from the kerb and 0.3 m from the wall; on a sidewalk narrower than
        # 0.8 m (the lower end of `vary`) they walk down its middle
        near, far = (0.5, sidewalk - 0.3) if sidewalk >= 0.8 else (sidewalk / 2, sidewalk / 2)
        for _ in range(int(self.rng.poisson(self.config.pedestrian_density * length))):
            spot = self.point(start, yaw, self.uniform(0.0, length), self.uniform(near, far))
            if self.rng.random() < 0.8:
                self.person(spot)
            else:
                self.bicycle(spot, yaw)

    def block(self, network: RoadNetwork, i: int, j: int) -> None:
        """Block between along_y roads i, i + 1 and along_x roads j, j + 1."""
        west, east = network.along_y[i], network.along_y[i + 1]
        south, north = network.along_x[j], network.along_x[j + 1]
        x0, x1 = west.offset + west.half_width, east.offset - east.half_width
        y0, y1 = south.offset + south.half_width, north.offset - north.half_width
        corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        # Edges run counter-clockwise, so the block is on their left and the kerb on their right.
        edges = (
            (south, corners[0], corners[1]),
            (east, corners[1], corners[2]),
            (north, corners[2], corners[3]),
            (west, corners[3], corners[0]),
        )
        for road, start, end in edges:
            length, yaw = self.edge(start, end)
            width = road.sidewalk
            self.shapes.box(
                self.point(start, yaw, length / 2, width / 2),
                yaw,
                (length / 2, width / 2),
                (-0.3, road.kerb),
                semantic.SIDEWALK,
            )
        inner_low = np.array([x0 + west.sidewalk, y0 + south.sidewalk])
        inner_high = np.array([x1 - east.sidewalk, y1 - north.sidewalk])
        center = (inner_low + inner_high) / 2
        half = (inner_high - inner_low) / 2
        kind = self.rng.random()
        if kind < self.config.parking_lot_probability:
            self.parking_lot(inner_low, inner_high)
        else:
            self.shapes.box(
                (float(center[0]), float(center[1])),
                0.0,
                (float(half[0]), float(half[1])),
                (-0.3, self.uniform(0.12, 0.25)),
                semantic.TERRAIN,
            )
            urban = kind < self.config.parking_lot_probability + self.config.urban_probability
            area = float(4 * half[0] * half[1])
            for _ in range(int(self.rng.poisson(area * self.config.backyard_tree_density))):
                spot = inner_low + self.rng.random(2) * (inner_high - inner_low)
                self.tree((float(spot[0]), float(spot[1])))
            inner = np.array(
                [
                    inner_low,
                    [inner_high[0], inner_low[1]],
                    inner_high,
                    [inner_low[0], inner_high[1]],
                ]
            )
            depth_limit = float(min(half)) - 1.0
            for index in range(4):
                start, end = inner[index], inner[(index + 1) % 4]
                if urban:
                    self.urban_edge(start, end, depth_limit)
                else:
                    self.suburban_edge(start, end, depth_limit)
        for road, start, end in edges:
            self.kerbside(road, start, end)


def populate(
    network: RoadNetwork, route: Float, rng: np.random.Generator, config: SceneConfig
) -> World:
    """Generate the blocks within `config.populate_radius` of any of the `route` points [N, 2]."""
    generator = _Generator(rng, config)
    xs, ys = network.offsets(1), network.offsets(0)
    radius = config.populate_radius
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            dx = np.maximum(0.0, np.maximum(xs[i] - route[:, 0], route[:, 0] - xs[i + 1]))
            dy = np.maximum(0.0, np.maximum(ys[j] - route[:, 1], route[:, 1] - ys[j + 1]))
            if np.min(dx * dx + dy * dy) < radius * radius:
                generator.block(network, i, j)
    return World(network=network, primitives=generator.shapes.build(), facades=generator.facades())
