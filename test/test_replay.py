"""replay: a bag's messages published from a process of its own, received here over real DDS: every
message, byte for byte, at the recorded pace (times --rate), with the recorded QoS; topic and
time-window selection, --loop, Ctrl-C, and bad bags or selections that give one line and exit 2."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
from collections import defaultdict
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability, QosHistory, QosReliability
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header, String

from pcpnet_ros.bags import messages
from pcpnet_ros.cli import replay as replay_cli
from pcpnet_ros.kitti_to_bag import CLOUD_TOPIC, kitti_to_bag, qos
from pcpnet_ros.ros import replay
from pcpnet_ros.ros.client import wait_for
from pcpnet_ros.ros.local_graph import spun_node

BASE_NS = 1_600_000_000_000_000_000
MS = 1_000_000
RELIABLE = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
BEST_EFFORT = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
CHATTER = [100 * MS * i for i in range(10)]
"""Log times (after BASE_NS) of the synthetic bag's topics."""
ODOM = [50 * MS + 200 * MS * i for i in range(5)]
PLAIN = [150 * MS, 550 * MS]
TF = [300 * MS]


@pytest.fixture(scope="module")
def sample_bag(shared_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real ten-scan sample as an MCAP bag: 10 clouds at 10 Hz, reliable keep-last 10."""
    bag = tmp_path_factory.mktemp("replay") / "sample"
    kitti_to_bag(shared_dir / "data/kitti_sample/sequences/91", bag)
    return bag


@pytest.fixture(scope="module")
def synthetic_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A sqlite3 bag: /chatter (reliable, transient local, keep last 3), /odom (recorded from a
    reliable and a best-effort publisher), /plain (no QoS recorded) and /tf (tf2_msgs, which has
    no Python package here), at the log times above."""
    bag = tmp_path_factory.mktemp("replay") / "synthetic"
    store = messages.TYPESTORE
    string, header = store.types["std_msgs/msg/String"], messages.header
    latched = qos(3)._replace(durability=QosDurability.TRANSIENT_LOCAL)
    lossy = qos(5)._replace(reliability=QosReliability.BEST_EFFORT)
    pose = np.eye(4)
    topics: list[tuple[str, str, list[Any], list[int], Any]] = [
        ("/chatter", "std_msgs/msg/String", [latched], CHATTER, lambda t: string(data=f"m{t}")),
        (
            "/odom",
            messages.ODOMETRY,
            [qos(10), lossy],
            ODOM,
            lambda t: messages.odometry(t, "odom", "base", pose),
        ),
        ("/plain", "std_msgs/msg/Header", [], PLAIN, lambda t: header(t, "plain")),
        ("/tf", messages.TF, [qos(100)], TF, lambda t: messages.transforms(t, "a", "b", pose)),
    ]
    with Writer(bag, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        records = []
        for topic, msgtype, offered, times, build in topics:
            connection = writer.add_connection(
                topic, msgtype, typestore=store, offered_qos_profiles=offered
            )
            records += [(BASE_NS + t, connection, build(BASE_NS + t)) for t in times]
        for log_ns, connection, message in sorted(records, key=lambda r: r[0]):
            writer.write(connection, log_ns, store.serialize_cdr(message, connection.msgtype))
    return bag


def _padded(raw: bytes | memoryview) -> bytes:
    """`raw` with zeros to a multiple of 4 bytes, as a message may arrive: an RTPS DATA submessage
    pads its serialised payload (a fragmented one does not), and the padding is not removed."""
    return bytes(raw) + bytes(-len(raw) % 4)


def _recorded(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Log time (ns after the bag's start) and padded raw CDR of every message, per topic."""
    found: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
    with AnyReader([bag], default_typestore=messages.TYPESTORE) as reader:
        for connection, log_ns, raw in reader.messages():
            found[connection.topic].append((log_ns - reader.start_time, _padded(raw)))
    return found


class Listener:
    """Raw messages (padded) received per topic, with the time the replay published each (the
    DDS source timestamp, s): the player's pace, however late this process takes them."""

    def __init__(self, node: Node) -> None:
        self.node = node
        self._lock = threading.Lock()
        self._received: dict[str, list[tuple[float, bytes]]] = defaultdict(list)

    def keep(self, topic: str, raw: bytes, info: Mapping[str, int]) -> None:
        with self._lock:
            self._received[topic].append((info["source_timestamp"] / 1e9, _padded(raw)))

    def count(self) -> int:
        """Messages received on every topic together."""
        with self._lock:
            return sum(len(messages) for messages in self._received.values())

    def received(self, topic: str) -> list[tuple[float, bytes]]:
        with self._lock:
            return list(self._received[topic])


@contextmanager
def listening(subscriptions: Mapping[str, tuple[type, QoSProfile]]) -> Iterator[Listener]:
    """A node in a DDS context of its own, spun by a thread, subscribed (raw) to each topic."""
    with spun_node("replay_test_listener") as node:
        listener = Listener(node)
        for topic, (message_type, profile) in subscriptions.items():
            node.create_subscription(
                message_type,
                topic,
                lambda raw, info, t=topic: listener.keep(t, raw, info),
                profile,
                raw=True,
            )
        yield listener


@contextmanager
def replaying(bag: Path, *arguments: str) -> Iterator[subprocess.Popen[str]]:
    """`replay BAG ...` in a process of its own, playing once every topic has our subscriber;
    killed if still running afterwards."""
    command = [sys.executable, "-m", "pcpnet_ros.cli.replay", str(bag), "--wait-subscribers", "1"]
    with subprocess.Popen(
        [*command, *arguments], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    ) as process:
        try:
            yield process
        finally:
            if process.poll() is None:
                process.kill()


def _finish(process: subprocess.Popen[str], timeout: float = 120.0) -> tuple[str, str]:
    out, err = process.communicate(timeout=timeout)
    assert process.returncode == 0, err
    return out, err


@pytest.mark.parametrize("rate", [1.0, 4.0])
def test_every_cloud_arrives_byte_for_byte_at_the_recorded_pace(
    sample_bag: Path, rate: float
) -> None:
    clouds = _recorded(sample_bag)[CLOUD_TOPIC]
    with listening({CLOUD_TOPIC: (PointCloud2, RELIABLE)}) as listener:
        with replaying(sample_bag, "--rate", str(rate)) as process:
            out, _ = _finish(process)
        assert wait_for(lambda: len(listener.received(CLOUD_TOPIC)) >= len(clouds), 60.0)
        received = listener.received(CLOUD_TOPIC)
    assert [raw for _, raw in received] == [raw for _, raw in clouds]
    summary = re.fullmatch(
        rf"replay: published 10 messages on {CLOUD_TOPIC} in (\S+) s \(at most (\S+) ms late\)\n",
        out,
    )
    assert summary is not None, out
    # never faster than the recorded pace (a slower, loaded machine may only be later)
    assert float(summary[1]) >= 0.9 / rate - 1e-3
    published = np.array([t for t, _ in received])
    expected = np.array([log_ns for log_ns, _ in clouds]) / 1e9 / rate
    error = (published - published[0]) - (expected - expected[0])
    spread = f"{error.min() * 1e3:.1f} to {error.max() * 1e3:.1f} ms"
    print(f"rate {rate}: {out.strip()}; published off the recorded pace by {spread}")


def test_topics_start_and_duration_select_the_messages(synthetic_bag: Path) -> None:
    recorded = _recorded(synthetic_bag)
    subscriptions = {"/chatter": (String, RELIABLE), "/plain": (Header, RELIABLE)}
    subscriptions["/odom"] = (Odometry, BEST_EFFORT)
    arguments = ["--topics", "/chatter", "/plain", "--start", "0.1", "--duration", "0.45"]
    with listening(subscriptions) as listener:
        with replaying(synthetic_bag, *arguments) as process:
            assert wait_for(lambda: listener.node.get_publishers_info_by_topic("/chatter"), 10.0)
            assert listener.node.get_publishers_info_by_topic("/odom") == []
            out, err = _finish(process)
        # the player has exited after its reliable messages were acknowledged, and says how many
        # it published: once that many arrived, no other can come
        published = re.search(r"published (\d+) messages", out)
        assert published is not None, out
        assert wait_for(lambda: listener.count() >= int(published[1]), 60.0)
        received = {topic: [raw for _, raw in listener.received(topic)] for topic in subscriptions}
    window = range(100 * MS, 550 * MS)
    for topic in ("/chatter", "/plain"):
        assert received[topic] == [raw for t, raw in recorded[topic] if t in window], topic
    assert len(received["/chatter"]) == 5 and len(received["/plain"]) == 1
    assert received["/odom"] == []
    assert "published 6 messages on /chatter, /plain" in out and err == ""


def test_loop_plays_again_with_the_recorded_qos_until_ctrl_c(synthetic_bag: Path) -> None:
    recorded = _recorded(synthetic_bag)
    subscriptions = {
        "/chatter": (String, RELIABLE),
        "/odom": (Odometry, BEST_EFFORT),
        "/plain": (Header, RELIABLE),
    }
    with listening(subscriptions) as listener:
        with replaying(synthetic_bag, "--loop", "--rate", "2") as process:
            assert wait_for(lambda: len(listener.received("/chatter")) >= 25, 60.0)
            offered = {
                topic: [
                    info.qos_profile for info in listener.node.get_publishers_info_by_topic(topic)
                ]
                for topic in [*subscriptions, "/tf"]
            }
            process.send_signal(signal.SIGINT)
            out, err = _finish(process)  # a stop happens; how soon depends on the machine's load
        chatter = listener.received("/chatter")
    policies = {
        topic: [(p.reliability, p.durability) for p in profiles]
        for topic, profiles in offered.items()
    }
    assert policies == {
        "/chatter": [(ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)],
        "/odom": [(ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE)],
        "/plain": [(ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)],
        "/tf": [],
    }
    once = [raw for _, raw in recorded["/chatter"]]
    assert [raw for _, raw in chatter[:20]] == once + once
    # the bag lasts 0.9 s at rate 2: laps of 0.45 s; printed, not asserted (a message published
    # late on a loaded machine shortens the lap measured from it: the pace is benchmark matter)
    lap = chatter[20][0] - chatter[10][0]
    print(f"loop lap {lap * 1e3:.1f} ms (0.45 s expected)")
    assert out == ""  # interrupted: no summary, and no traceback
    assert err == "replay: skipping /tf: no Python package for tf2_msgs/msg/TFMessage\n"


def test_qos_profile_follows_the_recorded_offers() -> None:
    latched = qos(3)._replace(durability=QosDurability.TRANSIENT_LOCAL)
    lossy = qos(20)._replace(reliability=QosReliability.BEST_EFFORT)
    unknown = qos(0)._replace(history=QosHistory.UNKNOWN, reliability=QosReliability.UNKNOWN)

    def policies(profile: QoSProfile) -> tuple[Any, ...]:
        return profile.history, profile.depth, profile.reliability, profile.durability

    keep_last, keep_all = HistoryPolicy.KEEP_LAST, HistoryPolicy.KEEP_ALL
    reliable, best_effort = ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT
    volatile, transient = DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL
    assert policies(replay.qos_profile([])) == (keep_last, 10, reliable, volatile)
    assert policies(replay.qos_profile([latched])) == (keep_last, 3, reliable, transient)
    assert policies(replay.qos_profile([latched, lossy])) == (keep_last, 20, best_effort, volatile)
    assert policies(replay.qos_profile([unknown])) == (keep_last, 10, reliable, volatile)
    every = qos(1)._replace(history=QosHistory.KEEP_ALL)
    assert policies(replay.qos_profile([every, latched]))[:2] == (keep_all, 10)


def _ros1_bag(folder: Path) -> Path:
    path = folder / "old.bag"
    with Writer1(path) as writer:
        writer.add_connection(
            "/c", "std_msgs/msg/String", typestore=get_typestore(Stores.ROS1_NOETIC)
        )
    return path


@pytest.mark.parametrize(
    ("arguments", "culprit", "message"),
    [
        (["{tmp}/nowhere"], "{tmp}/nowhere", "no such bag"),
        (["{tmp}/junk.mcap"], "{tmp}/junk.mcap", "cannot open as a rosbag2 bag"),
        (["{tmp}"], "{tmp}", "cannot open as a rosbag2 bag"),
        (["{ros1}"], "{ros1}", "a ROS 1 bag"),
        (["{bag}", "--topics", "/chatter", "/nope"], "{bag}", "no topic ['/nope']"),
        (["{bag}", "--topics", "/tf"], "{bag}", "no Python package for tf2_msgs/msg/TFMessage"),
        (["{bag}", "--start", "5"], "{bag}", "no message of ['/chatter', '/odom', '/plain']"),
        (["{bag}", "--start", "0.16", "--duration", "0.1", "--topics", "/plain"], "{bag}", "0.1 s"),
    ],
)
def test_bad_bags_and_selections_give_one_line_and_exit_2(
    synthetic_bag: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    arguments: list[str],
    culprit: str,
    message: str,
) -> None:
    (tmp_path / "junk.mcap").write_bytes(b"not a bag")
    names = {"tmp": tmp_path, "bag": synthetic_bag, "ros1": _ros1_bag(tmp_path)}
    assert replay_cli.main([a.format(**names) for a in arguments]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith("replay: error: "), err
    assert culprit.format(**names) in err and message in err, err


@pytest.mark.parametrize("arguments", [["--rate", "0"], ["--rate", "x"], ["--start", "-1"]])
def test_bad_arguments_exit_2(
    synthetic_bag: Path, capsys: pytest.CaptureFixture[str], arguments: list[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        replay_cli.main([str(synthetic_bag), *arguments])
    assert exit_info.value.code == 2
    assert arguments[0] in capsys.readouterr().err
