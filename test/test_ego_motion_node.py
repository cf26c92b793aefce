"""Ego-motion in the predictor node, which runs in a process of its own: the KISS-ICP poses it
publishes on pcpnet/odometry, its restarts (a degenerate scan, a bag that loops), odometry from a
topic matched by stamp with the extrinsic applied, no odometry with `ego_motion:=none`, and a
model conditioned on ego-motion: predicting from KISS-ICP's poses, a standing sensor's window as
its newest scan, refusing `none`."""

from __future__ import annotations

import math
import os
import subprocess
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient

from pcpnet_ros.benchmarks.processes import predictor_process
from pcpnet_ros.metrics import chamfer_distance
from pcpnet_ros.odometry import kiss_icp_poses
from pcpnet_ros.odometry_process import POINT_STRIDE
from pcpnet_ros.range_image import KITTI_HDL64, project, reproject
from pcpnet_ros.ros import messages
from pcpnet_ros.ros.client import OUTPUT_QOS, ClientTimeoutError, PredictorClient
from pcpnet_ros.ros.ego_motion import odometry_message, pose_matrix, pose_of
from pcpnet_ros.ros.local_graph import spun_node

from predictor_command import predictor_command
from ros_harness import wait_for

PERIOD_NS = 100_000_000
STAMP0_NS = 1_000_000_000_000
ODOMETRY = "/pcpnet/odometry"


def _node_poses(scans: list[np.ndarray]) -> np.ndarray:
    """kiss_icp_poses of the points the node registers (every POINT_STRIDE-th of each scan)."""
    return kiss_icp_poses([scan[::POINT_STRIDE] for scan in scans])


class _Collector:
    """The predictor's client plus every pcpnet/odometry message it published."""

    def __init__(self, node: Node, log: Path) -> None:
        self.node, self.log = node, log
        self.client = PredictorClient(node, steps=[1])
        self._lock = threading.Lock()
        self._odometry: list[Odometry] = []
        node.create_subscription(Odometry, ODOMETRY, self._keep, OUTPUT_QOS)

    def _keep(self, message: Odometry) -> None:
        with self._lock:
            self._odometry.append(message)

    def odometry(self) -> list[Odometry]:
        with self._lock:
            return list(self._odometry)

    def send(self, points: np.ndarray, number: int) -> None:
        """Publish a scan stamped STAMP0 + number periods."""
        self.client.publish(points, STAMP0_NS + number * PERIOD_NS, "velodyne")

    def diagnostic(self, key: str) -> str | None:
        return self.client.diagnostics().get(key)

    def wait(self, condition: object, what: str, timeout: float = 60.0) -> None:
        assert callable(condition)
        assert wait_for(condition, timeout, 0.01), (
            f"{what}; diagnostics {self.client.diagnostics()}; the node's log:\n"
            f"{self.log.read_text()}"
        )


@contextmanager
def _predictor(model: Path, folder: Path, *parameters: str) -> Iterator[_Collector]:
    """The node as `ros2 run` starts it, in its own process, with `parameters` (name:=value)."""
    command = predictor_command(model, "semantics:=false", "diagnostics_period:=0.2", *parameters)
    log = folder / "predictor.log"
    with predictor_process(command, os.environ, log), spun_node("pcpnet_test_ego") as node:
        collector = _Collector(node, log)
        try:
            collector.client.wait_connected(120.0)
        except ClientTimeoutError as error:
            pytest.fail(f"{error}; its log:\n{log.read_text()}")
        yield collector


def _poses(messages_: list[Odometry]) -> np.ndarray:
    return np.stack([pose_of(message) for message in messages_])


def test_kiss_icp_poses_on_pcpnet_odometry_restart_after_a_failure_and_a_bag_loop(
    visible_model, kitti_sample_xyz, tmp_path
):
    """The poses published are kiss_icp_poses of the same scans (same code, one thread); a
    degenerate scan (every point within 3 m) is skipped and restarts window and odometry; a
    bag that loops (stamps back to the start) restarts them too, at the identity."""
    degenerate = kitti_sample_xyz[0][::10] * np.float32(0.02)
    # (scan, stamp number): the drive, a degenerate scan, the drive goes on, the bag loops
    plan = [(points, n) for n, points in enumerate(kitti_sample_xyz)]
    plan += [(degenerate, 10)] + [(kitti_sample_xyz[n], 10 + n) for n in range(1, 5)]
    plan += [(kitti_sample_xyz[n], n) for n in range(5)]
    with _predictor(visible_model, tmp_path) as node:
        published = 0
        for points, number in plan:
            node.send(points, number)
            if points is degenerate:
                node.wait(lambda: node.diagnostic("rejected_odometry_failed") == "1", "skipped")
            else:
                published += 1
                node.wait(lambda p=published: len(node.odometry()) == p, f"pose {published}")
        node.wait(lambda: node.diagnostic("odometry_published") == str(published), "counted")
        diagnostics = node.client.diagnostics()
        odometry = node.odometry()
    assert diagnostics["odometry_source"] == "kiss_icp"
    assert diagnostics["reset_stamp_backwards"] == "1"
    assert diagnostics["reset_odometry_failed"] == "1"
    assert diagnostics["odometry_failures"] == "1"
    assert float(diagnostics["odometry_ms"]) > 0
    stamps = [number for points, number in plan if points is not degenerate]
    assert [messages.nanoseconds(m.header.stamp) for m in odometry] == [
        STAMP0_NS + n * PERIOD_NS for n in stamps
    ]
    assert {(m.header.frame_id, m.child_frame_id) for m in odometry} == {
        ("pcpnet_odom", "velodyne")
    }
    assert all(m.pose.covariance[0] == -1.0 and m.twist.covariance[0] == -1.0 for m in odometry)
    poses = _poses(odometry)
    np.testing.assert_allclose(poses[:10], _node_poses(kitti_sample_xyz), rtol=0, atol=1e-9)
    np.testing.assert_allclose(poses[10:14], _node_poses(kitti_sample_xyz[1:5]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(poses[14:], poses[:5], rtol=0, atol=1e-9)
    for restart in (10, 14):
        np.testing.assert_allclose(poses[restart], np.eye(4), rtol=0, atol=1e-12)


def _yawed(x: float, y: float, yaw: float) -> np.ndarray:
    return pose_matrix((x, y, 0.0), (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))


def test_odometry_from_a_topic_is_matched_by_stamp_with_the_extrinsic(
    visible_model, kitti_sample_xyz, tmp_path
):
    """Odometry near each scan's stamp (within the tolerance) and a decoy between scans; some
    scans come before their odometry, some after; scan 5 has none and is skipped once the
    decoy after it shows that none is coming."""
    extrinsic = [0.8, -0.1, 1.7, 0.0, 0.0, math.sin(0.05), math.cos(0.05)]
    parameters = ("ego_motion:=odometry_topic", "odometry_topic:=/test/odom",
                  f"odometry_extrinsic:={extrinsic}")  # fmt: skip
    scans = [points[::10] for points in kitti_sample_xyz[:8]]
    with _predictor(visible_model, tmp_path, *parameters) as node:
        publisher = node.node.create_publisher(Odometry, "/test/odom", 100)
        node.wait(lambda: publisher.get_subscription_count() > 0, "odometry subscription")
        # until the node's side has matched this publisher too (discovery is not symmetric)
        warm_up = odometry_message(messages.stamp_ns(0), "odom", "base_link", np.eye(4))

        def matched() -> bool:
            publisher.publish(warm_up)
            return node.diagnostic("odometry_received") not in (None, "0")

        node.wait(matched, "odometry reaching the node")

        def odometry(number: int, offset_ns: int, pose: np.ndarray) -> None:
            """The robot's odometry (base_link in odom) near scan `number`'s stamp."""
            stamp = messages.stamp_ns(STAMP0_NS + number * PERIOD_NS + offset_ns)
            publisher.publish(odometry_message(stamp, "odom", "base_link", pose))

        truth = {n: _yawed(0.7 * n, 0.05 * n, 0.02 * n) for n in range(len(scans))}
        for number, points in enumerate(scans):
            if number == 5:
                node.send(points, number)
            elif number % 2 == 0:
                odometry(number, 2_000_000, truth[number])  # 2 ms late: within 5 ms
                node.send(points, number)
            else:
                node.send(points, number)  # waits for its odometry
                odometry(number, -3_000_000, truth[number])
            odometry(number, PERIOD_NS // 2, np.eye(4))  # a decoy halfway to the next scan
            # at the sensor's pace: the executor takes waiting clouds before waiting odometry
            if number == 5:
                node.wait(lambda: node.diagnostic("rejected_odometry_missing") == "1", "skipped")
            else:
                poses = number + (number < 5)
                node.wait(lambda p=poses: len(node.odometry()) == p, f"scan {number}'s pose")
        diagnostics = node.client.diagnostics()
        published = node.odometry()
    assert diagnostics["odometry_source"] == "odometry_topic"
    assert diagnostics["reset_odometry_failed"] == "1"
    kept = [n for n in range(len(scans)) if n != 5]
    assert [messages.nanoseconds(m.header.stamp) for m in published] == [
        STAMP0_NS + n * PERIOD_NS for n in kept
    ]
    assert {(m.header.frame_id, m.child_frame_id) for m in published} == {("odom", "velodyne")}
    expected = np.stack([truth[n] @ pose_matrix(extrinsic[:3], extrinsic[3:]) for n in kept])
    np.testing.assert_allclose(_poses(published), expected, rtol=0, atol=1e-9)


def test_no_ego_motion_publishes_no_odometry(visible_model, kitti_sample_xyz, tmp_path):
    with _predictor(visible_model, tmp_path, "ego_motion:=none") as node:
        for number, points in enumerate(kitti_sample_xyz[:5]):
            node.send(points[::10], number)
        node.client.wait_window(STAMP0_NS + 4 * PERIOD_NS, PERIOD_NS, 60.0)
        assert node.node.count_publishers(ODOMETRY) == 0
        assert node.diagnostic("odometry_source") == "none"
        assert node.odometry() == []


def test_a_model_that_needs_ego_motion_predicts_from_kiss_icp_poses(
    conditioned_model, kitti_sample_xyz, tmp_path
):
    with _predictor(conditioned_model, tmp_path) as node:
        for number, points in enumerate(kitti_sample_xyz[:5]):
            node.send(points, number)
        window = node.client.wait_window(STAMP0_NS + 4 * PERIOD_NS, PERIOD_NS, 120.0)
        node.wait(lambda: node.diagnostic("prior_ms") is not None, "the prior's timing")
        diagnostics = node.client.diagnostics()
    assert window[1].size > 1000  # the untrained network predicts its prior: the rigid world
    assert diagnostics["windows_failed"] == "0"
    assert diagnostics["odometry_published"] == "5"


def test_a_settled_track_s_windows_are_predicted_before_their_registration(
    conditioned_model, kitti_sample_xyz, tmp_path
):
    """Once four scans are registered in a row (GUESS_SCANS), each window is predicted from
    its newest scan's guessed pose while KISS-ICP registers it, and published once the
    registration confirms the guess: every window of the sample once, in order, each speculated."""
    with _predictor(conditioned_model, tmp_path) as node:
        node.client.keep = True
        ends = []
        for number, points in enumerate(kitti_sample_xyz):
            node.send(points, number)
            # each scan registered before the next is sent: none waits, so none is shed
            node.wait(lambda n=number: len(node.odometry()) == n + 1, f"pose {number}")
            if number >= 4:
                window = node.client.wait_window(STAMP0_NS + number * PERIOD_NS, PERIOD_NS, 120.0)
                ends.append(number)
                assert window[1].size > 1000, f"window {number}: an empty forecast"
        node.wait(lambda: node.diagnostic("windows_speculated") == "6", "six speculated windows")
        node.wait(lambda: node.diagnostic("windows_predicted") == "6", "six windows")
        diagnostics = node.client.diagnostics()
    assert ends == [4, 5, 6, 7, 8, 9]
    assert diagnostics["speculations_refuted"] == "0"
    assert diagnostics["windows_dropped"] == "0" and diagnostics["windows_failed"] == "0"
    assert diagnostics["odometry_published"] == "10"


def test_a_standing_sensor_s_window_is_predicted_as_its_newest_scan(
    conditioned_model, kitti_sample_xyz, tmp_path
):
    """One real scan five times (a sensor standing still: KISS-ICP's steps are 0 m): the
    window is counted standing and its t+1 cloud is that scan's pixels, not the network's.
    `standing_step` set to 0 at run time (from this process, over DDS) puts the network on the
    next window; a value out of its range is refused."""
    with _predictor(conditioned_model, tmp_path) as node:
        node.client.keep = True
        for number in range(5):
            node.send(kitti_sample_xyz[0], number)
        window = node.client.wait_window(STAMP0_NS + 4 * PERIOD_NS, PERIOD_NS, 120.0)
        node.wait(lambda: node.diagnostic("windows_standing") == "1", "the standing window")
        diagnostics = node.client.diagnostics()
        parameters = AsyncParameterClient(node.node, "pcpnet_predictor")
        assert parameters.wait_for_services(60.0)
        results = {}
        for value in (2.0, 0.0):  # out of 0-1 m, then the network on every window
            future = parameters.set_parameters([Parameter("standing_step", value=value)])
            node.wait(future.done, f"setting standing_step to {value}")
            results[value] = future.result().results[0].successful
        node.send(kitti_sample_xyz[0], 5)
        node.wait(lambda: node.diagnostic("windows_predicted") == "2", "the second window")
        node.wait(lambda: node.diagnostic("inference_ms") is not None, "the network's time")
        after = node.client.diagnostics()
    newest = reproject(project(kitti_sample_xyz[0], KITTI_HDL64).range, KITTI_HDL64)
    cloud = window[1].kept()
    assert len(cloud) == len(newest) > 10_000
    np.testing.assert_allclose(np.sort(cloud, axis=0), np.sort(newest, axis=0), atol=1e-5)
    assert diagnostics["windows_predicted"] == "1" and diagnostics["windows_failed"] == "0"
    assert "prior_ms" not in diagnostics and "inference_ms" not in diagnostics  # neither ran
    assert results == {2.0: False, 0.0: True}
    assert after["windows_standing"] == "1" and after["windows_failed"] == "0"
    assert "prior_ms" in after  # the second window ran the prior and the network


def _first_window(
    node: _Collector, scans: list[np.ndarray], poses: np.ndarray | None
) -> np.ndarray:
    """The t+1 cloud of the node's first window of `scans`, each sent after its odometry
    (`poses` on /test/odom, base_link = the cloud's frame) where given."""
    publisher = node.node.create_publisher(Odometry, "/test/odom", 100)
    if poses is not None:
        warm_up = odometry_message(messages.stamp_ns(0), "odom", "velodyne", np.eye(4))

        def matched() -> bool:
            publisher.publish(warm_up)
            return node.diagnostic("odometry_received") not in (None, "0")

        node.wait(matched, "odometry reaching the node")
    for number, points in enumerate(scans):
        if poses is not None:
            stamp = messages.stamp_ns(STAMP0_NS + number * PERIOD_NS)
            publisher.publish(odometry_message(stamp, "odom", "velodyne", poses[number]))
        node.send(points, number)
        node.wait(lambda n=number: len(node.odometry()) == n + 1, f"scan {number}'s pose")
    last_ns = STAMP0_NS + (len(scans) - 1) * PERIOD_NS
    return node.client.wait_window(last_ns, PERIOD_NS, 120.0)[1].kept()


def test_odometry_from_a_topic_and_from_kiss_icp_give_the_same_windows(
    conditioned_model, kitti_sample_xyz, tmp_path
):
    """The node fed KISS-ICP's poses of the scans on a topic predicts what it predicts with
    KISS-ICP inside: the same poses published, the same prior (the untrained conditioned
    model predicts its prior), the same cloud. (KISS-ICP's window waits for its registration:
    predicted at the guessed pose, it differs by the guess.)"""
    scans = kitti_sample_xyz[:5]
    poses = _node_poses(scans)
    clouds, published = [], []
    inside = ("kiss_icp_speculate:=false",)
    for parameters in [inside, ("ego_motion:=odometry_topic", "odometry_topic:=/test/odom")]:
        with _predictor(conditioned_model, tmp_path, *parameters) as node:
            node.client.keep = True
            clouds.append(_first_window(node, scans, None if parameters is inside else poses))
            published.append(_poses(node.odometry()))
    np.testing.assert_allclose(published[0], poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(published[1], poses, rtol=0, atol=1e-9)
    inside, topic = clouds
    assert len(inside) > 10_000
    assert abs(len(inside) - len(topic)) <= len(inside) // 1000  # pixel-edge rounding at most
    assert chamfer_distance(inside, topic) < 1e-4


def test_a_model_that_needs_ego_motion_refuses_none_at_start(conditioned_model):
    command = predictor_command(conditioned_model, "semantics:=false", "ego_motion:=none")
    result = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert str(conditioned_model) in lines[0]
    assert "'rigid_world'" in lines[0] and "ego_motion is 'none'" in lines[0]
