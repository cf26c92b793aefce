"""`simulate`: write simulated drives (a ray-cast LiDAR in procedural streets) as KITTI Odometry.

simulate --out DIR --sequences N --scans M --seed S [--sensor NAME] [--first-sequence K]
         [--scene NAME | --vary] [--parked-cars X ... scene knobs] [--no-motion-distortion]
         [--overwrite] [--realism REPORT_DIR --real SOURCE]
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from tqdm import tqdm

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.evaluation import realism
from pcpnet_ros.range_image import PRESETS
from pcpnet_ros.sim.scenes import KNOBS, SCENES, Knob, SceneChoice
from pcpnet_ros.sim.sensor import SENSORS
from pcpnet_ros.sim.simulator import SimulationConfig, write_dataset

__all__ = ["main"]


def _whole_number(minimum: int) -> Callable[[str], int]:
    """An argparse type: an int of at least `minimum`, with a message saying what is wrong."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            bound = "must not be negative" if minimum == 0 else f"must be at least {minimum}"
            raise argparse.ArgumentTypeError(f"{bound}, got {value}")
        return value

    return parse


_count = _whole_number(1)
_non_negative = _whole_number(0)


def _knob_value(knob: Knob) -> Callable[[str], float]:
    """An argparse type: a number within the knob's range, with a message saying what is wrong."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        try:
            return knob.check(value)
        except ValueError as error:
            raise argparse.ArgumentTypeError(str(error)) from None

    return parse


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="simulate",
        description="Simulate drives of a LiDAR (by default KITTI's Velodyne HDL-64E) through "
        "procedural streets and write them in the KITTI Odometry layout (velodyne, SemanticKITTI "
        "labels, times, calib, poses).",
    )
    parser.add_argument("--out", type=Path, required=True, help="dataset folder to write")
    parser.add_argument("--sequences", type=_count, required=True, help="number of drives")
    parser.add_argument("--scans", type=_count, required=True, help="scans per drive (10 Hz)")
    parser.add_argument("--seed", type=_non_negative, required=True, help="random seed (>= 0)")
    parser.add_argument(
        "--sensor",
        choices=sorted(SENSORS),
        default="kitti_hdl64",
        help="the simulated LiDAR (default kitti_hdl64); its scans fit the range-image geometry "
        "of the same name",
    )
    parser.add_argument(
        "--first-sequence",
        type=_non_negative,
        default=0,
        help="number of the first sequence folder (default 0 -> 00)",
    )
    scenes = parser.add_mutually_exclusive_group()
    scenes.add_argument(
        "--scene",
        choices=list(SCENES),
        help="kind of street (default sample: matched to the real KITTI sample); lined: narrow "
        "streets lined with parked cars, open: wide roads with few parked cars, green: suburban "
        "with much vegetation, busy: dense traffic",
    )
    scenes.add_argument(
        "--vary",
        action="store_true",
        help="draw each drive's scene knobs from its seed and sequence, from no parked car to "
        "lined streets, narrow to wide, bare to green, quiet to busy",
    )
    for knob in KNOBS:
        parser.add_argument(
            knob.flag,
            type=_knob_value(knob),
            metavar="X",
            help=f"{knob.help.replace('%', '%%')}, {knob.low:g}-{knob.high:g}; overrides --scene "
            "/ --vary",
        )
    parser.add_argument(
        "--no-motion-distortion",
        action="store_true",
        help="fire every column from the scan-time pose instead of the pose at its firing time",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="replace sequence folders that already exist"
    )
    parser.add_argument(
        "--realism",
        type=Path,
        metavar="REPORT_DIR",
        help="compare with real scans, write table and pictures here",
    )
    parser.add_argument(
        "--real",
        metavar="SOURCE",
        help="real scans for --realism (needed with it): a KITTI root or sequence folder, or a "
        "rosbag2 bag",
    )
    return parser


def _check_output(parser: argparse.ArgumentParser, args: argparse.Namespace) -> list[Path]:
    """Validate the output folder and the sequence names; returns the sequence folders."""
    last = args.first_sequence + args.sequences - 1
    if last > 99:
        parser.error(
            f"sequence folders are two digits: --first-sequence + --sequences - 1 = {last} > 99"
        )
    out: Path = args.out
    if out.exists() and not out.is_dir():
        parser.error(f"--out {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out):
            pass
    except OSError as error:
        parser.error(f"--out {out} is not writable: {error.strerror or error}")
    folders = [out / "sequences" / f"{n:02d}" for n in range(args.first_sequence, last + 1)]
    existing = [f for f in folders if f.exists()]
    if existing and not args.overwrite:
        parser.error(
            f"{existing[0]} already exists; pass --overwrite to replace it or choose another --out"
        )
    return existing


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.realism is not None and args.real is None:
        parser.error("--realism needs --real SOURCE: real scans to compare with (a KITTI folder)")
    if args.realism is None and args.real is not None:
        parser.error("--real is only used with --realism")
    if args.realism is not None and args.sensor != "kitti_hdl64":
        parser.error("--realism compares with KITTI's HDL-64E: it needs --sensor kitti_hdl64")
    if args.realism is not None:
        try:
            for source in realism.open_all(args.real):
                source.close()
        except PcpnetError as error:
            parser.error(f"--real: {error}")
    for folder in _check_output(parser, args):
        shutil.rmtree(folder)

    config = SimulationConfig(
        sensor=dataclasses.replace(
            SENSORS[args.sensor], motion_distortion=not args.no_motion_distortion
        )
    )
    scenes = SceneChoice.create(
        args.scene, args.vary, {knob.name: getattr(args, knob.name) for knob in KNOBS}
    )
    started = time.perf_counter()
    with tqdm(total=args.sequences * args.scans, unit="scan", desc="simulate") as bar:
        points = write_dataset(
            args.out,
            args.sequences,
            args.scans,
            args.seed,
            first_sequence=args.first_sequence,
            config=config,
            scenes=scenes,
            progress=lambda: bar.update(1),
        )
    elapsed = time.perf_counter() - started
    total = args.sequences * args.scans
    geometry = PRESETS[args.sensor]
    print(
        f"simulated {args.sequences} sequence(s) x {args.scans} scans ({points} points, "
        f"seed {args.seed}) into {args.out} in {elapsed:.1f} s ({total / elapsed:.1f} scans/s)\n"
        f"sensor {args.sensor}: train at the range-image geometry of the same name, "
        f"{geometry.height} x {geometry.width}, {geometry.fov_up_deg:+g} to "
        f"{geometry.fov_down_deg:+g} deg"
    )
    if not scenes.is_default:
        for number in range(args.first_sequence, args.first_sequence + args.sequences):
            print(f"scene of {number:02d}: {scenes.scene(args.seed, number).describe()}")
    if args.realism is not None:
        try:
            report = realism.check(args.out, args.real, args.realism)
        except PcpnetError as error:
            print(f"simulate: error: {error}", file=sys.stderr)
            return 2
        print(report.table)
        print("wrote " + ", ".join(str(path) for path in report.files))
    return 0


if __name__ == "__main__":
    sys.exit(main())
