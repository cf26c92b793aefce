"""Publishing a rosbag2 bag's messages on their topics at the recorded pace, as `ros2 bag play`
does (the `replay` command, cli/replay.py): message i leaves at wall time
t0 + (log_i - log_0) / rate, as the CDR bytes recorded (header stamps included), each topic
offered the QoS it was recorded with (`qos_profile`); a selection of topics and log times
(`select`), looping; a topic whose message type has no Python package here is skipped."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

from rclpy.duration import Duration
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import (
    Connection,
    ConnectionExtRosbag2,
    Qos,
    QosDurability,
    QosHistory,
    QosReliability,
)
from rosbags.rosbag2 import ReaderError
from rosidl_runtime_py.utilities import get_message

from pcpnet_ros.bags import messages
from pcpnet_ros.bags.errors import BagError

__all__ = [
    "ACK_TIMEOUT",
    "DEFAULT_QOS",
    "Playback",
    "Selection",
    "message_class",
    "open_bag",
    "play",
    "qos_profile",
    "select",
]

DEFAULT_QOS = QoSProfile(
    depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE
)
"""Offered for a topic recorded without QoS profiles: reliable, volatile, keep last 10."""

ACK_TIMEOUT = Duration(seconds=5)
"""How long the last reliable messages may take to be acknowledged before the player exits."""

_READ_ERRORS = (AnyReaderError, ReaderError, OSError, ValueError, KeyError)


def open_bag(path: Path) -> AnyReader:
    """The rosbag2 bag at `path`, opened; BagError naming it when it is missing, unreadable or a
    ROS 1 bag."""
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    try:
        reader = AnyReader([path], default_typestore=messages.TYPESTORE)
        reader.open()
    except _READ_ERRORS as error:
        raise BagError(f"{path}: cannot open as a rosbag2 bag ({error})") from None
    if not reader.is2:
        reader.close()
        raise BagError(f"{path}: a ROS 1 bag (replay plays rosbag2 bags)")
    return reader


def qos_profile(offered: Iterable[Qos]) -> QoSProfile:
    """The profile to offer for a topic recorded from publishers offering `offered`: reliable
    only if all were, transient local only if all were, keep all if any did, else keep last the
    largest depth; policies recorded as system default / unknown / best available, and an empty
    list, count as DEFAULT_QOS's. Deadline, lifespan and liveliness stay at the defaults."""
    reliable, transient, keep_all, depth = True, True, False, 0
    for profile in offered:
        reliable &= profile.reliability != QosReliability.BEST_EFFORT
        transient &= profile.durability == QosDurability.TRANSIENT_LOCAL
        keep_all |= profile.history == QosHistory.KEEP_ALL
        valid = profile.history == QosHistory.KEEP_LAST and profile.depth > 0
        depth = max(depth, profile.depth if valid else DEFAULT_QOS.depth)
    if depth == 0:  # nothing recorded
        return DEFAULT_QOS
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
    )


def message_class(msgtype: str) -> Any | None:
    """The rclpy message class of `msgtype` ("pkg/msg/Name"), or None when not installed."""
    try:
        return get_message(msgtype)
    except (ImportError, AttributeError, ValueError):
        return None


@dataclass(frozen=True)
class Selection:
    """What to play: per topic its rclpy message class and the QoS to offer, the topics of the
    bag skipped for want of a Python message package (topic -> type), and the log-time window
    [start_ns, stop_ns) (None: to the end), which holds at least one message of the topics."""

    topics: dict[str, tuple[Any, QoSProfile]]
    skipped: dict[str, str]
    start_ns: int
    stop_ns: int | None


def select(
    reader: AnyReader,
    topics: Sequence[str] | None = None,
    start_ns: int = 0,
    duration_ns: int | None = None,
) -> Selection:
    """The `topics` of the open bag `reader` (default all) logged from `start_ns` after its start
    for `duration_ns` (default to its end). BagError naming the bag when a topic named is not in
    it or has no message package, a topic has several types or is not CDR, or nothing is left."""
    path = reader.paths[0]
    by_topic: dict[str, list[Connection]] = {}
    for connection in reader.connections:
        by_topic.setdefault(connection.topic, []).append(connection)
    if topics is not None:
        if missing := sorted(set(topics) - by_topic.keys()):
            raise BagError(f"{path}: no topic {missing} (topics: {sorted(by_topic)})")
        by_topic = {topic: by_topic[topic] for topic in dict.fromkeys(topics)}
    chosen, skipped = {}, {}
    for topic, connections in by_topic.items():
        if len(types := sorted({c.msgtype for c in connections})) > 1:
            raise BagError(f"{path}: topic {topic} was recorded with several types {types}")
        extensions = [cast("ConnectionExtRosbag2", c.ext) for c in connections]
        if (encoding := extensions[0].serialization_format) != "cdr":
            raise BagError(f"{path}: topic {topic} is serialised as {encoding!r}, not CDR")
        if (cls := message_class(types[0])) is None:
            if topics is not None:
                raise BagError(f"{path}: topic {topic}: no Python package for {types[0]}")
            skipped[topic] = types[0]
            continue
        offered = [profile for ext in extensions for profile in ext.offered_qos_profiles]
        chosen[topic] = (cls, qos_profile(offered))
    start = reader.start_time + start_ns
    stop = None if duration_ns is None else start + duration_ns
    playable = [c for c in reader.connections if c.topic in chosen]
    try:
        empty = not playable or next(reader.messages(playable, start, stop), None) is None
    except _READ_ERRORS as error:
        raise BagError(f"{path}: cannot read ({error})") from None
    if empty:
        raise BagError(
            f"{path}: no message of {sorted(chosen)} logged {start_ns / 1e9} s after the bag's "
            f"start for {'ever' if duration_ns is None else f'{duration_ns / 1e9} s'} (the bag "
            f"lasts {(reader.end_time - reader.start_time) / 1e9} s; skipped {sorted(skipped)})"
        )
    return Selection(chosen, skipped, start, stop)


@dataclass(frozen=True)
class Playback:
    """What `play` did: messages published, wall seconds from the first to the last, and the
    largest delay of a message past its due time (s)."""

    published: int
    seconds: float
    late: float


def play(
    reader: AnyReader,
    selection: Selection,
    publishers: Mapping[str, Publisher],
    *,
    rate: float = 1.0,
    loop: bool = False,
    progress: Callable[[], None] | None = None,
    stop: threading.Event | None = None,
) -> Playback | None:
    """Publish the `selection` of the open bag `reader` with `publishers` (one per topic) at
    `rate` times the recorded pace (again and again with `loop`), calling `progress` after each
    message, until done or `stop` is set (then None); BagError when the bag cannot be read."""
    stop = stop or threading.Event()
    connections = [c for c in reader.connections if c.topic in selection.topics]
    window = (selection.start_ns, selection.stop_ns)
    published, late, t0, first_ns, offset_ns, last_ns = 0, 0.0, 0.0, 0, 0, 0
    while True:
        try:
            for connection, log_ns, raw in reader.messages(connections, *window):
                if published == 0:
                    t0, first_ns = time.monotonic(), log_ns
                last_ns = offset_ns + log_ns - first_ns
                due = t0 + last_ns / 1e9 / rate
                if (wait := due - time.monotonic()) > 0:
                    stop.wait(wait)
                if stop.is_set():
                    return None
                late = max(late, time.monotonic() - due)
                publishers[connection.topic].publish(bytes(raw))
                published += 1
                if progress is not None:
                    progress()
        except _READ_ERRORS as error:
            raise BagError(f"{reader.paths[0]}: cannot read ({error})") from None
        if not loop:
            return Playback(published, time.monotonic() - t0, late)
        offset_ns = last_ns  # the next pass starts where this one ended
