"""Scene knobs, named presets and per-drive variety: what kind of street a simulated drive is in.

`Scene` holds the few user-facing knobs (parked cars, street and sidewalk width, vegetation,
clutter, traffic, urban share, hedged front gardens) and maps them onto `SceneConfig` and
`TrafficConfig`; its defaults map exactly onto their defaults (the `sample` preset, matched to
the real KITTI sample), so drives without scene options are unchanged. `SceneChoice` is what a
command line or a source spec asks for: a preset or `vary` (each drive's knobs drawn from its
seed and sequence) plus knobs given one by one, which override either.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pcpnet_ros.sim.streets import SceneConfig
from pcpnet_ros.sim.traffic import TrafficConfig

__all__ = ["KNOBS", "SCENES", "VARY_RANGES", "Knob", "Scene", "SceneChoice", "varied"]

LANE_SPREAD = 0.25
"""Lane widths are drawn per road within this many metres of the `lane_width` knob."""
SIDEWALK_SPREAD = 1.0
"""Sidewalk widths are drawn per road within this many metres of the `sidewalk` knob."""
VARY_STREAM = 0x5CE7E
"""Mixed into the seed of `varied`, so its draws are independent of the drive's own streams."""


@dataclass(frozen=True)
class Knob:
    """One scene knob: its name (a `Scene` field and spec key; `--name-with-dashes` on the
    command line), allowed range and what it means."""

    name: str
    low: float
    high: float
    help: str

    @property
    def flag(self) -> str:
        """The command-line option."""
        return "--" + self.name.replace("_", "-")

    def check(self, value: float) -> float:
        """`value` if within range, else ValueError saying what is allowed."""
        if not (math.isfinite(value) and self.low <= value <= self.high):
            raise ValueError(
                f"{self.name} must be between {self.low:g} and {self.high:g}, got {value:g}"
            )
        return value


KNOBS = (
    Knob(
        "parked_cars",
        0.0,
        1.0,
        "share of kerbside parking slots taken (0 = no parked car anywhere)",
    ),
    Knob("parking_lanes", 0.0, 1.0, "share of roads with parking lanes (else shoulders)"),
    Knob("two_lane_roads", 0.0, 1.0, "share of roads with two lanes per direction (else one)"),
    Knob("lane_width", 2.5, 4.5, "mean lane width in m (drawn per road within 0.25 m)"),
    Knob("bike_lanes", 0.0, 1.0, "share of roads with bike lanes"),
    Knob("sidewalk", 1.0, 8.0, "mean sidewalk width in m (drawn per road within 1 m)"),
    Knob(
        "urban",
        0.0,
        0.92,
        "share of blocks with perimeter buildings (the rest: 8 % parking lots, houses in gardens)",
    ),
    Knob("vegetation", 0.0, 4.0, "trees, hedges and garden trees, times the sample's"),
    Knob(
        "clutter", 0.0, 4.0, "lamp poles, signs, standing people and bicycles, times the sample's"
    ),
    Knob("traffic", 0.0, 5.0, "moving cars, cyclists and pedestrians, times the sample's"),
    Knob(
        "front_hedges",
        0.0,
        1.0,
        "share of urban buildings behind a hedge or bushes between sidewalk and facade",
    ),
)
"""The knobs, in the order they are documented and printed."""


@dataclass(frozen=True)
class Scene:
    """Knob values (see KNOBS); the defaults are the `sample` preset."""

    parked_cars: float = 0.1
    parking_lanes: float = 0.8
    two_lane_roads: float = 0.35
    lane_width: float = 3.45
    bike_lanes: float = 0.4
    sidewalk: float = 3.5
    urban: float = 0.6
    vegetation: float = 1.0
    clutter: float = 1.0
    traffic: float = 1.0
    front_hedges: float = 0.0

    def __post_init__(self) -> None:
        for knob in KNOBS:
            knob.check(getattr(self, knob.name))

    def describe(self) -> str:
        """The knobs as `name=value` pairs on one line."""
        return " ".join(f"{knob.name}={getattr(self, knob.name):.3g}" for knob in KNOBS)

    def configs(
        self, scene: SceneConfig, traffic: TrafficConfig
    ) -> tuple[SceneConfig, TrafficConfig]:
        """`scene` and `traffic` with the fields these knobs set replaced (the others kept); the
        default Scene gives the default configs back, equal field by field."""
        base, base_traffic = SceneConfig(), TrafficConfig()
        cars = min(1.0, self.parked_cars / base.parked_car_probability)
        trees, poles = self.vegetation, self.clutter
        scene = dataclasses.replace(
            scene,
            parked_car_probability=self.parked_cars,
            driveway_car_probability=base.driveway_car_probability * cars,
            lot_car_probability=base.lot_car_probability * cars,
            parking_probability=self.parking_lanes,
            main_road_probability=self.two_lane_roads,
            lane_width=(self.lane_width - LANE_SPREAD, self.lane_width + LANE_SPREAD),
            bike_lane_probability=self.bike_lanes,
            sidewalk_width=(self.sidewalk - SIDEWALK_SPREAD, self.sidewalk + SIDEWALK_SPREAD),
            urban_probability=self.urban,
            front_hedge_probability=self.front_hedges,
            street_tree_probability=min(1.0, base.street_tree_probability * trees),
            tree_spacing=_scaled(base.tree_spacing, max(trees, 1.0)),
            backyard_tree_density=base.backyard_tree_density * trees,
            hedge_probability=min(1.0 - base.fence_probability, base.hedge_probability * trees),
            gap_tree_probability=min(1.0, base.gap_tree_probability * trees),
            garden_trees=round(base.garden_trees * trees),
            street_lamps=poles > 0.0,
            lamp_spacing=_scaled(base.lamp_spacing, poles) if poles > 0.0 else base.lamp_spacing,
            sign_probability=min(1.0, base.sign_probability * poles),
            pedestrian_density=base.pedestrian_density * poles,
        )
        traffic = dataclasses.replace(
            traffic,
            oncoming_rate=base_traffic.oncoming_rate * self.traffic,
            same_direction_rate=base_traffic.same_direction_rate * self.traffic,
            crossing_cars=base_traffic.crossing_cars * self.traffic,
            cyclist_rate=base_traffic.cyclist_rate * self.traffic,
            pedestrian_density=base_traffic.pedestrian_density * self.traffic,
        )
        return scene, traffic


def _scaled(spacing: tuple[float, float], density: float) -> tuple[float, float]:
    """Spacings for `density` times as many items."""
    return spacing[0] / density, spacing[1] / density


SCENES: dict[str, Scene] = {
    "sample": Scene(),
    "lined": Scene(
        parked_cars=0.9,
        parking_lanes=1.0,
        two_lane_roads=0.0,
        lane_width=2.9,
        bike_lanes=0.0,
        sidewalk=2.2,
        urban=0.85,
        vegetation=0.7,
        clutter=1.2,
        traffic=0.6,
    ),
    "open": Scene(
        parked_cars=0.02,
        parking_lanes=0.9,
        two_lane_roads=0.95,
        lane_width=3.7,
        bike_lanes=0.6,
        sidewalk=5.0,
        urban=0.5,
        vegetation=0.6,
        clutter=0.7,
        traffic=1.2,
    ),
    "green": Scene(
        parked_cars=0.05,
        parking_lanes=0.5,
        two_lane_roads=0.1,
        lane_width=3.3,
        bike_lanes=0.2,
        sidewalk=3.0,
        urban=0.1,
        vegetation=2.5,
        clutter=0.6,
        traffic=0.5,
    ),
    "busy": Scene(
        parked_cars=0.5,
        parking_lanes=0.9,
        two_lane_roads=0.7,
        lane_width=3.4,
        bike_lanes=0.6,
        sidewalk=4.0,
        urban=0.85,
        vegetation=0.8,
        clutter=1.8,
        traffic=4.0,
    ),
}
"""Named scenes: `sample` (the default, matched to the real sample), `lined` (narrow one-lane
streets lined with parked cars), `open` (wide roads, few parked cars), `green` (suburban, many
trees and hedges), `busy` (dense traffic and pedestrians)."""

VARY_RANGES: dict[str, tuple[float, float]] = {
    "parked_cars": (0.0, 1.0),
    "parking_lanes": (0.2, 1.0),
    "two_lane_roads": (0.0, 1.0),
    "lane_width": (2.8, 3.8),
    "bike_lanes": (0.0, 0.8),
    "sidewalk": (1.5, 5.5),
    "urban": (0.1, 0.9),
    "vegetation": (0.2, 2.5),
    "clutter": (0.4, 2.0),
    "traffic": (0.3, 3.0),
}
"""Uniform ranges `varied` draws these knobs from: from no parked car to lined streets, narrow to
wide, bare to green, quiet to busy (the others keep their defaults, so that a varied drive stays
the drive it was before they were added)."""


def varied(seed: int, sequence: int) -> Scene:
    """The knobs of drive `sequence` of dataset `seed` under `vary`: each drawn uniformly from
    VARY_RANGES by a generator of its own (seed, sequence), so the same drive always gets them."""
    rng = np.random.default_rng([VARY_STREAM, seed, sequence])
    draws = rng.random(len(VARY_RANGES))
    return Scene(
        **{
            name: low + float(draw) * (high - low)
            for (name, (low, high)), draw in zip(VARY_RANGES.items(), draws, strict=True)
        }
    )


@dataclass(frozen=True)
class SceneChoice:
    """A preset name, or `vary`, plus knobs set one by one (name, value) that override it."""

    preset: str = "sample"
    vary: bool = False
    overrides: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if self.preset not in SCENES:
            raise ValueError(f"unknown scene {self.preset!r} (choose from {', '.join(SCENES)})")
        if self.vary and self.preset != "sample":
            raise ValueError(f"a scene preset ({self.preset}) and vary exclude each other")
        names = {knob.name: knob for knob in KNOBS}
        for name, value in self.overrides:
            if name not in names:
                raise ValueError(f"unknown scene knob {name!r} (choose from {', '.join(names)})")
            names[name].check(value)

    @classmethod
    def create(
        cls, preset: str | None, vary: bool, overrides: Mapping[str, float | None]
    ) -> SceneChoice:
        """From optional command-line values (None = not given), knobs in KNOBS order."""
        given = tuple(
            (knob.name, float(value))
            for knob in KNOBS
            if (value := overrides.get(knob.name)) is not None
        )
        return cls(preset or "sample", vary, given)

    @property
    def is_default(self) -> bool:
        """Whether drives are the default (sample) scene, untouched."""
        return not self.vary and self.preset == "sample" and not self.overrides

    def scene(self, seed: int, sequence: int) -> Scene:
        """The knobs of drive `sequence` of dataset `seed`."""
        base = varied(seed, sequence) if self.vary else SCENES[self.preset]
        return dataclasses.replace(base, **dict(self.overrides))
