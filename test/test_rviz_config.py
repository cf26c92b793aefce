"""rviz/pcpnet.rviz shows what the node consumes and publishes, with QoS that matches it."""

from __future__ import annotations

from pathlib import Path

import yaml

from pcpnet_ros.ros.topics import DEFAULT_TOPIC, OUTPUT_NAMESPACE

RVIZ = Path(__file__).resolve().parents[1] / "rviz" / "pcpnet.rviz"
STEPS = range(1, 6)


def _displays() -> dict[str, dict]:
    config = yaml.safe_load(RVIZ.read_text())
    return {
        d["Topic"]["Value"]: d for d in config["Visualization Manager"]["Displays"] if "Topic" in d
    }


def test_the_input_and_every_predicted_cloud_in_its_own_colour():
    displays = _displays()
    clouds = [DEFAULT_TOPIC, *(f"/{OUTPUT_NAMESPACE}/future_cloud_t{k}" for k in STEPS)]
    for topic in clouds:
        assert displays[topic]["Class"] == "rviz_default_plugins/PointCloud2", topic
        assert displays[topic]["Color Transformer"] == "FlatColor"
    colours = [displays[topic]["Color"] for topic in clouds]
    assert len(set(colours)) == len(colours)
    # sensor-data publishers are best effort: a reliable subscription would never match them
    assert displays[DEFAULT_TOPIC]["Topic"]["Reliability Policy"] == "Best Effort"


def test_the_predicted_range_images():
    displays = _displays()
    for k in STEPS:
        display = displays[f"/{OUTPUT_NAMESPACE}/future_range_t{k}"]
        assert display["Class"] == "rviz_default_plugins/Image"
