"""The SemanticKITTI classes the simulator emits: raw ids, names, reflectance and picture colours.

This is the single class table of the simulator; every labelled primitive refers to it by id. Ids
are SemanticKITTI's raw ids (what `.label` files hold in their lower 16 bits), so that the
learning_map of data_cfg.yaml maps simulated labels exactly like real ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = [
    "BICYCLE",
    "BICYCLIST",
    "BUILDING",
    "CAR",
    "CLASSES",
    "FENCE",
    "KNOWN_IDS",
    "MOVING_BICYCLIST",
    "MOVING_CAR",
    "MOVING_PERSON",
    "PARKING",
    "PERSON",
    "POLE",
    "ROAD",
    "SIDEWALK",
    "TERRAIN",
    "TRAFFIC_SIGN",
    "TRUNK",
    "UNLABELED",
    "VEGETATION",
    "SemanticClass",
    "colour_table",
    "reflectance_table",
]


@dataclass(frozen=True)
class SemanticClass:
    """One SemanticKITTI class: raw id, name, mean surface reflectance (0..1) and an RGB colour."""

    id: int
    name: str
    reflectance: float
    colour: tuple[int, int, int]


UNLABELED = 0
CAR = 10
BICYCLE = 11
PERSON = 30
BICYCLIST = 31
ROAD = 40
PARKING = 44
SIDEWALK = 48
BUILDING = 50
FENCE = 51
VEGETATION = 70
TRUNK = 71
TERRAIN = 72
POLE = 80
TRAFFIC_SIGN = 81
MOVING_CAR = 252
MOVING_BICYCLIST = 253
MOVING_PERSON = 254

CLASSES: tuple[SemanticClass, ...] = (
    SemanticClass(UNLABELED, "unlabeled", 0.20, (0, 0, 0)),
    SemanticClass(CAR, "car", 0.22, (100, 150, 245)),
    SemanticClass(BICYCLE, "bicycle", 0.30, (100, 230, 245)),
    SemanticClass(PERSON, "person", 0.30, (255, 30, 30)),
    SemanticClass(BICYCLIST, "bicyclist", 0.30, (255, 40, 200)),
    SemanticClass(ROAD, "road", 0.24, (255, 0, 255)),
    SemanticClass(PARKING, "parking", 0.26, (255, 150, 255)),
    SemanticClass(SIDEWALK, "sidewalk", 0.32, (75, 0, 75)),
    SemanticClass(BUILDING, "building", 0.30, (255, 200, 0)),
    SemanticClass(FENCE, "fence", 0.28, (255, 120, 50)),
    SemanticClass(VEGETATION, "vegetation", 0.40, (0, 175, 0)),
    SemanticClass(TRUNK, "trunk", 0.33, (135, 60, 0)),
    SemanticClass(TERRAIN, "terrain", 0.38, (150, 240, 80)),
    SemanticClass(POLE, "pole", 0.35, (255, 240, 150)),
    SemanticClass(TRAFFIC_SIGN, "traffic-sign", 0.85, (255, 0, 0)),
    SemanticClass(MOVING_CAR, "moving-car", 0.22, (100, 150, 245)),
    SemanticClass(MOVING_BICYCLIST, "moving-bicyclist", 0.30, (255, 40, 200)),
    SemanticClass(MOVING_PERSON, "moving-person", 0.30, (255, 30, 30)),
)
"""Every class the simulator can emit."""

KNOWN_IDS: frozenset[int] = frozenset(c.id for c in CLASSES)
"""Raw ids of CLASSES."""

_TABLE_SIZE = 260


def reflectance_table() -> npt.NDArray[np.float32]:
    """Mean reflectance indexed by raw id (size 260, 0.2 for ids not in CLASSES)."""
    table = np.full(_TABLE_SIZE, 0.2, dtype=np.float32)
    for semantic_class in CLASSES:
        table[semantic_class.id] = semantic_class.reflectance
    return table


def colour_table() -> npt.NDArray[np.uint8]:
    """RGB colour [260, 3] indexed by raw id (grey for ids not in CLASSES), for pictures."""
    table = np.full((_TABLE_SIZE, 3), 128, dtype=np.uint8)
    for semantic_class in CLASSES:
        table[semantic_class.id] = semantic_class.colour
    return table
