"""pcpnet_ros.labels: the SemanticKITTI tables agree with each other and the simulator's classes."""

from __future__ import annotations

from pcpnet_ros import labels


def test_learning_maps_are_consistent() -> None:
    assert set(labels.LEARNING_MAP) == set(labels.LABEL_NAMES) == set(labels.COLOURS_BGR)
    assert len(labels.TRAINING_CLASSES) == 20
    for index, raw in labels.LEARNING_MAP_INV.items():
        assert labels.LEARNING_MAP[raw] == index
    assert labels.learning_map_table()[labels.MOVING_CAR] == labels.LEARNING_MAP[labels.CAR]


def test_colours_are_the_yaml_bgr_reversed() -> None:
    assert labels.COLOURS_BGR[labels.CAR] == (245, 150, 100)
    assert labels.COLOURS_RGB[labels.CAR] == (100, 150, 245)
    assert tuple(labels.training_colours()[1]) == (100, 150, 245)


def test_simulator_classes_are_semantic_kitti_ones() -> None:
    for semantic_class in labels.CLASSES:
        assert labels.LABEL_NAMES[semantic_class.id] == semantic_class.name
        assert labels.COLOURS_RGB[semantic_class.id] == semantic_class.colour
