"""Publish a KITTI-layout drive as PointCloud2 at a fixed rate from a process of its own, as a
LiDAR driver does: what the cross-process tests and `benchmark node --processes` feed the node.

    python -m pcpnet_ros.ros.scan_player SEQUENCE_DIR --rate 10 --scans 100 [--drop-every 3]

Stamps are exact: `--stamp0-ns + i * period` for scan i (the drive's scans repeat in a loop with
stamps that keep increasing). `--drop-every K` skips every K-th scan (i % K == K - 1) to imitate
a lossy link. `--log FILE` writes a JSON record of what was sent and when (wall clock, ns).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.ros import messages
from pcpnet_ros.ros.topics import DEFAULT_TOPIC
from pcpnet_ros.ros.transport import use_large_data_profile
from pcpnet_ros.sources.kitti import KittiSequence

__all__ = ["dropped", "main"]


def dropped(index: int, drop_every: int) -> bool:
    """Whether scan `index` is skipped when every `drop_every`-th scan is (0: none)."""
    return drop_every > 0 and index % drop_every == drop_every - 1


def _arguments(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sequence", type=Path, help="a KITTI sequence folder (…/sequences/NN)")
    parser.add_argument("--rate", type=float, default=10.0, help="scans per second")
    parser.add_argument("--scans", type=int, default=100, help="how many stamps to send")
    parser.add_argument("--drop-every", type=int, default=0, help="skip every K-th scan")
    parser.add_argument("--topic", default=DEFAULT_TOPIC)
    parser.add_argument("--frame-id", default="velo_link")
    parser.add_argument("--stamp0-ns", type=int, default=1_000_000_000_000)
    parser.add_argument("--subscribers", type=int, default=1, help="wait for this many")
    parser.add_argument("--wait", type=float, default=60.0, help="seconds to wait for them")
    parser.add_argument("--log", type=Path, help="write a JSON record of the sent scans")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Entry point: publish, then print one summary line."""
    args = _arguments(argv)
    try:
        sequence = KittiSequence(args.sequence.parent.parent, args.sequence.name, args.frame_id)
    except PcpnetError as error:
        print(f"scan_player: {error}", file=sys.stderr)
        return 2
    profile = use_large_data_profile()
    period_ns = round(1e9 / args.rate)
    clouds = [
        messages.cloud(messages.header_ns(args.frame_id, 0), np.ascontiguousarray(scan.xyz))
        for scan in sequence
    ]
    rclpy.init()
    node = rclpy.create_node("pcpnet_scan_player")
    publisher = node.create_publisher(PointCloud2, args.topic, qos_profile_sensor_data)
    deadline = time.monotonic() + args.wait
    while publisher.get_subscription_count() < args.subscribers and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.5)  # let the subscriber's side of the match settle too
    sent: dict[int, int] = {}
    start = time.monotonic()
    for index in range(args.scans):
        if not dropped(index, args.drop_every):
            message = clouds[index % len(clouds)]
            stamp_ns = args.stamp0_ns + index * period_ns
            message.header.stamp = messages.stamp_ns(stamp_ns)
            sent[stamp_ns] = time.time_ns()
            publisher.publish(message)
        time.sleep(max(0.0, start + (index + 1) / args.rate - time.monotonic()))
    time.sleep(0.5)  # the last samples leave before the participant goes
    node.destroy_node()
    rclpy.shutdown()
    record = {"period_ns": period_ns, "profile": str(profile), "sent": sent}
    if args.log is not None:
        args.log.write_text(json.dumps(record))
    print(f"scan_player: published {len(sent)} of {args.scans} scans on {args.topic}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
