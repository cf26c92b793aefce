"""`replay`: publish a rosbag2 bag's messages on their topics at the recorded pace, as
`ros2 bag play` does, from a process of its own.

    replay BAG [--rate R] [--loop] [--topics T [T ...]] [--start S] [--duration D]
               [--wait-subscribers N] [--wait S]

The bag (MCAP or sqlite3, a bag folder or one storage file) is read with rosbags and every message
is published as the CDR bytes recorded, unchanged (header stamps included): message i leaves at
wall time t0 + (log_i - log_0) / rate, where log_0 is the log time of the first message played.
`--start` / `--duration` select the log times [bag start + S, bag start + S + D); `--loop` plays
the selection again right after its last message. Each topic is offered the QoS it was recorded
with (see `qos_profile`). A topic whose message type has no Python package here is skipped with a
warning, unless `--topics` names it (an error). The shipped Fast DDS large-data profile is loaded
(see `pcpnet_ros.ros.transport`), since the publishing side decides how large clouds travel.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any, cast

import rclpy
from rclpy.duration import Duration
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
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
from tqdm import tqdm

from pcpnet_ros.bags import messages
from pcpnet_ros.bags.errors import BagError
from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.ros.transport import use_large_data_profile

__all__ = [
    "DEFAULT_QOS",
    "Playback",
    "Selection",
    "main",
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

_ACK_TIMEOUT = Duration(seconds=5)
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


def _seconds_ns(text: str) -> int:
    """Non-negative decimal seconds as integer nanoseconds (exact to the ns)."""
    try:
        value = Decimal(text) * 10**9
    except InvalidOperation:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not value.is_finite() or value < 0:
        raise argparse.ArgumentTypeError(f"expected non-negative seconds, got {text!r}")
    return int(value)


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="replay",
        description="Publish a rosbag2 bag's messages on their topics at the recorded pace.",
    )
    parser.add_argument("bag", type=Path, metavar="BAG", help="rosbag2 bag folder or file")
    parser.add_argument("--rate", type=_positive, default=1.0, help="speed factor (default 1)")
    parser.add_argument("--loop", action="store_true", help="play the selection again and again")
    parser.add_argument("--topics", nargs="+", metavar="T", help="only these topics")
    parser.add_argument(
        "--start", type=_seconds_ns, default=0, metavar="S", help="seconds into the bag"
    )
    parser.add_argument(
        "--duration", type=_seconds_ns, metavar="D", help="seconds of bag time (default all)"
    )
    parser.add_argument(
        "--wait-subscribers",
        type=int,
        default=0,
        metavar="N",
        help="first wait until every topic played has N subscribers",
    )
    parser.add_argument(
        "--wait", type=float, default=10.0, metavar="S", help="for at most S seconds (default 10)"
    )
    return parser


def _wait(publishers: Iterable[Publisher], subscribers: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    waiting = list(publishers)
    while waiting and time.monotonic() < deadline:
        waiting = [p for p in waiting if p.get_subscription_count() < subscribers]
        time.sleep(0.01)
    for publisher in waiting:
        print(
            f"replay: {publisher.topic_name} has {publisher.get_subscription_count()} of "
            f"{subscribers} subscribers after {timeout} s; playing anyway",
            file=sys.stderr,
        )


def main(argv: list[str] | None = None) -> int:
    """Entry point: play, then print one summary line; returns the exit status (2 with one line
    on stderr on a bad bag or selection, 0 on Ctrl-C)."""
    args = _parser().parse_args(argv)
    try:
        reader = open_bag(args.bag)
    except PcpnetError as error:
        print(f"replay: error: {error}", file=sys.stderr)
        return 2
    try:
        return _replay(reader, args)
    except PcpnetError as error:
        print(f"replay: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
    finally:
        reader.close()


def _replay(reader: AnyReader, args: argparse.Namespace) -> int:
    selection = select(reader, args.topics, args.start, args.duration)
    for topic, msgtype in selection.skipped.items():
        print(f"replay: skipping {topic}: no Python package for {msgtype}", file=sys.stderr)
    use_large_data_profile()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("pcpnet_replay", start_parameter_services=False)
    # Ctrl-C stops the playback between two messages: a KeyboardInterrupt raised at any point
    # inside rclpy once left a loop that never ended (destroy_node waiting on a publisher)
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        publishers = {
            topic: node.create_publisher(cls, topic, qos)
            for topic, (cls, qos) in selection.topics.items()
        }
        _wait(publishers.values(), args.wait_subscribers, args.wait)
        whole = args.start == 0 and args.duration is None and not args.loop
        total = sum(c.msgcount for c in reader.connections if c.topic in publishers)
        with tqdm(total=total if whole else None, unit="msg", desc="replay", disable=None) as bar:
            playback = play(
                reader,
                selection,
                publishers,
                rate=args.rate,
                loop=args.loop,
                progress=bar.update,
                stop=stop,
            )
        if playback is None:  # Ctrl-C: no summary
            return 0
        for publisher in publishers.values():  # the last messages reach reliable subscribers
            publisher.wait_for_all_acked(_ACK_TIMEOUT)
    finally:
        signal.signal(signal.SIGINT, previous)
        node.destroy_node()
        rclpy.shutdown()
    print(
        f"replay: published {playback.published} messages on {', '.join(publishers)} in "
        f"{playback.seconds:.3f} s (at most {playback.late * 1e3:.1f} ms late)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
