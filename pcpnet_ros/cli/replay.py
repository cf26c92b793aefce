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
from collections.abc import Iterable
from decimal import Decimal, InvalidOperation
from pathlib import Path

import rclpy
from rclpy.publisher import Publisher
from rclpy.signals import SignalHandlerOptions
from rosbags.highlevel import AnyReader
from tqdm import tqdm

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.ros.replay import ACK_TIMEOUT, open_bag, play, select
from pcpnet_ros.ros.transport import use_large_data_profile

__all__ = ["main"]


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
            publisher.wait_for_all_acked(ACK_TIMEOUT)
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
