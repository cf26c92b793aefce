"""The installed `predictor` as users start it: `ros2 run` from the colcon install, its parameters
through the real `ros2 param`, its logs, start-up errors and Ctrl-C."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image, PointCloud2, PointField

from pcpnet_ros.ros import messages
from pcpnet_ros.ros.client import OUTPUT_QOS
from pcpnet_ros.ros.local_graph import spun_node

from ros2_cli import Started, ros2, ros2_param, start, wait_for_node
from ros_harness import wait_for

REPO = Path(__file__).resolve().parents[1]
NODE = "/pcpnet_predictor"
RCLPY_READ_ONLY = ("start_type_description_service", "qos_overrides.")


def _run_predictor(environment: dict[str, str], *arguments: str) -> Started:
    node = start(["run", "pcpnet_ros", "predictor", "--ros-args", *arguments], environment)
    if not (node.wait_for_line("listening on", 60) and wait_for_node(NODE, environment)):
        node.kill()
        pytest.fail(f"the predictor did not come up:\n{node.output()}")
    return node


@pytest.mark.parametrize(
    ("arguments", "names"),
    [
        (["-p", "stamp_mode:=tomorrow"], "stamp_mode"),
        (["-p", "scan_period:=7.0"], "scan_period"),
        (["-p", "scan_period:=0.001"], "scan_period"),
        (["-p", "device:=cuda:3"], "CUDA"),
        (["-p", "model_path:=/nonexistent/model.pt"], "model_path"),
        (["-p", "precision:=fp8"], "precision"),
        (["-p", "input_topic:=bad topic!"], "input_topic 'bad topic!' is not a valid topic name"),
        # valid as given, invalid once expanded: refused before the models load
        (["-p", "input_topic:=/a//b"], "input_topic '/a//b' is not a valid topic name"),
        (["-p", "ego_motion:=gps"], "ego_motion must be one of"),
        (["-p", "semantic_encoding:=16UC"], "semantic_encoding must be one of"),
        (["-p", "odometry_extrinsic:=[1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.0]"], "odometry_extrinsic"),
    ],
)
def test_bad_parameters_stop_the_node_with_one_line_naming_them(
    visible_model, ros2_environment, arguments, names
):
    result = ros2(
        ["run", "pcpnet_ros", "predictor", "--ros-args", "-p", f"model_path:={visible_model}",
         *arguments],
        ros2_environment,
    )  # fmt: skip
    assert result.returncode == 2, result.stdout + result.stderr
    assert names in result.stderr
    assert "Traceback" not in result.stderr + result.stdout
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


def test_params_file_applies_and_ctrl_c_while_the_network_labels_stops_cleanly(
    visible_model, ros2_environment, kitti_sample_xyz, tmp_path
):
    """The shipped parameter file (semantics on, the packaged segmentation network), a label
    subscriber so every window is labelled, scans coming faster than labelling: Ctrl-C lands
    while the network labels. The worker is joined before the context goes: exit 0, no ERROR
    for a publish after shutdown, no abort of a C++ thread left running at exit."""
    settings = yaml.safe_load((REPO / "config" / "predictor.yaml").read_text())
    parameters = settings["pcpnet_predictor"]["ros__parameters"]
    parameters.update(model_path=str(visible_model), stamp_mode="input", input_topic="/fuzz/points")
    params_file = tmp_path / "predictor.yaml"
    params_file.write_text(yaml.safe_dump(settings))
    node = _run_predictor(ros2_environment, "--params-file", str(params_file))
    try:
        for name, value in [("stamp_mode", "input"), ("input_topic", "/fuzz/points")]:
            result = ros2_param("get", [NODE, name], ros2_environment)
            assert result.stdout.strip() == f"String value is: {value}", result.stderr
        with spun_node("pcpnet_test_client") as client:
            labels: list[Image] = []
            client.create_subscription(Image, "/pcpnet/future_labels_t1", labels.append, OUTPUT_QOS)
            publisher = client.create_publisher(
                PointCloud2, "/fuzz/points", qos_profile_sensor_data
            )
            assert wait_for(lambda: publisher.get_subscription_count() > 0, 10.0)
            number = 0

            def send() -> None:
                nonlocal number
                header = messages.header("velodyne", 0.1 * number)
                publisher.publish(messages.cloud(header, kitti_sample_xyz[number % 5]))
                number += 1

            # until a labelled window arrives (the network runs), then keep windows coming
            assert wait_for(lambda: bool(send() or labels), 120.0, step=0.1), node.output()
            for _ in range(10):
                send()
                time.sleep(0.05)
            node.interrupt(timeout=60)
    finally:
        node.kill()
    output = node.output()
    assert node.process.returncode == 0, output
    for text in ("Traceback", "prediction failed", "terminate called", "context is invalid"):
        assert text not in output, output


def test_ros2_param_set_dump_and_load_round_trip(visible_model, ros2_environment, tmp_path):
    with _run_predictor(ros2_environment, "-p", f"model_path:={visible_model}") as node:
        result = ros2_param("set", [NODE, "use_sim_time", "true"], ros2_environment)
        assert result.returncode == 0 and "Set parameter successful" in result.stdout, (
            result.stdout + result.stderr
        )
        result = ros2_param("set", [NODE, "model_path", "/tmp/other.pt"], ros2_environment)
        assert "model_path: fixed once the node runs" in result.stdout + result.stderr
        result = ros2_param("set", [NODE, "max_gap_factor", "2.5"], ros2_environment)
        assert "Set parameter successful" in result.stdout, result.stdout + result.stderr

        dump = ros2_param("dump", [NODE], ros2_environment)
        assert dump.returncode == 0, dump.stderr
        dumped = yaml.safe_load(dump.stdout)[NODE]["ros__parameters"]
        assert dumped["use_sim_time"] is True
        assert dumped["max_gap_factor"] == 2.5
        assert dumped["model_path"] == str(visible_model)
        dump_file = tmp_path / "dump.yaml"
        dump_file.write_text(dump.stdout)

        ros2_param("set", [NODE, "max_gap_factor", "4.0"], ros2_environment)
        loaded = ros2_param("load", [NODE, str(dump_file)], ros2_environment)
        assert loaded.returncode == 0, loaded.stderr
        failed = [line for line in loaded.stderr.splitlines() if "failed" in line]
        assert all(any(name in line for name in RCLPY_READ_ONLY) for line in failed), (
            loaded.stderr  # rclpy's own read-only parameters fail to load on every rclpy node
        )
        for name in ("model_path", "max_gap_factor", "use_sim_time", "input_topic"):
            assert f"Set parameter {name} successful" in loaded.stdout, loaded.stdout
        result = ros2_param("get", [NODE, "max_gap_factor"], ros2_environment)
        assert result.stdout.strip() == "Double value is: 2.5"
    assert node.process.returncode == 0, node.output()
    # the dump is a parameter file the node starts with, too
    with _run_predictor(ros2_environment, "--params-file", str(dump_file)) as restarted:
        result = ros2_param("get", [NODE, "max_gap_factor"], ros2_environment)
        assert result.stdout.strip() == "Double value is: 2.5"
    assert restarted.process.returncode == 0, restarted.output()


@pytest.mark.parametrize("node_key", ["pcpnet_predictor", "/**"])
def test_input_topic_override_wins_however_the_params_file_names_the_node(
    visible_model, ros2_environment, tmp_path, node_key
):
    """What the launch file passes: the user's file, then `-p` overrides (a `/**` override file
    would lose against a file that names the node)."""
    users = tmp_path / "users.yaml"
    users.write_text(yaml.safe_dump({node_key: {"ros__parameters": {"input_topic": "/theirs"}}}))
    with _run_predictor(
        ros2_environment, "--params-file", str(users), "-p", f"model_path:={visible_model}",
        "-p", "input_topic:=/ours",
    ) as node:  # fmt: skip
        assert "listening on /ours" in node.output()


def _lines(node: Started, text: str) -> list[str]:
    return [line for line in node.output().splitlines() if text in line]


def _cloud(fields: list[PointField], data: bytes, width: int, point_step: int) -> PointCloud2:
    return PointCloud2(
        height=1, width=width, fields=fields, is_bigendian=False, point_step=point_step,
        row_step=width * point_step, data=data, is_dense=True,
    )  # fmt: skip


def _until_the_node_receives(
    client: Node, publisher: Any, points: np.ndarray, frame_id: str
) -> None:
    """Publish clouds of `frame_id` (stamps 1, 2, ... ns) until the node's diagnostics count one
    received: the node's side has matched this publisher too, so no later sample is lost to
    discovery (matching is not symmetric in time, and best effort drops what comes before)."""
    received: list[int] = []

    def keep(message: DiagnosticArray) -> None:
        values = {kv.key: kv.value for kv in message.status[0].values}
        received.append(int(values.get("scans_received", "0")))

    subscription = client.create_subscription(DiagnosticArray, "/diagnostics", keep, 10)
    for stamp_ns in range(1, 300):
        publisher.publish(messages.cloud(messages.header_ns(frame_id, stamp_ns), points))
        if wait_for(lambda: bool(received) and received[-1] > 0, 0.5):
            break
    client.destroy_subscription(subscription)
    assert received and received[-1] > 0, "the node never received a cloud"


def test_every_rejection_reason_and_every_reset_is_logged(
    visible_model, ros2_environment, kitti_sample_xyz
):
    """One warning per cause per period (here 1 s), repeats counted into a later line: a
    malformed cloud hides neither the empty one that follows nor a malformed one of another
    kind, a second frame change inside the period is reported by the timer."""
    xyz = [PointField(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
    unknown = [PointField(name=n, offset=4 * i, datatype=42, count=1) for i, n in enumerate("xyz")]
    nan = np.full((100, 3), np.nan, np.float32).tobytes()
    arguments = ["-p", f"model_path:={visible_model}", "-p", "warning_period:=1.0",
                 "-p", "diagnostics_period:=0.2"]  # fmt: skip
    with _run_predictor(ros2_environment, *arguments) as node, spun_node("pcpnet_logs") as client:
        publisher = client.create_publisher(
            PointCloud2, "/kitti/velo/pointcloud", qos_profile_sensor_data
        )
        assert wait_for(lambda: publisher.get_subscription_count() > 0, 10.0)
        _until_the_node_receives(client, publisher, kitti_sample_xyz[0], "a")
        bad = [
            _cloud(xyz, b"", 0, 12),
            _cloud(xyz, nan, 100, 12),
            _cloud(unknown, nan, 100, 12),
            _cloud(xyz, nan[:600], 100, 12),
        ]
        for message in bad:
            publisher.publish(message)
            time.sleep(0.1)
        stamps_and_frames = [(0.05, "a"), (0.1, "b"), (0.2, "c"), (0.3, "c"), (0.3, "c")]
        for stamp, frame in stamps_and_frames:
            publisher.publish(messages.cloud(messages.header(frame, stamp), kitti_sample_xyz[0]))
            time.sleep(0.1)
        for reason in ("empty", "no_valid_points", "malformed"):
            assert node.wait_for_line(f"rejected a cloud ({reason})", 10), node.output()
        assert node.wait_for_line("window reset: frame_id changed", 10)
        assert node.wait_for_line("dropped a duplicate scan", 10), node.output()
        # the folded repeats, reported by the diagnostics timer once the period passed
        assert node.wait_for_line("frame_id changed [1 like this in the last", 10)
        # two malformed kinds are two causes: each logged at once, neither folded into the other
        assert wait_for(lambda: len(_lines(node, "(malformed)")) == 2, 10), node.output()
        malformed = _lines(node, "(malformed)")
        assert any("unknown datatype" in line for line in malformed), malformed
        assert any("data holds 600 bytes" in line for line in malformed), malformed
        assert not any("like this" in line for line in malformed), malformed


def test_a_second_predictor_in_a_namespace_does_not_collide(visible_model, ros2_environment):
    model = ["-p", f"model_path:={visible_model}"]
    with (
        _run_predictor(ros2_environment, *model),
        start(["run", "pcpnet_ros", "predictor", "--ros-args", "-r", "__ns:=/left", *model],
              ros2_environment) as left,
    ):  # fmt: skip
        assert left.wait_for_line("listening on /kitti/velo/pointcloud", 60), left.output()
        assert wait_for_node("/left/pcpnet_predictor", ros2_environment)
        topics = ros2(["topic", "list"], ros2_environment).stdout.split()
    for k in range(1, 6):
        assert f"/pcpnet/future_cloud_t{k}" in topics
        assert f"/left/pcpnet/future_cloud_t{k}" in topics
        assert f"/left/pcpnet/future_range_t{k}" in topics


def test_lost_halves_bursts_and_a_rejected_scan_leave_the_period_where_it_belongs(
    visible_model, ros2_environment, kitti_sample_xyz
):
    """The estimated period across processes: 10 Hz, then every other scan lost (the period is
    kept and the doubted spacing warned about), a burst 5 ms apart, 10 Hz again (predicting
    again, no scan counted lost but those the transport lost), and a rejected cloud (a reset of
    its own, not loss)."""
    points = kitti_sample_xyz[0][::10]
    arguments = ["-p", f"model_path:={visible_model}", "-p", "semantics:=false",
                 "-p", "diagnostics_period:=0.2", "-p", "warning_period:=0.5"]  # fmt: skip
    diagnostics: list[dict[str, str]] = []
    stamps: list[int] = []
    period, stamp = 100_000_000, 1_000_000_000_000

    def keep(message: DiagnosticArray) -> None:
        diagnostics.append({kv.key: kv.value for kv in message.status[0].values})

    def keep_stamp(message: PointCloud2) -> None:
        stamps.append(messages.nanoseconds(message.header.stamp))

    with _run_predictor(ros2_environment, *arguments) as node, spun_node("pcpnet_period") as client:
        client.create_subscription(DiagnosticArray, "/diagnostics", keep, 10)
        client.create_subscription(PointCloud2, "/pcpnet/future_cloud_t1", keep_stamp, OUTPUT_QOS)
        publisher = client.create_publisher(
            PointCloud2, "/kitti/velo/pointcloud", qos_profile_sensor_data
        )
        assert wait_for(lambda: publisher.get_subscription_count() > 0, 10.0)
        sent = 0

        def send(spacing: int, count: int, cloud: np.ndarray = points) -> None:
            nonlocal stamp, sent
            for _ in range(count):
                stamp += spacing
                publisher.publish(messages.cloud(messages.header_ns("velodyne", stamp), cloud))
                sent += 1
                time.sleep(0.03)

        def settled() -> dict[str, str]:
            """The diagnostics once the node has had every scan it will get, two ticks later."""
            wait_for(
                lambda: bool(diagnostics) and int(diagnostics[-1]["scans_received"]) >= sent, 20
            )
            ticks = len(diagnostics)
            assert wait_for(lambda: len(diagnostics) >= ticks + 2, 10.0)
            return diagnostics[-1]

        send(period, 20)
        steady = settled()
        assert steady["scan_period_s"] == "0.1"
        send(2 * period, 20)  # every other scan lost
        halved = settled()
        assert halved["scan_period_s"] == "0.1"  # kept, not flipped to 0.2
        assert halved["scan_spacing_doubted_s"] == "0.2"
        assert node.wait_for_line("every recent scan spacing is 200 ms, 2.0 x", 10), node.output()
        before = halved
        send(5_000_000, 30)  # a burst
        send(period, 20)  # and 10 Hz again
        after = settled()
        assert after["scan_period_s"] == "0.1" and after["scan_spacing_doubted_s"] == "0.0"
        transport = (sent - int(after["scans_received"])) - (
            sent - 50 - int(before["scans_received"])
        )
        assert int(after["scans_lost"]) - int(before["scans_lost"]) <= max(0, transport)
        # predicting again at 10 Hz: the newest windows' clouds arrive once the worker is through
        recent = stamp - 10 * period
        assert wait_for(lambda: any(s > recent for s in stamps), 30), (stamps[-5:], after)
        send(period, 1, np.zeros((0, 3), np.float32))  # rejected: empty
        send(period, 10)
        rejected = settled()
        assert rejected["reset_scan_rejected"] == "1"
        assert node.wait_for_line("window reset: a scan of the stream was rejected", 10)
        assert int(rejected["scans_lost"]) <= int(after["scans_lost"]) + (
            sent - int(rejected["scans_received"])
        )
