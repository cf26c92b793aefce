"""`evaluate`: score the model and the baselines on every complete window of a source.

evaluate SOURCE --out DIR [--model FILE] [--methods model,repeat_last,constant_velocity,rigid_world]
         [--workers N] [--window N] [--max-windows N] [--topic TOPIC] [--standing-step M]
         [--semantic-model FILE [--label-model FILE] [--labelling predicted|carried|both]]
evaluate SOURCE --out DIR --live [--rate R] [--input-topic T]   (a predictor node is running)

SOURCE is a rosbag2 bag, a KITTI sequence folder or sim:seed=S,scans=M. Writes metrics.json,
metrics.csv, metrics.md and pictures into DIR; prints the table and where the files are.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.evaluation import (
    METHODS,
    EvaluationConfig,
    evaluate,
    markdown,
    timing,
    write_report,
)
from pcpnet_ros.evaluation.methods import BASELINES
from pcpnet_ros.evaluation.scoring import LABELLING_CHOICES
from pcpnet_ros.model.runtime import default_model_path
from pcpnet_ros.predictor import STANDING_STEP
from pcpnet_ros.ros.topics import DEFAULT_TOPIC
from pcpnet_ros.sources import ScanSource, open_source

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="evaluate",
        description="Score PCPNet, repeat-last, constant velocity, the rigid world and the "
        "moving world (the strongest hand-made predictors) on every window of P scans followed "
        "by F more (Chamfer distance per step, full and 65,536 points, L_R, L_M; on a labelled "
        "source also the range error and Chamfer distance of the moving objects; with "
        "--semantic-model also L_S and semantic similarity).",
    )
    parser.add_argument("source", metavar="SOURCE", help="bag, KITTI sequence folder or sim:...")
    parser.add_argument("--out", type=Path, required=True, help="folder for tables and pictures")
    parser.add_argument(
        "--model", type=Path, default=None, help="model file (default: the installed one)"
    )
    parser.add_argument(
        "--methods",
        type=lambda text: tuple(filter(None, text.split(","))),
        default=(),
        help=f"comma-separated, from {','.join(METHODS)} (default all; with --live the baselines)",
    )
    parser.add_argument("--workers", type=int, default=1, help="processes scoring windows")
    parser.add_argument(
        "--window", type=int, default=0, help="window number to picture (default 0, the first)"
    )
    parser.add_argument("--max-windows", type=int, help="evaluate only the first N windows")
    parser.add_argument("--topic", help="the bag's PointCloud2 topic, when it has several")
    parser.add_argument(
        "--standing-step",
        type=float,
        default=STANDING_STEP,
        help="metres: a conditioned model predicts a window whose last step moved less as its "
        f"newest scan repeated, without the network (default {STANDING_STEP}; 0: the network "
        "on every window)",
    )
    parser.add_argument(
        "--semantic-model",
        type=Path,
        help="semantic model file (export_model --rangenet) labelling the range images: adds "
        "L_S and semantic similarity, for the true images too (the upper bound)",
    )
    parser.add_argument(
        "--label-model",
        type=Path,
        help="semantic model file labelling the true future scans where the source has no "
        "labels (default: the source's labels; without either, no semantic similarity)",
    )
    parser.add_argument(
        "--labelling",
        choices=LABELLING_CHOICES,
        default="predicted",
        help="with --semantic-model, how PCPNet's predictions are labelled: 'predicted' (the "
        "network on each predicted range image, the paper's), 'carried' (once on the newest "
        "past scan, its labels carried to the predicted pixels: column 'PCPNet (carried "
        "labels)') or 'both' side by side (default predicted)",
    )
    parser.add_argument(
        "--live",
        action="store_true",
        help="play SOURCE into the running predictor node and score what it publishes (column "
        "'Node (live)'; --model names the node's file for P, F and the geometry)",
    )
    parser.add_argument("--rate", type=float, default=1.0, help="with --live: playback speed")
    parser.add_argument(
        "--input-topic", default=DEFAULT_TOPIC, help="with --live: the node's input topic"
    )
    parser.add_argument(
        "--timeout", type=float, default=60.0, help="with --live: seconds to wait for the node"
    )
    return parser


def _evaluate_live(args: argparse.Namespace, config: EvaluationConfig, source: ScanSource) -> Any:
    """Play the source into the node, then score its windows beside the offline methods."""
    from pcpnet_ros.ros.live import evaluate_live

    result = evaluate_live(
        source, config, rate=args.rate, topic=args.input_topic, timeout=args.timeout,
        picture=args.window,
    )  # fmt: skip
    print(result.summary())
    return result.evaluation


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (2 with one line on stderr on a bad input)."""
    args = _parser().parse_args(argv)
    methods = args.methods or (BASELINES if args.live else METHODS)
    try:
        config = EvaluationConfig(
            args.model or default_model_path(),
            methods,
            semantic_model_path=args.semantic_model,
            label_model_path=args.label_model,
            labelling=args.labelling,
            standing_step=args.standing_step,
        )
        with open_source(args.source, topic=args.topic) as source:
            if args.live:
                evaluation = _evaluate_live(args, config, source)
            else:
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
