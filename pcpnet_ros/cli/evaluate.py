"""`evaluate`: score the model and the baselines on every complete window of a source.

evaluate SOURCE --out DIR [--model FILE] [--methods model,repeat_last,constant_velocity]
         [--workers N] [--window N] [--max-windows N] [--topic TOPIC]

SOURCE is a rosbag2 bag, a KITTI sequence folder or sim:seed=S,scans=M. Writes metrics.json,
metrics.csv, metrics.md and pictures into DIR; prints the table and where the files are.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.evaluation import (
    METHODS,
    EvaluationConfig,
    evaluate,
    markdown,
    timing,
    write_report,
)
from pcpnet_ros.model.runtime import default_model_path
from pcpnet_ros.sources import open_source

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="evaluate",
        description="Score PCPNet, repeat-last and constant velocity on every window of P scans "
        "followed by F more (Chamfer distance per step, full and 65,536 points, L_R, L_M).",
    )
    parser.add_argument("source", metavar="SOURCE", help="bag, KITTI sequence folder or sim:...")
    parser.add_argument("--out", type=Path, required=True, help="folder for tables and pictures")
    parser.add_argument(
        "--model", type=Path, default=None, help="model file (default: the installed one)"
    )
    parser.add_argument(
        "--methods",
        type=lambda text: tuple(filter(None, text.split(","))),
        default=METHODS,
        help=f"comma-separated, from {','.join(METHODS)} (default all)",
    )
    parser.add_argument("--workers", type=int, default=1, help="processes scoring windows")
    parser.add_argument(
        "--window", type=int, default=0, help="window number to picture (default 0, the first)"
    )
    parser.add_argument("--max-windows", type=int, help="evaluate only the first N windows")
    parser.add_argument("--topic", help="the bag's PointCloud2 topic, when it has several")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (2 with one line on stderr on a bad input)."""
    args = _parser().parse_args(argv)
    try:
        config = EvaluationConfig(args.model or default_model_path(), args.methods)
        with open_source(args.source, topic=args.topic) as source:
            evaluation = evaluate(
                source,
                config,
                workers=args.workers,
                picture=args.window,
                max_windows=args.max_windows,
            )
        written = write_report(evaluation, args.out)
    except PcpnetError as error:
        print(f"evaluate: error: {error}", file=sys.stderr)
        return 2
    print(markdown(evaluation))
    print(f"wrote {', '.join(path.name for path in written)} to {args.out}")
    print(timing(evaluation))
    return 0


if __name__ == "__main__":
    sys.exit(main())
