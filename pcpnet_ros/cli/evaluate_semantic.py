"""`evaluate_semantic`: score a segmentation network on a source's true scans.

evaluate_semantic SOURCE --out DIR [--model FILE] [--reference FILE] [--max-scans N]

Against the source's per-point labels (simulated drives, SemanticKITTI folders, labelled bags):
per-class IoU, mean IoU and pixel accuracy. With --reference (another semantic model file, e.g.
the real RangeNet++ weights converted with export_model --rangenet), against that network's
labels instead: their agreement. Writes segmentation.json, .md and .png into DIR.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.evaluation.errors import EvaluationError
from pcpnet_ros.evaluation.segmentation import (
    evaluate_segmentation,
    segmentation_markdown,
    write_segmentation_report,
)
from pcpnet_ros.semantics.runtime import default_semantic_model_path
from pcpnet_ros.sources import open_source

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="evaluate_semantic",
        description="Score a RangeNet++ on a source's true scans: IoU per class, mean IoU and "
        "accuracy against the scans' labels, or agreement with a reference network's labels.",
    )
    parser.add_argument("source", metavar="SOURCE", help="bag, KITTI sequence folder or sim:...")
    parser.add_argument("--out", type=Path, required=True, help="folder for the report")
    parser.add_argument(
        "--model", type=Path, help="semantic model file (default: the installed one)"
    )
    parser.add_argument(
        "--reference",
        type=Path,
        help="semantic model file whose labels are the target (for sources without labels)",
    )
    parser.add_argument("--max-scans", type=int, help="score N scans spread over the source")
    parser.add_argument("--topic", help="the bag's PointCloud2 topic, when it has several")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (2 with one line on stderr on a bad input)."""
    args = _parser().parse_args(argv)
    model = args.model or default_semantic_model_path()
    try:
        if args.max_scans is not None and args.max_scans < 1:
            raise EvaluationError(f"--max-scans {args.max_scans}: give at least 1")
        with open_source(args.source, topic=args.topic) as source:
            scans = None
            if args.max_scans is not None and args.max_scans < len(source):
                spread = np.linspace(0, len(source) - 1, args.max_scans).round().astype(int)
                scans = sorted(set(spread.tolist()))
            count = len(source) if scans is None else len(scans)
            with tqdm(total=count, desc="labelling scans", unit="scan", disable=None) as bar:
                result = evaluate_segmentation(model, source, args.reference, scans, bar.update)
        written = write_segmentation_report(result, args.out)
    except PcpnetError as error:
        print(f"evaluate_semantic: error: {error}", file=sys.stderr)
        return 2
    print(segmentation_markdown(result))
    print(f"{1000 * result.seconds_per_scan:.0f} ms per scan (batch 1)")
    print(f"wrote {', '.join(path.name for path in written)} to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
