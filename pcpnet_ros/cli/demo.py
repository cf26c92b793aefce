"""`demo`: the README's main job, as a user would run the pieces.

Simulates a short drive (or takes a KITTI sequence folder or a bag), writes it as a rosbag2 bag,
starts the predictor node in a process of its own, replays the bag into it with `replay`, scores
what the node publishes against the hand-made predictors (repeat-last, constant velocity, the
rigid world and the moving world) on the same windows, prints the table and writes the tables,
pictures and live.json (what the source offered, what the node did with it: windows predicted,
dropped while busy, incomplete; what was scored).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from tqdm import tqdm

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.evaluation import EvaluationConfig, markdown, write_report
from pcpnet_ros.evaluation.methods import BASELINES
from pcpnet_ros.kitti_to_bag import CLOUD_TOPIC, kitti_to_bag
from pcpnet_ros.model.runtime import default_model_path, read_metadata
from pcpnet_ros.ros.transport import large_data_profile, profile_environment
from pcpnet_ros.sources import open_source

__all__ = ["main"]


class DemoError(PcpnetError):
    """A step of the demo that failed; the message names it."""


def _simulate(folder: Path, scans: int, seed: int) -> Path:
    """A fresh simulated drive in KITTI layout; returns its sequence folder."""
    from pcpnet_ros.sim.simulator import write_dataset

    shutil.rmtree(folder, ignore_errors=True)  # the demo's own output: no stale scans
    with tqdm(total=scans, desc="simulating drive", unit="scan", disable=None) as bar:
        write_dataset(folder, 1, scans, seed, progress=bar.update)
    return folder / "sequences" / "00"


def _bag(source: str, out: Path, scans: int, seed: int) -> Path:
    """The bag to replay: SOURCE itself when it is a bag, else a KITTI folder (given or
    simulated) converted."""
    path = Path(source) if source else _simulate(out / "drive", scans, seed)
    if (path.is_dir() and (path / "metadata.yaml").is_file()) or path.suffix in {".mcap", ".db3"}:
        return path
    bag = out / "drive_bag"
    kitti_to_bag(path, bag, force=True)
    return bag


@contextmanager
def _predictor(model: Path, out: Path) -> Iterator[subprocess.Popen[bytes]]:
    """The predictor node in a process of its own (log in OUT/predictor.log), stopped after."""
    command = [sys.executable, "-m", "pcpnet_ros.ros.predictor_node", "--ros-args",
               "-p", f"model_path:={model}", "-p", "diagnostics_period:=0.2"]  # fmt: skip
    with (out / "predictor.log").open("wb") as log:
        process = subprocess.Popen(
            command, env=profile_environment(large_data_profile()), stdout=log, stderr=log
        )
    try:
        yield process
    finally:
        process.terminate()
        process.wait(10)


def _replay(bag: Path) -> None:
    """`replay BAG` in a process of its own, once the node listens."""
    command = [sys.executable, "-m", "pcpnet_ros.cli.replay", str(bag), "--topics", CLOUD_TOPIC,
               "--wait-subscribers", "1", "--wait", "60"]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    if result.returncode != 0:
        raise DemoError(f"replay {bag} failed: {result.stderr.strip()}")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `demo` console script; 2 with one line on a failed step."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "source", nargs="?", default="", help="KITTI sequence folder or bag (default: simulate)"
    )
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    parser.add_argument("--scans", type=int, default=15, help="scans to simulate (>= 10)")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed")
    parser.add_argument("--model", type=Path, help="model file (default: the packaged one)")
    parser.add_argument("--window", type=int, default=0, help="window to picture")
    args = parser.parse_args(argv)
    if args.scans < 10:
        parser.error("--scans must be at least 10: five past and five future scans")
    from pcpnet_ros.ros.live import evaluate_live

    model = args.model or default_model_path()
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        bag = _bag(args.source, args.out, args.scans, args.seed)
        config = EvaluationConfig(model, BASELINES)
        with open_source(str(bag)) as source, _predictor(model, args.out):
            print(f"replaying {bag} into the predictor node ({model.name})")
            result = evaluate_live(source, config, play=lambda: _replay(bag), picture=args.window)
        written = write_report(result.evaluation, args.out)
        record = args.out / "live.json"
        record.write_text(json.dumps(result.record(), indent=2))
    except PcpnetError as error:
        print(f"demo: error: {error}", file=sys.stderr)
        return 2
    print(result.summary())
    print(markdown(result.evaluation))
    if read_metadata(model).is_placeholder:
        print(
            "note: the model is an UNTRAINED placeholder, so the node's predictions are empty "
            "(its column shows -); export a trained checkpoint with export_model and pass --model"
        )
    names = ", ".join(p.name for p in [*written, record])
    print(f"wrote {names} and predictor.log to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
