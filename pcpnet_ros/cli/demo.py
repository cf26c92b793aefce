"""`demo`: the README's main job on bundled defaults.

Projects the real KITTI sample scans of ../shared (when that folder is there) to range images and
writes a picture of them, with the projection time per scan.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pcpnet_ros.range_image import KITTI_HDL64, project
from pcpnet_ros.sources.kitti import KittiSequence
from pcpnet_ros.visualize import colorize_range, save_panels

SAMPLE = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "kitti_sample"


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `demo` console script."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    parser.add_argument("--kitti", type=Path, default=SAMPLE, help="KITTI Odometry root folder")
    parser.add_argument("--sequence", default="91", help="sequence of the KITTI root")
    args = parser.parse_args(argv)
    if not (args.kitti / "sequences" / args.sequence).is_dir():
        parser.error(f"{args.kitti}/sequences/{args.sequence} not found: pass --kitti DIR")
    sequence = KittiSequence(args.kitti, args.sequence)
    panels = []
    for index, scan in enumerate(sequence):
        start = time.perf_counter()
        projection = project(scan.points, KITTI_HDL64)
        elapsed_ms = (time.perf_counter() - start) * 1e3
        filled = projection.valid.mean()
        print(
            f"scan {index}: {len(scan.points)} points -> {projection.valid.sum()} pixels "
            f"({filled:.1%} filled) in {elapsed_ms:.1f} ms"
        )
        panels.append((f"scan {index}: {filled:.1%} of pixels", colorize_range(projection.range)))
    picture = save_panels(args.out / "range_images.png", panels, scale_to=2048)
    print(f"wrote {picture}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
