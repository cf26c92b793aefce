"""`demo`: the README's main job on bundled defaults.

Simulates a short drive, starts the predictor node and a client node in one process, publishes the
drive's scans over DDS, collects the F predicted clouds of every window and compares them with the
scans that really came next (Chamfer distance). Writes a picture of past, predicted and true range
images and prints the node's latencies.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from pcpnet_ros.metrics import chamfer_distance
from pcpnet_ros.range_image import project
from pcpnet_ros.ros.transport import use_large_data_profile
from pcpnet_ros.sources.kitti import KittiSequence
from pcpnet_ros.visualize import colorize_range, save_panels

SEQUENCE = "00"


def _simulate(folder: Path, scans: int, seed: int) -> KittiSequence:
    from pcpnet_ros.sim.simulator import write_dataset

    shutil.rmtree(folder, ignore_errors=True)  # the demo's own output: no stale scans

    with tqdm(total=scans, desc="simulating drive", unit="scan") as bar:
        write_dataset(folder, 1, scans, seed, progress=bar.update)
    return KittiSequence(folder, SEQUENCE)


Steps = dict[int, npt.NDArray[np.float32]]


def _predict_drive(
    model_path: str, sequence: KittiSequence
) -> tuple[dict[int, Steps], dict[int, Steps], dict[str, Any], int]:
    """Publish every scan to a predictor node over DDS and collect what it predicts: clouds and
    range images per window (keyed by the index of the window's last scan, then step), the node's
    statistics and P. The node runs with stamp_mode `input`, so every step of a window carries
    the stamp of the window's last scan."""
    from pcpnet_ros.ros.client import PredictorClient
    from pcpnet_ros.ros.local_graph import local_graph

    parameters = {"stamp_mode": "input", **({"model_path": model_path} if model_path else {})}
    clouds: dict[int, Steps] = {}
    ranges: dict[int, Steps] = {}
    with local_graph(parameters, "pcpnet_demo") as (node, client_node):
        client = PredictorClient(
            client_node, node.future_steps, clouds=True, ranges=True, keep=True
        )
        client.wait_connected(30.0)
        past = node.window.past_steps
        for index in tqdm(range(len(sequence)), desc="predicting over DDS", unit="scan"):
            scan = sequence.scan(index)
            client.publish(scan.xyz, scan.stamp_ns, sequence.frame_id)
            if index >= past - 1:
                window = {
                    kind: client.wait_window(scan.stamp_ns, 0, 60.0, kind)
                    for kind in ("clouds", "ranges")
                }
                clouds[index] = {k: o.kept() for k, o in window["clouds"].items()}
                ranges[index] = {k: o.kept() for k, o in window["ranges"].items()}
        return clouds, ranges, node.statistics(), past


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `demo` console script."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    parser.add_argument("--scans", type=int, default=20, help="scans to simulate (>= 10)")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed")
    parser.add_argument("--model", default="", help="model file (default: the packaged one)")
    args = parser.parse_args(argv)
    if args.scans < 10:
        parser.error("--scans must be at least 10: five past and five future scans")

    use_large_data_profile()  # as the node and any publisher of 2 MB clouds should
    sequence = _simulate(args.out / "drive", args.scans, args.seed)
    predicted_clouds, predicted_ranges, statistics, past = _predict_drive(args.model, sequence)
    print(
        f"predictor: {statistics['windows_predicted']} windows predicted, "
        f"{statistics['windows_dropped']} dropped, {statistics['scans_rejected']} scans rejected; "
        f"model {statistics.get('inference_ms', 0):.0f} ms, scan-to-last-output minus model "
        f"{statistics.get('overhead_ms', 0):.1f} ms (medians)"
    )
    if statistics["model_trained"] is False:
        print(
            "note: the model is an UNTRAINED placeholder, so its predictions (empty clouds, "
            "black images, if its mask rejects every pixel) mean nothing; export a trained "
            "checkpoint with export_model and pass --model FILE"
        )
    truth = {i: project(sequence.scan(i).points) for i in range(len(sequence))}
    future = max(len(steps) for steps in predicted_clouds.values())
    evaluated = sorted(last for last in predicted_clouds if last + future < len(sequence))
    print("Chamfer distance (m^2) of each predicted step against the scan that really came next")
    print("scans   " + "".join(f"{'t+' + str(k):>9}" for k in range(1, future + 1)))
    for last in evaluated:
        clouds = predicted_clouds[last]
        cells = [
            f"{chamfer_distance(clouds[k], truth[last + k].points()):9.3f}"
            if len(clouds[k]) else f"{'empty':>9}"
            for k in range(1, future + 1)
        ]  # fmt: skip
        print(f"{last - past + 1:>2}-{last:<4} " + "".join(cells))

    first = evaluated[0]
    predicted = predicted_ranges[first]
    panels = [
        (f"past scan {i}", colorize_range(truth[i].range))
        for i in range(first - past + 1, first + 1)
    ]
    for k in range(1, future + 1):
        panels.append((f"predicted t+{k}", colorize_range(predicted[k])))
        panels.append((f"true scan {first + k}", colorize_range(truth[first + k].range)))
    picture = save_panels(args.out / "prediction.png", panels)
    print(f"wrote {picture}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
