"""benchmark: timings of pcpnet_ros, one section per subcommand.

benchmark [model] [--config default] [--prior rigid_world] [--column-group 4] [--checkpoint CKPT]
                  [--input NPZ] [--threads 2] ...
benchmark core [--source SOURCE]  projection, PointCloud2 decoding/encoding, Chamfer distance
benchmark node [--source SOURCE] [--semantic-model FILE]
                                  the predictor's scan-to-last-output latency minus model time
                                  (and with semantics, minus both networks; labelling latency)
benchmark node --processes [--source SEQUENCE_DIR] [--scans 100] [--load 2] [--model FILE]
                           [--runs defaults,profile,pcpnet,packaged]
                                  across processes at 10 Hz: scans lost, windows predicted and
                                  dropped, latency and lead medians, on the CPU named, with
                                  --load CPU-bound processes beside
benchmark evaluate [--source SOURCE] [--model FILE]  evaluate's time per window per method
benchmark odometry SOURCE...      KISS-ICP's step errors against sources with poses
benchmark train [--config C]... [--batch N]... [--precision fp32|bf16]... [--input NPZ]
                                  training steps: eager vs FastTrainingPCPNet (not in `all`)
benchmark semantics DIR [--batch 5] [--repeats 3] [--warmups 2]
                                  RangeNet++ (a lidar-bonnetal directory): eager vs exported
benchmark all                     core, node, model and evaluate, each with its defaults
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.model.benchmark import benchmark_model, calibrate_batch_norm
from pcpnet_ros.model.checkpoint import load_model
from pcpnet_ros.model.config import PRESETS
from pcpnet_ros.model.export import npz_input, sample_input
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.precision import CPU_PRECISIONS, REDUCED_PRECISIONS
from pcpnet_ros.prior import PRIORS


def _add_model_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "model", help="eager reference-style forward vs exported fp32 vs reduced precision"
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument(
        "--config",
        choices=sorted(PRESETS),
        default="default",
        help="network size with seeded random weights (default: default, the published one)",
    )
    source.add_argument("--checkpoint", type=Path, help="benchmark this checkpoint's network")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random weights")
    parser.add_argument(
        "--prior",
        choices=PRIORS,
        help="with --config: a network conditioned on ego-motion around this prior",
    )
    parser.add_argument(
        "--column-group",
        type=int,
        default=1,
        metavar="N",
        help="with --config: layers at 1/N of the width, N adjacent columns as channels",
    )
    parser.add_argument(
        "--calibrate",
        action="store_true",
        help="set batch-norm statistics from the input, so that random-weight outputs vary as a "
        "trained network's do (a harder test of reduced precision)",
    )
    parser.add_argument(
        "--input",
        type=Path,
        help="npz with past_range [P, H, W] (and prior [F, H, W] for a network with a prior; "
        "default: synthetic ranges)",
    )
    parser.add_argument("--batch", type=int, default=1, help="batch size (default 1)")
    parser.add_argument("--repeats", type=int, default=7, help="timed runs of the exports")
    parser.add_argument("--eager-repeats", type=int, default=3, help="timed eager runs")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument(
        "--precision",
        choices=[*REDUCED_PRECISIONS, "none"],
        help="reduced precision to compare (default: bf16 on CPU, fp16 on CUDA)",
    )
    parser.add_argument("--json", type=Path, help="also write the results to this JSON file")
    parser.set_defaults(run=_run_model)


def _past_range(args: argparse.Namespace, model: PCPNet) -> torch.Tensor:
    past = sample_input(model.config) if args.input is None else npz_input(args.input, model.config)
    return past.expand(args.batch, -1, -1, -1, -1).contiguous()


def _run_model(args: argparse.Namespace) -> int:
    if args.checkpoint is not None:
        model, checkpoint = load_model(args.checkpoint)
        weights = checkpoint.provenance()
    else:
        torch.manual_seed(args.seed)
        config = replace(
            PRESETS[args.config], prior=args.prior or "", column_group=args.column_group
        )
        model = PCPNet(config).eval()
        weights = {"source": "random", "preset": args.config, "seed": args.seed, "trained": False}
    past = _past_range(args, model)
    if args.calibrate:
        calibrate_batch_norm(model, past[:1])
        weights = {**weights, "batch_norm": "calibrated on the input"}
    precision = args.precision or ("fp16" if args.device.startswith("cuda") else "bf16")
    result = benchmark_model(
        model,
        past,
        weights,
        repeats=args.repeats,
        eager_repeats=args.eager_repeats,
        device=args.device,
        precision=None if precision == "none" else precision,
    )
    print("\n".join(result.lines()))
    if args.json is not None:
        args.json.write_text(json.dumps({"model": result.to_dict(), "weights": weights}, indent=2))
    return 0


def _scans(spec: str | None, count: int) -> list[npt.NDArray[np.float32]]:
    """`count` scans [N, >=3] of the source `spec`, else of a simulated drive."""
    from pcpnet_ros.benchmarks.core import read_points

    description, scans = read_points(spec, count)
    print(f"scans: {description}")
    return scans


def _run_core(args: argparse.Namespace) -> int:
    from pcpnet_ros.benchmarks.core import core_timings

    print("\n".join(core_timings(_scans(args.source, 1)[0], repeats=args.repeats)))
    return 0


def _run_node(args: argparse.Namespace) -> int:
    from pcpnet_ros.benchmarks.node import node_timings

    if args.processes:
        return _run_node_processes(args)
    scans = [np.ascontiguousarray(points[:, :3]) for points in _scans(args.source, 10)]
    print("\n".join(node_timings(scans, args.windows, args.semantic_model)))
    return 0


def _run_node_processes(args: argparse.Namespace) -> int:
    """Node, publisher and consumer in three processes: Fast DDS defaults vs the shipped profile."""
    import tempfile

    from pcpnet_ros.benchmarks.node import dense_model
    from pcpnet_ros.benchmarks.processes import STREAM_RUNS, stream_timings
    from pcpnet_ros.model.config import REALTIME
    from pcpnet_ros.sim.simulator import write_dataset

    runs = args.runs.split(",")
    unknown = sorted(set(runs) - set(STREAM_RUNS))
    if unknown:
        raise PcpnetError(f"--runs: unknown {unknown}; known: {','.join(STREAM_RUNS)}")
    with tempfile.TemporaryDirectory() as folder:
        sequence = Path(args.source) if args.source else None
        if sequence is None:
            write_dataset(Path(folder) / "drive", 1, 10, 0)
            sequence = Path(folder) / "drive" / "sequences" / "00"
        model = dense_model(Path(folder), REALTIME, name="realtime")
        rows = stream_timings(
            sequence, model, args.scans, args.load, args.model, runs, args.node_parameter
        )
        print("\n".join(rows))
    return 0


def _run_evaluate(args: argparse.Namespace) -> int:
    """evaluate's time per window per method (predict + score) on the first windows of SOURCE."""
    from pcpnet_ros.evaluation import EvaluationConfig, evaluate, timing
    from pcpnet_ros.model.runtime import default_model_path
    from pcpnet_ros.sources import open_source

    spec = args.source or "sim:seed=0,scans=12"
    config = EvaluationConfig(args.model or default_model_path())
    with open_source(spec) as source:
        evaluation = evaluate(source, config, max_windows=args.windows)
    print(f"evaluate on {spec}, model {config.model_path.name}")
    print(timing(evaluation))
    return 0


def _run_odometry(args: argparse.Namespace) -> int:
    from pcpnet_ros.benchmarks.odometry import odometry_rows

    print("\n".join(odometry_rows(args.sources)))
    return 0


def _add_train_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "train", help="training steps: eager reference-style module vs FastTrainingPCPNet"
    )
    parser.add_argument(
        "--config", choices=sorted(PRESETS), action="append",
        help="network size, repeatable (default: small and default)",
    )  # fmt: skip
    parser.add_argument(
        "--batch", type=int, action="append", help="batch size, repeatable (default: 1, 2, 4)"
    )
    parser.add_argument(
        "--precision", choices=CPU_PRECISIONS, action="append",
        help="fp32 or bf16 autocast, repeatable (default: both)",
    )  # fmt: skip
    parser.add_argument("--repeats", type=int, default=3, help="timed steps per case")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument(
        "--input", type=Path, help="npz with past_range [P, H, W] (default: synthetic ranges)"
    )
    parser.set_defaults(run=_run_train)


def _run_train(args: argparse.Namespace) -> int:
    from pcpnet_ros.benchmarks.train import train_timings

    past = None
    if args.input:
        past = torch.from_numpy(np.load(args.input)["past_range"]).float()[None, None]
    lines = train_timings(
        args.config or ("small", "default"),
        args.batch or (1, 2, 4),
        args.precision or CPU_PRECISIONS,
        repeats=args.repeats,
        threads=args.threads,
        past_range=past,
    )
    print("\n".join(lines))
    return 0


def _add_semantics_parser(
    subparsers: argparse._SubParsersAction[argparse.ArgumentParser],
) -> None:
    parser = subparsers.add_parser(
        "semantics", help="RangeNet++: eager reference-style network vs the exported file"
    )
    parser.add_argument("directory", type=Path, help="lidar-bonnetal model directory")
    parser.add_argument("--batch", type=int, default=5, help="images per batch (default 5 = F)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per case")
    parser.add_argument(
        "--warmups", type=int, default=2, help="untimed runs per case before them (default 2)"
    )
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    parser.set_defaults(run=_run_semantics)


def _run_semantics(args: argparse.Namespace) -> int:
    from pcpnet_ros.semantics.benchmark import benchmark_semantics

    benchmark_semantics(
        args.directory, batch=args.batch, repeats=args.repeats, warmups=args.warmups
    )
    return 0


def _run_all(args: argparse.Namespace) -> int:
    del args  # every section runs with its own defaults
    parser = _parser()
    status = 0
    for section in ("core", "node", "model", "evaluate"):
        print(f"== {section} ==")
        section_args = parser.parse_args([section])
        status |= int(section_args.run(section_args))
    return status


_SOURCE_HELP = (
    "scans: a KITTI root or sequence folder, a rosbag2 bag or sim:seed=S,scans=M "
    "(default: a simulated drive)"
)


def _add_core_and_node_parsers(
    subparsers: argparse._SubParsersAction[argparse.ArgumentParser],
) -> None:
    core = subparsers.add_parser("core", help="projection, PointCloud2 codec, Chamfer distance")
    core.add_argument("--source", "--kitti", dest="source", metavar="SOURCE", help=_SOURCE_HELP)
    core.add_argument("--repeats", type=int, default=30, help="timed runs per step")
    core.set_defaults(run=_run_core)
    node = subparsers.add_parser("node", help="predictor latency over DDS, model time excluded")
    node.add_argument("--source", "--kitti", dest="source", metavar="SOURCE", help=_SOURCE_HELP)
    node.add_argument("--windows", type=int, default=20, help="windows to predict per run")
    node.add_argument(
        "--processes",
        action="store_true",
        help="predictor, 10 Hz publisher and consumer in three processes (SOURCE: a KITTI "
        "sequence folder); Fast DDS defaults against the shipped profile",
    )
    node.add_argument(
        "--model",
        type=Path,
        help="with --processes: the PCPNet model file of the last two runs (default: the "
        "packaged one)",
    )
    node.add_argument(
        "--runs",
        default="defaults,profile,pcpnet,packaged",
        help="with --processes: the runs, comma-separated (default all: Fast DDS defaults, the "
        "shipped profile, the PCPNet, the packaged models with every output)",
    )
    node.add_argument("--scans", type=int, default=100, help="scans to send with --processes")
    node.add_argument(
        "--load",
        type=int,
        default=0,
        help="with --processes: this many CPU-bound processes run beside the node (a robot's "
        "other nodes)",
    )
    node.add_argument(
        "--semantic-model",
        type=Path,
        help="also time the node with this semantic model (export_model --rangenet) labelling "
        "every step, all outputs subscribed",
    )
    node.add_argument(
        "-p",
        "--node-parameter",
        action="append",
        default=[],
        metavar="NAME:=VALUE",
        help="with --processes: a parameter of the predictor node in every run (repeatable), "
        "e.g. -p kiss_icp_speculate:=false",
    )
    node.set_defaults(run=_run_node)
    scoring = subparsers.add_parser("evaluate", help="evaluate's time per window per method")
    scoring.add_argument("--source", metavar="SOURCE", help=_SOURCE_HELP)
    scoring.add_argument("--model", type=Path, help="model file (default: the packaged one)")
    scoring.add_argument("--windows", type=int, default=3, help="windows to score")
    scoring.set_defaults(run=_run_evaluate)
    odometry = subparsers.add_parser(
        "odometry", help="KISS-ICP's step errors against sources with poses (not in `all`)"
    )
    odometry.add_argument("sources", nargs="+", metavar="SOURCE", help=_SOURCE_HELP)
    odometry.set_defaults(run=_run_odometry)
    every = subparsers.add_parser("all", help="core, node, model and evaluate with their defaults")
    every.set_defaults(run=_run_all)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="benchmark", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(title="sections")
    _add_model_parser(subparsers)
    _add_core_and_node_parsers(subparsers)
    _add_train_parser(subparsers)
    _add_semantics_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Console entry point; returns the exit status. Without a subcommand, runs `model`."""
    parser = _parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or (argv[0].startswith("-") and argv[0] not in {"-h", "--help"}):
        argv.insert(0, "model")
    args = parser.parse_args(argv)
    if getattr(args, "threads", None):
        torch.set_num_threads(args.threads)
    try:
        return int(args.run(args))
    except PcpnetError as error:
        print(f"benchmark: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
