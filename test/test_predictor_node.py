"""The predictor node over real DDS: predictions on real scans, stamps, resets, parameters."""

from __future__ import annotations

import gc
import threading
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter

from pcpnet_ros.model.runtime import ModelRuntime
from pcpnet_ros.pointcloud2 import read_xyz
from pcpnet_ros.predictor import Predictor
from pcpnet_ros.range_image import EMPTY, project
from pcpnet_ros.ros import messages
from pcpnet_ros.window import ScanWindow

from ros_harness import ros_graph, wait_for

STAMP0 = 1000.0
STAMP0_NS = 1_000_000_000_000
PERIOD_NS = 100_000_000


def _offline_points(model_path: Path, scans: list[np.ndarray]) -> list[list[np.ndarray]]:
    """What the core computes for each full window of `scans`: F point arrays per window."""
    runtime = ModelRuntime(model_path)
    predictor = Predictor(runtime, runtime.metadata.geometry, runtime.metadata.mask_threshold)
    window = ScanWindow(runtime.metadata.past_steps)
    expected = []
    for number, points in enumerate(scans):
        window.push(STAMP0_NS + PERIOD_NS * number, "velodyne", project(points).range)
        full = window.window()
        if full is not None:
            expected.append(list(predictor.predict(full.ranges).points))
    return expected


def test_predicts_f_clouds_per_window_equal_to_the_offline_core(visible_model, kitti_sample_xyz):
    with ros_graph(visible_model) as graph:
        graph.subscribe_outputs(clouds=True, ranges=True)
        for number, points in enumerate(kitti_sample_xyz):
            graph.publish_and_wait(points, STAMP0 + 0.1 * number)
        future = graph.predictor.future_steps
        windows = len(kitti_sample_xyz) - graph.predictor.window.past_steps + 1
        topics = [f"/pcpnet/future_cloud_t{k}" for k in range(1, future + 1)]
        assert wait_for(lambda: all(graph.count(t) == windows for t in topics), 10.0)
        statistics = graph.predictor.statistics()
        assert statistics["windows_predicted"] == windows
        assert statistics["windows_dropped"] == 0
        assert statistics["scans_rejected"] == 0
        expected = _offline_points(visible_model, kitti_sample_xyz)
        for k, topic in enumerate(topics, start=1):
            for window, message in enumerate(graph.messages(topic)):
                last_stamp = STAMP0_NS + PERIOD_NS * (window + future - 1)
                assert messages.nanoseconds(message.header.stamp) == last_stamp + PERIOD_NS * k
                assert message.header.frame_id == "velodyne"
                assert [f.name for f in message.fields] == ["x", "y", "z"]
                assert all(f.datatype == 7 for f in message.fields)
                points = read_xyz(message)
                assert len(points) > 1000
                np.testing.assert_array_equal(points, expected[window][k - 1])
        ranges = graph.messages("/pcpnet/future_range_t1")
        assert len(ranges) == windows
        assert (ranges[0].encoding, ranges[0].height, ranges[0].width) == ("32FC1", 64, 2048)
        image = np.frombuffer(ranges[0].data, np.float32).reshape(64, 2048)
        assert np.count_nonzero(image) == len(expected[0][0])  # 0 on the wire where empty
        decoded = messages.range_values(ranges[0])  # and the core's EMPTY once read back
        assert np.count_nonzero(decoded == EMPTY) == image.size - len(expected[0][0])
        np.testing.assert_array_equal(decoded[image > 0], image[image > 0])


def test_input_stamp_mode_stamps_every_step_with_the_last_scan(visible_model, kitti_sample_xyz):
    with ros_graph(visible_model, {"stamp_mode": "input"}) as graph:
        graph.subscribe_outputs()
        for number, points in enumerate(kitti_sample_xyz[:5]):
            graph.publish_and_wait(points, STAMP0 + 0.1 * number)
        assert wait_for(lambda: graph.count("/pcpnet/future_cloud_t5") == 1, 10.0)
        for k in range(1, 6):
            message = graph.messages(f"/pcpnet/future_cloud_t{k}")[0]
            assert messages.nanoseconds(message.header.stamp) == STAMP0_NS + 4 * PERIOD_NS


@pytest.mark.parametrize(
    ("frame_ids", "stamps", "reason"),
    [
        (["velodyne"] * 5 + ["other"], [0.0, 0.1, 0.2, 0.3, 0.4, 0.5], "reset_frame_changed"),
        (["velodyne"] * 6, [0.0, 0.1, 0.2, 0.3, 0.4, 0.35], "reset_stamp_backwards"),
        (["velodyne"] * 6, [0.0, 0.1, 0.2, 0.3, 0.4, 0.7], "reset_scans_lost"),
        (["velodyne"] * 6, [0.0, 0.1, 0.2, 0.3, 0.4, 5.4], "reset_paused"),
    ],
)
def test_window_resets_when_the_stream_breaks(
    visible_model, kitti_sample_xyz, frame_ids, stamps, reason
):
    with ros_graph(visible_model) as graph:
        graph.subscribe_outputs()
        for points, frame_id, stamp in zip(kitti_sample_xyz[:6], frame_ids, stamps, strict=True):
            graph.publish_and_wait(points, STAMP0 + stamp, frame_id)
        statistics = graph.predictor.statistics()
        assert statistics[reason] == 1
        assert statistics["buffer_resets"] == 1
        # the scan that broke the stream starts a new window: only the first full window predicted
        assert statistics["windows_predicted"] == 1
        assert len(graph.predictor.window) == 1
        for number, points in enumerate(kitti_sample_xyz[6:10]):
            graph.publish_and_wait(points, STAMP0 + stamps[-1] + 0.1 * (number + 1), frame_ids[-1])
        assert graph.predictor.statistics()["windows_predicted"] == 2


def test_unsubscribed_outputs_are_not_built(visible_model, kitti_sample_xyz):
    with ros_graph(visible_model) as graph:
        graph.subscribe_outputs(clouds=True, ranges=False)
        for number, points in enumerate(kitti_sample_xyz[:5]):
            graph.publish_and_wait(points, STAMP0 + 0.1 * number)
        assert wait_for(lambda: graph.count("/pcpnet/future_cloud_t5") == 1, 10.0)
        published = graph.predictor.statistics()
        assert published["clouds_published"] == 5
        assert published["range_images_published"] == 0


def test_diagnostics_report_model_and_counters(visible_model, kitti_sample_xyz):
    with ros_graph(visible_model, {"diagnostics_period": 0.2}) as graph:
        graph.subscribe(DiagnosticArray, "/diagnostics")
        graph.subscribe_outputs()
        for number, points in enumerate(kitti_sample_xyz[:6]):
            graph.publish_and_wait(points, STAMP0 + 0.1 * number)
        graph.publish(np.zeros((0, 3), np.float32), STAMP0 + 0.6)
        assert wait_for(lambda: graph.last_diagnostics().get("scans_rejected") == "1", 5.0)
        values = graph.last_diagnostics()
        assert values["scans_received"] == "7"
        assert values["windows_predicted"] == "2"
        assert values["rejected_empty"] == "1"
        assert values["device"] == "cpu"
        assert values["precision"] == "fp32"
        assert values["model_trained"] == "False"
        assert float(values["inference_ms"]) > 0
        assert float(values["end_to_end_ms"]) >= float(values["inference_ms"])
        assert float(values["intake_ms"]) >= 0 and float(values["queued_ms"]) >= 0
        status = graph.messages("/diagnostics")[-1].status[0]
        assert status.name == "pcpnet_ros: predictor"


def test_invalid_parameter_values_are_rejected_by_name(visible_model):
    with ros_graph(visible_model) as graph:
        node = graph.predictor
        result = node.set_parameters([Parameter("stamp_mode", value="tomorrow")])[0]
        assert not result.successful
        assert "stamp_mode" in result.reason
        result = node.set_parameters([Parameter("scan_period", value=5.0)])[0]
        assert not result.successful
        assert "scan_period" in result.reason or "range" in result.reason
        result = node.set_parameters([Parameter("max_gap_factor", value=5.0)])[0]
        assert result.successful
        assert node.window.max_gap_factor == 5.0


@pytest.mark.parametrize("name", ["model_path", "semantic_model_path", "device", "ego_motion"])
def test_model_and_device_are_fixed_but_accept_their_own_value(visible_model, name):
    with ros_graph(visible_model) as graph:
        result = graph.predictor.set_parameters([Parameter(name, value="/tmp/other.pt")])[0]
        assert not result.successful
        assert name in result.reason and "fixed once the node runs" in result.reason
        current = graph.predictor.get_parameter(name).value
        assert graph.predictor.set_parameters([Parameter(name, value=current)])[0].successful


def test_a_slow_model_skips_to_the_newest_window_and_never_repeats_one(
    visible_model, kitti_sample_xyz
):
    """The network held on the first window (its forward pass waits for the test: the one test
    double here; the node, its workers and DDS are real) while the stream goes on: every window
    formed meanwhile but the newest is dropped, the newest is predicted next, none twice."""
    # the sample played on past its end: no ego-motion, which would see the drive jump back
    with ros_graph(visible_model, {"stamp_mode": "input", "ego_motion": "none"}) as graph:
        graph.subscribe_outputs()
        runtime, past = graph.predictor.runtime, graph.predictor.window.past_steps
        busy, release = threading.Event(), threading.Event()
        forward = runtime.forward

        def held_forward(past_range: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            busy.set()
            release.wait(60.0)
            return forward(past_range)

        runtime.forward = held_forward  # type: ignore[method-assign]
        scans = 12
        windows = scans - past + 1
        try:
            for number in range(scans):
                received = graph.predictor.statistics()["scans_received"]
                points = kitti_sample_xyz[number % len(kitti_sample_xyz)]
                graph.publish(points, STAMP0 + 0.1 * number)
                assert wait_for(
                    lambda r=received: graph.predictor.statistics()["scans_received"] > r, 10.0
                )
                if number == past - 1:
                    assert busy.wait(30.0), "the first window never reached the network"
            # windows 2 .. N reached the busy worker: each replaced by the next but the newest
            assert wait_for(
                lambda: graph.predictor.statistics()["windows_dropped"] == windows - 2, 30.0
            ), graph.predictor.statistics()
        finally:
            release.set()
        assert wait_for(lambda: graph.predictor.statistics()["windows_predicted"] == 2, 30.0)
        assert wait_for(lambda: graph.count("/pcpnet/future_cloud_t5") == 2, 10.0)
        statistics = graph.predictor.statistics()
        assert statistics["windows_dropped"] == windows - 2
        first, last = STAMP0 + 0.1 * (past - 1), STAMP0 + 0.1 * (scans - 1)
        for k in range(1, 6):
            stamps = [
                m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
                for m in graph.messages(f"/pcpnet/future_cloud_t{k}")
            ]
            assert stamps == pytest.approx([first, last], abs=1e-6), (
                "not the first window, then the newest, each once"
            )


def test_a_window_s_later_steps_never_hold_up_the_next_window_s_first(
    visible_model, kitti_sample_xyz
):
    """The message builder held inside the first window's t+2 (its messages wait for the test:
    the one test double; the node, its workers and DDS are real): the next window's t+1 is
    published all the same while the held window counts as work pending; released, every step
    of both windows comes out, each once, in order on every topic."""
    with ros_graph(visible_model, {"ego_motion": "none"}) as graph:
        graph.subscribe_outputs()
        node, past = graph.predictor, graph.predictor.window.past_steps
        holding, release = threading.Event(), threading.Event()
        build = node.outputs.build

        def held_build(step: int, *args: Any) -> Any:
            if step == 1 and not holding.is_set():
                holding.set()
                assert release.wait(60.0)
            return build(step, *args)

        node.outputs.build = held_build  # type: ignore[method-assign]
        try:
            for number in range(past + 1):
                received = node.statistics()["scans_received"]
                graph.publish(kitti_sample_xyz[number], STAMP0 + 0.1 * number)
                assert wait_for(lambda r=received: node.statistics()["scans_received"] > r, 10.0)
                if number == past - 1:
                    assert holding.wait(30.0), "the first window's t+2 was never built"
            assert wait_for(lambda: graph.count("/pcpnet/future_cloud_t1") == 2, 30.0)
            assert graph.count("/pcpnet/future_cloud_t2") == 0
            assert node.statistics()["work_pending"] > 0
            assert node.statistics()["windows_predicted"] == 0  # counted once all steps are out
        finally:
            release.set()
        assert wait_for(lambda: node.statistics()["windows_predicted"] == 2, 30.0)
        assert wait_for(lambda: node.statistics()["work_pending"] == 0, 10.0)
        newest = [STAMP0 + 0.1 * (past - 1), STAMP0 + 0.1 * past]
        for k in range(1, 6):
            assert wait_for(lambda k=k: graph.count(f"/pcpnet/future_cloud_t{k}") == 2, 10.0)
            stamps = [
                m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
                for m in graph.messages(f"/pcpnet/future_cloud_t{k}")
            ]
            assert stamps == pytest.approx([t + 0.1 * k for t in newest], abs=1e-6)


def test_a_duplicated_scan_is_dropped_not_a_reset(visible_model, kitti_sample_xyz):
    with ros_graph(visible_model) as graph:
        graph.subscribe_outputs()
        for number, stamp in enumerate([0.0, 0.1, 0.2, 0.2, 0.3, 0.4]):
            graph.publish_and_wait(kitti_sample_xyz[number], STAMP0 + stamp)
        statistics = graph.predictor.statistics()
        assert statistics["scans_duplicate"] == 1
        assert statistics["buffer_resets"] == 0
        assert statistics["scans_buffered"] == 5
        assert statistics["windows_predicted"] == 1


def test_a_rejected_cloud_is_not_counted_as_lost(visible_model, kitti_sample_xyz):
    """A cloud refused in the middle of the stream leaves a gap that is no transport loss: the
    window restarts after it without a 'scans lost' reset or a loss count. No ego-motion: the
    stream ends on the sample's first scan again."""
    with ros_graph(visible_model, {"ego_motion": "none"}) as graph:
        graph.subscribe_outputs()
        for number in range(5):
            graph.publish_and_wait(kitti_sample_xyz[number], STAMP0 + 0.1 * number)
        graph.publish_and_wait(np.zeros((0, 3), np.float32), STAMP0 + 0.5)  # rejected: empty
        for number in range(6, 11):
            graph.publish_and_wait(
                kitti_sample_xyz[number % len(kitti_sample_xyz)], STAMP0 + 0.1 * number
            )
        statistics = graph.predictor.statistics()
        assert statistics["rejected_empty"] == 1
        assert statistics["scans_lost"] == 0
        assert statistics.get("reset_scans_lost", 0) == 0
        assert statistics["reset_scan_rejected"] == 1
        assert statistics["windows_predicted"] == 2


def _five_million_points() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.uniform(-60.0, 60.0, (5_000_000, 3)).astype(np.float32)


def test_an_oversized_cloud_is_refused_with_its_own_reason(visible_model, kitti_sample_xyz):
    with ros_graph(visible_model) as graph:
        graph.subscribe_outputs()
        graph.publish_and_wait(_five_million_points(), STAMP0)
        statistics = graph.predictor.statistics()
        assert statistics["rejected_oversized"] == 1
        assert statistics["scans_buffered"] == 0


def test_memory_returns_after_a_5_million_point_cloud(visible_model, kitti_sample_xyz):
    """Scratch buffers shrink back and freed heap pages go back to the system: RSS ends within
    50 MB of the steady state (before: about 130 MB more for the rest of the process's life)."""
    process = psutil.Process()
    # no ego-motion: KISS-ICP would map the random cloud's 5 million points
    parameters = {"max_points": 6_000_000, "diagnostics_period": 0.2, "ego_motion": "none"}
    with ros_graph(visible_model, parameters) as graph:
        graph.subscribe_outputs()
        stamp = STAMP0

        def feed(count: int) -> None:
            nonlocal stamp
            for number in range(count):
                graph.publish_and_wait(kitti_sample_xyz[number % len(kitti_sample_xyz)], stamp)
                stamp += 0.1

        feed(15)
        graph.clear()
        gc.collect()
        steady = process.memory_info().rss
        outlier = _five_million_points()
        trims = graph.predictor.statistics()["memory_trims"]
        graph.publish_and_wait(outlier, stamp)
        stamp += 0.1
        del outlier
        assert graph.predictor.statistics()["scans_buffered"] == 16  # it was processed
        feed(15)
        graph.clear()
        gc.collect()
        # a diagnostics tick hands the freed heap back: wait until the node reports it did
        assert wait_for(lambda: graph.predictor.statistics()["memory_trims"] > trims, 30.0)
        growth_mb = (process.memory_info().rss - steady) / 2**20
    assert growth_mb < 50, f"RSS stayed {growth_mb:.0f} MB above the steady state"
