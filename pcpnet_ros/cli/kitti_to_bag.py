"""`kitti_to_bag`: write a KITTI Odometry / SemanticKITTI sequence as a rosbag2 bag.

kitti_to_bag SEQUENCE_DIR OUTPUT [--storage mcap|sqlite3] [--frames A:B] [--base-epoch SECONDS]
             [--force]
"""

from __future__ import annotations

import argparse
import sys
import time
from decimal import Decimal, InvalidOperation
from pathlib import Path

from tqdm import tqdm

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.kitti_to_bag import CLOUD_TOPIC, STORAGES, kitti_to_bag

__all__ = ["main"]


def _frames(text: str) -> slice:
    """`A:B` (either side may be empty) as a slice of scan indices, B exclusive."""
    start, colon, stop = text.partition(":")
    try:
        if not colon:
            raise ValueError
        return slice(int(start) if start else None, int(stop) if stop else None)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected A:B (scan indices), got {text!r}") from None


def _epoch_ns(text: str) -> int:
    """Decimal seconds since the epoch as exact integer nanoseconds."""
    try:
        value = Decimal(text) * 10**9
    except InvalidOperation:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not value.is_finite() or value != value.to_integral_value() or value < 0:
        raise argparse.ArgumentTypeError(f"expected non-negative seconds to the ns, got {text!r}")
    return int(value)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kitti_to_bag",
        description="Write a KITTI Odometry / SemanticKITTI sequence (velodyne, labels, times, "
        f"calib, poses) as a rosbag2 bag: {CLOUD_TOPIC}, odometry and /tf.",
    )
    parser.add_argument("sequence", type=Path, metavar="SEQUENCE_DIR", help="folder with velodyne/")
    parser.add_argument("output", type=Path, metavar="OUTPUT", help="bag folder to write")
    parser.add_argument(
        "--storage", choices=sorted(STORAGES), default="mcap", help="storage plugin (default mcap)"
    )
    parser.add_argument(
        "--frames", type=_frames, metavar="A:B", help="only scans A to B-1 (default all)"
    )
    parser.add_argument(
        "--base-epoch",
        type=_epoch_ns,
        default=0,
        metavar="SECONDS",
        help="seconds since the epoch added to times.txt (default 0)",
    )
    parser.add_argument("--force", action="store_true", help="replace OUTPUT if it exists")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (2 with one line on stderr on a bad input)."""
    args = _parser().parse_args(argv)
    started = time.perf_counter()
    try:
        with tqdm(unit="scan", desc="kitti_to_bag", disable=None) as bar:

            def step(total: int) -> None:
                bar.total = total
                bar.update(1)

            summary = kitti_to_bag(
                args.sequence,
                args.output,
                storage=args.storage,
                frames=args.frames,
                base_epoch_ns=args.base_epoch,
                force=args.force,
                progress=step,
            )
    except PcpnetError as error:
        print(f"kitti_to_bag: error: {error}", file=sys.stderr)
        return 2
    elapsed = time.perf_counter() - started
    print(
        f"wrote {summary.scans} scans ({summary.points} points, {summary.size / 1e6:.1f} MB) to "
        f"{summary.path} in {elapsed:.1f} s ({summary.scans / elapsed:.1f} scans/s)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
