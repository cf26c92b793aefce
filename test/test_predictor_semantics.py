"""Semantic outputs of the predictor node (a RangeNet++ labelling PCPNet's predicted range images)
on the real KITTI sample, and the labeller's five-channel input built from a prediction."""

from __future__ import annotations

import functools
import json
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image, PointCloud2
from std_msgs.msg import String

from pcpnet_ros.model.runtime import ModelRuntime
from pcpnet_ros.odometry import kiss_icp_poses
from pcpnet_ros.odometry_process import POINT_STRIDE
from pcpnet_ros.pointcloud2 import read_fields
from pcpnet_ros.predictor import Predictor
from pcpnet_ros.range_image import (
    EMPTY,
    KITTI_HDL64,
    OUSTER_OS1_64,
    project,
    reproject,
    reprojection_factors,
)
from pcpnet_ros.ros import messages
from pcpnet_ros.ros.outputs import CLASSES_QOS
from pcpnet_ros.scan import Scan
from pcpnet_ros.semantics.errors import SemanticModelError
from pcpnet_ros.semantics.labelling import Labeller, most_likely
from pcpnet_ros.semantics.runtime import (
    default_semantic_model_path,
    load_semantic_model,
    read_semantic_metadata,
)
from pcpnet_ros.window import ScanWindow, observed_remission, project_scan

from predictor_command import predictor_command
from ros_harness import Graph, ros_graph, wait_for

STAMP0 = 1000.0
STAMP0_NS = 1_000_000_000_000
PERIOD_NS = 100_000_000
H, W = KITTI_HDL64.shape
UINT16, FLOAT32 = 4, 7  # sensor_msgs/PointField datatypes


def _subscribe(graph: Graph, kinds: dict[str, type]) -> None:
    """Subscribe to pcpnet/<name>_t<k> of every step for each name, and wait until matched."""
    node = graph.predictor
    publishers = {
        "future_cloud": node.outputs.clouds,
        "future_semantics": node.outputs.semantics,
        "future_labels": node.outputs.labels,
    }
    chosen = [p for name in kinds for p in publishers[name]]
    for name, kind in kinds.items():
        for publisher in publishers[name]:
            graph.subscribe(kind, publisher.topic_name)
    assert wait_for(
        lambda: (
            graph.publisher.get_subscription_count() > 0
            and all(p.get_subscription_count() for p in chosen)
        ),
        10.0,
    )


ALL_OUTPUTS = {"future_cloud": PointCloud2, "future_semantics": Image, "future_labels": Image}


def _one_window(graph: Graph, scans: list[np.ndarray]) -> None:
    for number, points in enumerate(scans[:5]):
        graph.publish_and_wait(np.ascontiguousarray(points[:, :3]), STAMP0 + 0.1 * number)


WAIT_FOR_REGISTRATION = {"kiss_icp_speculate": False}
"""For a window compared with `_offline`'s, made from the registered poses: predicted at its
guessed pose, its labels would be carried along the guess."""


@functools.cache
def _offline_networks(visible_model: Path, semantic_model: Path) -> tuple[ModelRuntime, Labeller]:
    """The networks `_offline` runs, loaded once for every test here (neither keeps state
    between windows)."""
    runtime = ModelRuntime(visible_model)
    return runtime, Labeller(load_semantic_model(semantic_model), runtime.metadata.geometry)


def _offline(
    visible_model: Path,
    semantic_model: Path,
    scans: list[np.ndarray],
    labelling: str = "carried",
    first: int = 0,
) -> Any:
    """What the core computes for the window of `scans` starting at scan `first`, with the
    poses the node's KISS-ICP gives them (one odometry from scan 0, on every POINT_STRIDE-th
    point): the prediction labelled as
    `labelling` labels it."""
    runtime, labeller = _offline_networks(visible_model, semantic_model)
    geometry = runtime.metadata.geometry
    mask_threshold = runtime.metadata.mask_threshold
    predictor = Predictor(runtime, geometry, mask_threshold, labeller, labelling=labelling)
    window = ScanWindow(runtime.metadata.past_steps)
    poses = kiss_icp_poses([points[::POINT_STRIDE, :3] for points in scans[: first + 5]])
    for number in range(first, first + 5):
        points = np.ascontiguousarray(scans[number][:, :3])
        scan = Scan(STAMP0_NS + PERIOD_NS * number, "velodyne", points)
        window.push_scan(project_scan(scan, geometry), pose=poses[number])
    full = window.window()
    assert full is not None
    return predictor.label_window(predictor.predict_window(full, []), full)


@pytest.mark.parametrize("labelling", ["carried", "predicted"])
def test_every_step_gets_probabilities_labels_and_labelled_clouds(
    visible_model, range_semantic_model, kitti_sample_points, labelling
):
    """Both labelling modes: the same topics, classes, stamps and frames; the images are what
    the core computes in that mode."""
    parameters = {
        "semantic_model_path": str(range_semantic_model),
        "cloud_labels": True,
        "diagnostics_period": 0.2,
        "labelling": labelling,
        **WAIT_FOR_REGISTRATION,
    }
    with ros_graph(visible_model, parameters) as graph:
        node = graph.predictor
        future = node.future_steps
        graph.subscribe(DiagnosticArray, "/diagnostics")
        _subscribe(graph, ALL_OUTPUTS)
        _one_window(graph, kitti_sample_points)
        topics = [f"/pcpnet/{name}_t{k}" for name in ALL_OUTPUTS for k in range(1, future + 1)]
        assert wait_for(lambda: all(graph.count(t) == 1 for t in topics), 30.0)

        # the class list: a latched topic a late subscriber still gets, and a fixed parameter
        classes: list[String] = []
        graph.client.create_subscription(
            String, "/pcpnet/semantic_classes", classes.append, CLASSES_QOS
        )
        assert wait_for(lambda: len(classes) == 1, 10.0)
        listed = json.loads(classes[0].data)
        metadata = read_semantic_metadata(range_semantic_model)
        assert listed["names"] == list(metadata.class_names)
        assert listed["learning_map_inv"] == [metadata.learning_map_inv[c] for c in range(20)]
        assert listed["colours_rgb"] == [list(c) for c in metadata.colours_rgb]
        assert node.get_parameter("semantic_classes").value == listed["names"]
        refused = node.set_parameters([Parameter("semantic_classes", value=["car"])])[0]
        assert not refused.successful and "fixed" in refused.reason
        same = Parameter("semantic_classes", value=listed["names"])
        assert node.set_parameters([same])[0].successful

        assert wait_for(lambda: graph.last_diagnostics().get("windows_labelled") == "1", 5.0)
        diagnostics = graph.last_diagnostics()
        assert diagnostics["semantic_model"] == str(range_semantic_model)
        assert float(diagnostics["labelling_ms"]) >= float(diagnostics["semantic_inference_ms"]) > 0
        assert diagnostics["semantic_images_published"] == str(future)
        assert diagnostics["label_images_published"] == str(future)
        received = {t: graph.messages(t)[0] for t in topics}

    expected = _offline(visible_model, range_semantic_model, kitti_sample_points, labelling)
    semantics = expected.semantics
    assert semantics.steps == tuple(range(future))
    palette = np.asarray(listed["colours_rgb"], dtype=np.uint8)
    raw_ids = set(listed["learning_map_inv"])
    for k in range(1, future + 1):
        stamp_ns = STAMP0_NS + PERIOD_NS * (4 + k)
        probability_image = received[f"/pcpnet/future_semantics_t{k}"]
        label_image = received[f"/pcpnet/future_labels_t{k}"]
        cloud = received[f"/pcpnet/future_cloud_t{k}"]
        for message in (probability_image, label_image, cloud):
            assert messages.nanoseconds(message.header.stamp) == stamp_ns
            assert message.header.frame_id == "velodyne"
        image = probability_image
        assert (image.encoding, image.height, image.width) == ("32FC20", H, W)
        assert (image.step, image.is_bigendian) == (W * 20 * 4, 0)
        probabilities = np.frombuffer(image.data, np.float32).reshape(H, W, 20)
        assert np.abs(probabilities.sum(axis=2) - 1.0).max() < 1e-4
        np.testing.assert_allclose(
            probabilities, semantics.probabilities[k - 1].transpose(1, 2, 0), atol=1e-6
        )
        assert (label_image.encoding, label_image.height, label_image.width) == ("rgb8", H, W)
        assert label_image.step == W * 3
        colours = np.frombuffer(label_image.data, np.uint8).reshape(H, W, 3)
        assert {tuple(c) for c in np.unique(colours.reshape(-1, 3), axis=0)} <= {
            tuple(c) for c in palette
        }
        np.testing.assert_array_equal(colours, palette[semantics.classes[k - 1]])
        assert [(f.name, f.datatype) for f in cloud.fields] == [
            ("x", FLOAT32), ("y", FLOAT32), ("z", FLOAT32),
            ("label", UINT16), ("probability", FLOAT32),
        ]  # fmt: skip
        fields = read_fields(cloud, ("label", "probability"))
        kept = expected.range[k - 1] > 0
        assert cloud.width == np.count_nonzero(kept) > 1000
        assert set(np.unique(fields["label"]).tolist()) <= raw_ids
        np.testing.assert_array_equal(fields["label"], semantics.ids[k - 1][kept])
        np.testing.assert_allclose(fields["probability"], semantics.confidence[k - 1][kept])
        assert ((fields["probability"] > 0) & (fields["probability"] <= 1)).all()


def test_semantic_steps_label_only_those_steps(
    visible_model, range_semantic_model, kitti_sample_points
):
    parameters = {
        "semantic_model_path": str(range_semantic_model),
        "semantic_steps": [2, 4],
        "cloud_labels": True,
    }
    with ros_graph(visible_model, parameters) as graph:
        node = graph.predictor
        _subscribe(graph, ALL_OUTPUTS)
        _one_window(graph, kitti_sample_points)
        assert wait_for(lambda: graph.count("/pcpnet/future_cloud_t5") == 1, 30.0)
        assert wait_for(lambda: graph.count("/pcpnet/future_labels_t4") == 1, 10.0)
        for k in range(1, 6):
            labelled = k in (2, 4)
            for name in ("future_semantics", "future_labels"):
                assert graph.count(f"/pcpnet/{name}_t{k}") == labelled, (name, k)
            names = [f.name for f in graph.messages(f"/pcpnet/future_cloud_t{k}")[0].fields]
            assert names == ["x", "y", "z", *(["label", "probability"] if labelled else [])]
        for steps in ([6], [0], [2, 2]):
            result = node.set_parameters([Parameter("semantic_steps", value=steps)])[0]
            assert not result.successful and "semantic_steps" in result.reason, steps
        assert node.set_parameters([Parameter("semantic_steps", value=[1, 5])])[0].successful
        assert node.settings.semantic_steps == [1, 5]


def test_the_packaged_network_labels_by_default_and_clouds_alone_do_not_label(
    visible_model, kitti_sample_points
):
    with ros_graph(visible_model, {"diagnostics_period": 0.2}) as graph:
        node = graph.predictor
        assert node.labeller is not None
        assert node.labeller.model.path == default_semantic_model_path()
        assert node.settings.semantics and not node.settings.cloud_labels
        _subscribe(graph, {"future_cloud": PointCloud2})
        _one_window(graph, kitti_sample_points)
        assert wait_for(lambda: graph.count("/pcpnet/future_cloud_t5") == 1, 30.0)
        cloud = graph.messages("/pcpnet/future_cloud_t1")[0]
        assert [f.name for f in cloud.fields] == ["x", "y", "z"] and cloud.width > 1000
        assert node.statistics()["windows_labelled"] == 0  # nobody receives a labelled output
        _subscribe(graph, {"future_semantics": Image})
        graph.publish_and_wait(np.ascontiguousarray(kitti_sample_points[5][:, :3]), STAMP0 + 0.5)
        assert wait_for(lambda: graph.count("/pcpnet/future_semantics_t5") == 1, 60.0)
        # counted once the stage has published all it labelled (after the last image left)
        assert wait_for(lambda: node.statistics()["windows_labelled"] == 1, 10.0)
        image = graph.messages("/pcpnet/future_semantics_t1")[0]
    assert image.encoding == "32FC20" and (image.height, image.width) == (H, W)
    probabilities = np.frombuffer(image.data, np.float32).reshape(H, W, 20)
    assert np.abs(probabilities.sum(axis=2) - 1.0).max() < 1e-4
    assert len(np.unique(probabilities.argmax(axis=2))) > 1  # not a constant network


def test_semantics_off_loads_no_network_and_publishes_no_semantic_topics(visible_model):
    with ros_graph(visible_model, {"semantics": False}) as graph:
        node = graph.predictor
        assert node.labeller is None
        assert not node.outputs.semantics and not node.outputs.labels
        topics = {name for name, _ in node.get_topic_names_and_types()}
        assert not any("semantic" in topic or "future_labels" in topic for topic in topics)


@pytest.mark.parametrize(
    ("bad", "says"),
    [
        (Path("/nonexistent/semantic.pt"), "no such file"),
        (None, "not a pcpnet_ros"),  # a PCPNet file where a RangeNet belongs
    ],
)
def test_a_bad_semantic_model_stops_the_node_with_one_line(visible_model, bad, says):
    path = visible_model if bad is None else bad
    result = subprocess.run(
        predictor_command(visible_model, f"semantic_model_path:={path}"),
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert result.returncode == 2, result.stdout + result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("predictor:")]
    assert len(errors) == 1, result.stderr
    assert "semantic_model_path" in errors[0] and str(path) in errors[0] and says in errors[0]
    assert "Traceback" not in result.stderr + result.stdout


def test_the_next_window_is_written_into_the_messages_published_before(
    visible_model, range_semantic_model, kitti_sample_points
):
    parameters = {
        "semantic_model_path": str(range_semantic_model),
        "semantic_steps": [1],
        "cloud_labels": True,
        **WAIT_FOR_REGISTRATION,
    }
    topics = {"future_semantics": Image, "future_labels": Image, "future_cloud": PointCloud2}
    with ros_graph(visible_model, parameters) as graph:
        _subscribe(graph, topics)
        for number, points in enumerate(kitti_sample_points[:6]):
            graph.publish_and_wait(np.ascontiguousarray(points[:, :3]), STAMP0 + 0.1 * number)
        names = [f"/pcpnet/{name}_t1" for name in topics]
        assert wait_for(lambda: all(graph.count(t) == 2 for t in names), 30.0)
        received = {name: graph.messages(t) for name, t in zip(topics, names, strict=True)}
    palette = np.asarray(read_semantic_metadata(range_semantic_model).colours_rgb, np.uint8)
    for window, (semantics, labels, cloud) in enumerate(zip(*received.values(), strict=True)):
        expected = _offline(visible_model, range_semantic_model, kitti_sample_points, first=window)
        labelling = expected.semantics
        for message in (semantics, labels, cloud):
            stamp_ns = STAMP0_NS + (5 + window) * PERIOD_NS
            assert messages.nanoseconds(message.header.stamp) == stamp_ns
        probabilities = np.frombuffer(semantics.data, np.float32).reshape(H, W, 20)
        np.testing.assert_allclose(
            probabilities, labelling.probabilities[0].transpose(1, 2, 0), atol=1e-6
        )
        colours = np.frombuffer(labels.data, np.uint8).reshape(H, W, 3)
        np.testing.assert_array_equal(colours, palette[labelling.classes[0]])
        kept = expected.range[0] > 0
        ids = read_fields(cloud, ("label",))["label"]
        np.testing.assert_array_equal(ids, labelling.ids[0][kept])
    first, second = (np.frombuffer(m.data, np.float32) for m in received["future_semantics"])
    assert not np.array_equal(first, second)  # another window, not the first one again


@pytest.mark.parametrize("memory_format", [torch.contiguous_format, torch.channels_last])
def test_most_likely_is_torch_max_over_the_classes_first_on_ties(
    memory_format: torch.memory_format,
) -> None:
    generator = torch.Generator().manual_seed(0)
    probabilities = torch.softmax(torch.randn(3, 20, 8, 64, generator=generator) * 3, dim=1)
    probabilities[0, 7, 0] = probabilities[0, 3, 0]  # ties: the first class wins, as in argmax
    probabilities[1, :, 1] = 0.05
    laid_out = probabilities.contiguous(memory_format=memory_format)  # the model's: channels-last
    confidence, classes = most_likely(laid_out.numpy())
    expected_confidence, expected_classes = probabilities.max(dim=1)
    assert classes.dtype == np.uint16 and classes.shape == (3, 8, 64)
    np.testing.assert_array_equal(classes, expected_classes.numpy())
    np.testing.assert_array_equal(confidence, expected_confidence.numpy())
    assert (classes[1, 1] == 0).all()


def test_semantics_of_scans_published_from_another_process(
    visible_model, range_semantic_model, shared_dir
):
    parameters = {"semantic_model_path": str(range_semantic_model), "semantic_steps": [1]}
    with ros_graph(visible_model, parameters) as graph:
        for topic in ("/pcpnet/future_semantics_t1", "/pcpnet/future_labels_t1"):
            graph.subscribe(Image, topic)
        publishers = (graph.predictor.outputs.semantics[0], graph.predictor.outputs.labels[0])
        assert wait_for(lambda: all(p.get_subscription_count() for p in publishers), 10.0)
        sequence = shared_dir / "data" / "kitti_sample" / "sequences" / "91"
        player = [sys.executable, "-m", "pcpnet_ros.ros.scan_player", str(sequence),
                  "--scans", "5", "--stamp0-ns", str(STAMP0_NS)]  # fmt: skip
        subprocess.run(player, check=True, timeout=120, capture_output=True)
        assert wait_for(lambda: graph.count("/pcpnet/future_labels_t1") == 1, 30.0)
        image = graph.messages("/pcpnet/future_semantics_t1")[0]
    assert image.header.frame_id == "velo_link"
    assert messages.nanoseconds(image.header.stamp) == STAMP0_NS + 5 * PERIOD_NS
    probabilities = np.frombuffer(image.data, np.float32).reshape(H, W, 20)
    assert np.abs(probabilities.sum(axis=2) - 1.0).max() < 1e-4


def test_a_five_channel_model_keeps_the_newest_scans_intensity_per_pixel(
    visible_model, five_channel_model, kitti_sample_points
):
    parameters = {"semantic_model_path": str(five_channel_model)}
    with ros_graph(visible_model, parameters) as graph:
        for number, points in enumerate(kitti_sample_points[:5]):
            header = messages.header("velodyne", STAMP0 + 0.1 * number)
            fields = {"intensity": points[:, 3]}
            graph.publisher.publish(messages.cloud(header, points[:, :3].copy(), fields))
            assert wait_for(lambda n=number: graph.predictor.statistics()["scans_buffered"] > n, 10)
        window = graph.predictor.window.window()
        assert window is not None and window.remission is not None
        newest = project(kitti_sample_points[4])
        expected = observed_remission(newest.index, kitti_sample_points[4][:, 3])
        np.testing.assert_array_equal(window.remission, expected)
        graph.publish_and_wait(np.ascontiguousarray(kitti_sample_points[5][:, :3]), STAMP0 + 0.5)
        window = graph.predictor.window.window()
        assert window is not None and window.remission is None  # no intensity: remission 0


def test_five_channel_input_is_the_reprojected_prediction_and_the_newest_remission(
    five_channel_model, kitti_sample_points
):
    labeller = Labeller(load_semantic_model(five_channel_model), KITTI_HDL64)
    assert labeller.five_channel
    projections = [project(points) for points in kitti_sample_points[:3]]
    predicted = np.stack([p.range for p in projections[:2]])  # stand-ins for predicted steps
    newest = projections[2]
    remission = observed_remission(newest.index, kitti_sample_points[2][:, 3])
    observed = newest.index >= 0
    np.testing.assert_array_equal(
        remission[observed], kitti_sample_points[2][newest.index[observed], 3]
    )
    assert (remission[~observed] == 0).all()

    channels = labeller.inputs(predicted, remission)
    assert channels.shape == (2, 5, H, W) and channels.dtype == np.float32
    kept = predicted > 0
    np.testing.assert_array_equal(channels[:, 0], predicted)
    xyz = np.moveaxis(channels[:, 1:4], 1, -1)
    direction = reprojection_factors(KITTI_HDL64)
    np.testing.assert_array_equal(xyz[kept], (predicted[..., None] * direction)[kept])
    np.testing.assert_array_equal(xyz[0][kept[0]], reproject(predicted[0]))  # the cloud's points
    newest_remission = np.broadcast_to(remission, kept.shape)
    np.testing.assert_array_equal(
        channels[:, 4][kept & observed], newest_remission[kept & observed]
    )
    unobserved = kept & ~observed
    assert unobserved.any() and (channels[:, 4][unobserved] == 0).all()
    assert (np.moveaxis(channels, 1, -1)[~kept] == EMPTY).all()
    assert (labeller.inputs(predicted)[:, 4][kept] == 0).all()

    # the trained network reads these channels as it was trained to: the newest scan's own
    # range image is mostly road, sidewalk, building and vegetation
    ranges = np.stack([p.range for p in projections])
    labelling = labeller.label(ranges, [2], remission)
    assert labelling.steps == (2,)
    assert labelling.probabilities.shape == (1, 20, H, W)
    assert np.abs(labelling.probabilities.sum(axis=1) - 1.0).max() < 1e-4
    points = observed  # the newest scan's pixels
    ids = labelling.ids[0][points]
    assert np.isin(ids, [40, 48, 50, 70]).mean() > 0.5
    assert (labelling.ids[0][~points] == 0).all() and (labelling.confidence[0][~points] == 0).all()
    with pytest.raises(SemanticModelError, match="not the prediction model's"):
        Labeller(labeller.model, OUSTER_OS1_64)


class _HeldLabeller:
    """The node's labeller, held inside each labelling until released: a labeller as slow as
    the test wants, whatever the machine."""

    def __init__(self, labeller: Labeller) -> None:
        self.inner = labeller
        self.release = threading.Event()
        self.entered = threading.Event()
        self.calls = 0

    def _held(self) -> None:
        self.calls += 1
        self.entered.set()
        assert self.release.wait(120.0)

    def label(self, *args: Any, **kwargs: Any) -> Any:  # predicted labels
        self._held()
        return self.inner.label(*args, **kwargs)

    def label_scan(self, *args: Any, **kwargs: Any) -> Any:  # carried labels (the default)
        self._held()
        return self.inner.label_scan(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def test_a_slow_labeller_never_delays_a_cloud_and_labels_the_newest_prediction(
    visible_model, range_semantic_model, kitti_sample_points
):
    """Label images subscribed, the labeller held inside its first labelling: the clouds of
    the next three windows are published all the same; once released it labels the window it
    held and then only the newest of the three (two skipped, counted), each label image stamped
    as its window's cloud."""
    parameters = {"semantic_model_path": str(range_semantic_model), "semantic_steps": [1]}
    with ros_graph(visible_model, parameters) as graph:
        node = graph.predictor
        held = _HeldLabeller(node.predictor.labeller)
        node.predictor.labeller = held  # type: ignore[assignment]
        clouds, labels = "/pcpnet/future_cloud_t1", "/pcpnet/future_labels_t1"
        graph.subscribe(PointCloud2, clouds)
        graph.subscribe(Image, labels)
        assert wait_for(
            lambda: all(
                p.get_subscription_count() for p in (node.outputs.clouds[0], node.outputs.labels[0])
            ),
            10.0,
        )
        _one_window(graph, kitti_sample_points)
        assert held.entered.wait(60.0)
        for number in range(5, 8):  # three more windows while the labeller is held
            graph.publish_and_wait(
                np.ascontiguousarray(kitti_sample_points[number][:, :3]), STAMP0 + 0.1 * number
            )
            assert wait_for(lambda n=number: graph.count(clouds) == n - 3, 60.0)
        assert graph.count(labels) == 0 and held.calls == 1
        held.release.set()
        assert wait_for(lambda: graph.count(labels) == 2, 60.0)
        # counted just after the publication
        assert wait_for(lambda: node.statistics()["windows_labelled"] == 2, 10.0)
        statistics = node.statistics()
    cloud_stamps = [messages.nanoseconds(m.header.stamp) for m in graph.messages(clouds)]
    label_stamps = [messages.nanoseconds(m.header.stamp) for m in graph.messages(labels)]
    assert len(set(cloud_stamps)) == 4
    assert label_stamps == [cloud_stamps[0], cloud_stamps[-1]]
    assert held.calls == 2
    assert statistics["windows_predicted"] == 4
    assert statistics["windows_labelled"] == 2
    assert statistics["windows_labelling_skipped"] == 2
    assert statistics["label_images_published"] == 2


def test_compact_probabilities_are_the_network_s_in_one_byte(
    visible_model, range_semantic_model, kitti_sample_points
):
    """semantic_encoding 8UC: each probability times 255, rounded, in an 8UC20 image a quarter
    the size of 32FC20's, within half a step (1/510) of the network's."""
    parameters = {
        "semantic_model_path": str(range_semantic_model),
        "semantic_encoding": "8UC",
        **WAIT_FOR_REGISTRATION,
    }
    with ros_graph(visible_model, parameters) as graph:
        _subscribe(graph, {"future_semantics": Image})
        _one_window(graph, kitti_sample_points)
        assert wait_for(lambda: graph.count("/pcpnet/future_semantics_t5") == 1, 60.0)
        images = [graph.messages(f"/pcpnet/future_semantics_t{k}")[0] for k in range(1, 6)]
    semantics = _offline(visible_model, range_semantic_model, kitti_sample_points).semantics
    for k, image in enumerate(images):
        assert (image.encoding, image.height, image.width, image.step) == ("8UC20", H, W, W * 20)
        pixels = np.frombuffer(image.data, np.uint8).reshape(H, W, 20)
        expected = semantics.probabilities[k].transpose(1, 2, 0)
        assert np.abs(pixels / 255.0 - expected).max() <= 1 / 510 + 1e-6
        assert len(np.unique(pixels.argmax(axis=2))) > 1
