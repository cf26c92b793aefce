"""SemanticKITTI labels: raw ids, names, colours, learning maps, and the simulator's class table.

Raw ids are what `.label` files hold in their lower 16 bits. The tables below are those of
lidar-bonnetal's data_cfg.yaml for SemanticKITTI (semantic-kitti.yaml): LEARNING_MAP folds the 34
raw ids into the 20 training classes a RangeNet++ predicts, LEARNING_MAP_INV maps each training
class back to one raw id. Colours are stored RGB (COLOURS_RGB); the yaml's `color_map` is BGR, kept
verbatim as COLOURS_BGR for comparing with a data_cfg.yaml.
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
    "COLOURS_BGR",
    "COLOURS_RGB",
    "FENCE",
    "KNOWN_IDS",
    "LABEL_NAMES",
    "LEARNING_MAP",
    "LEARNING_MAP_INV",
    "MOVING_BICYCLIST",
    "MOVING_CAR",
    "MOVING_IDS",
    "MOVING_PERSON",
    "PARKING",
    "PERSON",
    "POLE",
    "ROAD",
    "SIDEWALK",
    "TABLE_SIZE",
    "TERRAIN",
    "TRAFFIC_SIGN",
    "TRAINING_CLASSES",
    "TRUNK",
    "UNLABELED",
    "VEGETATION",
    "SemanticClass",
    "colour_table",
    "label_classes",
    "label_image",
    "learning_map_table",
    "moving_pixels",
    "pixel_labels",
    "reflectance_table",
    "training_colours",
]

LABEL_NAMES: dict[int, str] = {
    0: "unlabeled",
    1: "outlier",
    10: "car",
    11: "bicycle",
    13: "bus",
    15: "motorcycle",
    16: "on-rails",
    18: "truck",
    20: "other-vehicle",
    30: "person",
    31: "bicyclist",
    32: "motorcyclist",
    40: "road",
    44: "parking",
    48: "sidewalk",
    49: "other-ground",
    50: "building",
    51: "fence",
    52: "other-structure",
    60: "lane-marking",
    70: "vegetation",
    71: "trunk",
    72: "terrain",
    80: "pole",
    81: "traffic-sign",
    99: "other-object",
    252: "moving-car",
    253: "moving-bicyclist",
    254: "moving-person",
    255: "moving-motorcyclist",
    256: "moving-on-rails",
    257: "moving-bus",
    258: "moving-truck",
    259: "moving-other-vehicle",
}
"""Name of every SemanticKITTI raw id."""

COLOURS_BGR: dict[int, tuple[int, int, int]] = {
    0: (0, 0, 0),
    1: (0, 0, 255),
    10: (245, 150, 100),
    11: (245, 230, 100),
    13: (250, 80, 100),
    15: (150, 60, 30),
    16: (255, 0, 0),
    18: (180, 30, 80),
    20: (255, 0, 0),
    30: (30, 30, 255),
    31: (200, 40, 255),
    32: (90, 30, 150),
    40: (255, 0, 255),
    44: (255, 150, 255),
    48: (75, 0, 75),
    49: (75, 0, 175),
    50: (0, 200, 255),
    51: (50, 120, 255),
    52: (0, 150, 255),
    60: (170, 255, 150),
    70: (0, 175, 0),
    71: (0, 60, 135),
    72: (80, 240, 150),
    80: (150, 240, 255),
    81: (0, 0, 255),
    99: (255, 255, 50),
    252: (245, 150, 100),
    253: (200, 40, 255),
    254: (30, 30, 255),
    255: (90, 30, 150),
    256: (255, 0, 0),
    257: (250, 80, 100),
    258: (180, 30, 80),
    259: (255, 0, 0),
}
"""data_cfg.yaml's `color_map` verbatim: (blue, green, red) per raw id."""

COLOURS_RGB: dict[int, tuple[int, int, int]] = {
    raw: (red, green, blue) for raw, (blue, green, red) in COLOURS_BGR.items()
}
"""(red, green, blue) per raw id: the colours pictures and RViz use."""

LEARNING_MAP: dict[int, int] = {
    0: 0,
    1: 0,
    10: 1,
    11: 2,
    13: 5,
    15: 3,
    16: 5,
    18: 4,
    20: 5,
    30: 6,
    31: 7,
    32: 8,
    40: 9,
    44: 10,
    48: 11,
    49: 12,
    50: 13,
    51: 14,
    52: 0,
    60: 9,
    70: 15,
    71: 16,
    72: 17,
    80: 18,
    81: 19,
    99: 0,
    252: 1,
    253: 7,
    254: 6,
    255: 8,
    256: 5,
    257: 5,
    258: 4,
    259: 5,
}
"""Raw id -> training class (0..19; 0 = unlabeled, ignored in training)."""

LEARNING_MAP_INV: dict[int, int] = {
    0: 0,
    1: 10,
    2: 11,
    3: 15,
    4: 18,
    5: 20,
    6: 30,
    7: 31,
    8: 32,
    9: 40,
    10: 44,
    11: 48,
    12: 49,
    13: 50,
    14: 51,
    15: 70,
    16: 71,
    17: 72,
    18: 80,
    19: 81,
}
"""Training class -> the raw id it stands for."""

TRAINING_CLASSES: tuple[str, ...] = tuple(
    LABEL_NAMES[LEARNING_MAP_INV[index]] for index in range(len(LEARNING_MAP_INV))
)
"""Names of the 20 training classes, in the order of a RangeNet++'s output channels."""

TABLE_SIZE = 260
"""Length of the lookup tables indexed by raw id (the largest id is 259)."""

MOVING_IDS = tuple(sorted(i for i, name in LABEL_NAMES.items() if name.startswith("moving-")))
"""SemanticKITTI's raw ids of moving classes (252-259)."""

_MOVING = np.zeros(TABLE_SIZE, dtype=bool)
_MOVING[list(MOVING_IDS)] = True


def pixel_labels(
    index: npt.NDArray[np.integer], labels: npt.NDArray[np.uint32]
) -> npt.NDArray[np.uint32]:
    """[H, W]: the raw SemanticKITTI id (lower 16 bits) of the point that won each pixel (`index`
    of its Projection, -1 where none), 0 (unlabeled) where no point won and for ids SemanticKITTI
    lacks."""
    raw = np.asarray(labels, dtype=np.uint32) & np.uint32(0xFFFF)
    known = np.where(raw < TABLE_SIZE, raw, np.uint32(0))
    return np.take(np.append(known, np.uint32(0)), index)  # -1 picks the appended 0


def moving_pixels(raw: npt.NDArray[np.integer]) -> npt.NDArray[np.bool_]:
    """Whether each raw id of `pixel_labels` is a moving class."""
    moving: npt.NDArray[np.bool_] = _MOVING[raw]
    return moving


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


def reflectance_table() -> npt.NDArray[np.float32]:
    """Mean reflectance indexed by raw id (size 260, 0.2 for ids not in CLASSES)."""
    table = np.full(TABLE_SIZE, 0.2, dtype=np.float32)
    for semantic_class in CLASSES:
        table[semantic_class.id] = semantic_class.reflectance
    return table


def colour_table() -> npt.NDArray[np.uint8]:
    """RGB colour [260, 3] indexed by raw id (grey for ids not in CLASSES), for pictures."""
    table = np.full((TABLE_SIZE, 3), 128, dtype=np.uint8)
    for semantic_class in CLASSES:
        table[semantic_class.id] = semantic_class.colour
    return table


def learning_map_table() -> npt.NDArray[np.int64]:
    """Training class indexed by raw id [260] (0 = unlabeled for ids SemanticKITTI lacks)."""
    table = np.zeros(TABLE_SIZE, dtype=np.int64)
    for raw, index in LEARNING_MAP.items():
        table[raw] = index
    return table


def training_colours() -> npt.NDArray[np.uint8]:
    """RGB colour [20, 3] of each training class (that of its LEARNING_MAP_INV raw id)."""
    return np.array(
        [COLOURS_RGB[LEARNING_MAP_INV[index]] for index in range(len(LEARNING_MAP_INV))],
        dtype=np.uint8,
    )


_LEARNING_MAP = learning_map_table()
"""learning_map as a lookup table by raw id."""


def label_image(
    index: npt.NDArray[np.int32], labels: npt.NDArray[np.uint32]
) -> npt.NDArray[np.uint8]:
    """Training-class image [H, W] of one scan, as the reference builds its target labels: the
    SemanticKITTI label (lower 16 bits) of the point that won each pixel (`index` of its
    Projection, -1 where none) through learning_map; 0 (unlabeled) where no point won and for
    raw ids SemanticKITTI lacks."""
    return label_classes(pixel_labels(index, labels))


def label_classes(raw: npt.NDArray[np.uint32]) -> npt.NDArray[np.uint8]:
    """Training classes of the raw ids of `labels.pixel_labels`."""
    return _LEARNING_MAP[raw].astype(np.uint8)
