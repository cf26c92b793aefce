"""`demo`: the README's main job on bundled defaults.

Simulates a short drive, starts the predictor node and a client node in one process, publishes the
drive's scans over DDS, collects the F predicted clouds of every window and compares them with the
scans that really came next (Chamfer distance). Writes a picture of past, predicted and true range
images and prints the node's latencies.
"""

from __future__ import annotations

import argparse
import shutil
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from tqdm import tqdm

from pcpnet_ros.metrics import chamfer_distance
from pcpnet_ros.pointcloud2 import read_xyz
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


@dataclass
class _Collected:
    """Predicted clouds and range images per window (step k -> values), keyed by the index of
    the window's last scan, which the outputs' stamps identify (stamp_mode `input`)."""

    times: npt.NDArray[np.float64]
    clouds: dict[int, Steps] = field(default_factory=dict)
    ranges: dict[int, Steps] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def keep(
        self, kind: dict[int, Steps], step: int, stamp: float, values: npt.NDArray[np.float32]
    ) -> None:
        index = int(np.argmin(np.abs(self.times - stamp)))
        with self.lock:
            kind.setdefault(index, {})[step] = values

    def complete(self, index: int, steps: int) -> bool:
        with self.lock:
            return len(self.clouds.get(index, {})) == steps == len(self.ranges.get(index, {}))


def _predict_drive(
    model_path: str, sequence: KittiSequence
) -> tuple[_Collected, dict[str, Any], int]:
    """Publish every scan to a predictor node over DDS and collect what it predicts; returns the
    predictions, the node's statistics and P. The node runs with stamp_mode `input`, so every
    step of a window carries the stamp of the window's last scan."""
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image, PointCloud2

    from pcpnet_ros.ros import messages
    from pcpnet_ros.ros.local_graph import OUTPUT_QOS, connected, local_graph, wait_for
    from pcpnet_ros.ros.predictor_node import DEFAULT_TOPIC

    parameters = {"stamp_mode": "input", **({"model_path": model_path} if model_path else {})}
    collected = _Collected(sequence.times)
    with local_graph(parameters, "pcpnet_demo") as (node, client):
        for k in range(1, node.future_steps + 1):

            def on_cloud(message: PointCloud2, k: int = k) -> None:
                stamp = messages.seconds(message.header.stamp)
                collected.keep(collected.clouds, k, stamp, read_xyz(message).copy())

            def on_range(message: Image, k: int = k) -> None:
                stamp = messages.seconds(message.header.stamp)
                shape = (message.height, message.width)
                pixels = np.frombuffer(message.data, np.float32).reshape(shape)
                collected.keep(collected.ranges, k, stamp, pixels.copy())

            clouds, ranges = node.cloud_publishers[k - 1], node.range_publishers[k - 1]
            client.create_subscription(PointCloud2, clouds.topic_name, on_cloud, OUTPUT_QOS)
            client.create_subscription(Image, ranges.topic_name, on_range, OUTPUT_QOS)
        publisher = client.create_publisher(PointCloud2, DEFAULT_TOPIC, qos_profile_sensor_data)
        connected(publisher, node.cloud_publishers + node.range_publishers, 30.0)
        for index in tqdm(range(len(sequence)), desc="predicting over DDS", unit="scan"):
            scan = sequence.scan(index)
            header = messages.header(sequence.frame_id, scan.stamp)
            publisher.publish(messages.cloud(header, np.ascontiguousarray(scan.xyz)))
            if index >= node.window.past_steps - 1:
                wait_for(lambda i=index: collected.complete(i, node.future_steps), 60.0)
        return collected, node.statistics(), node.window.past_steps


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
    collected, statistics, past = _predict_drive(args.model, sequence)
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
    future = max(len(steps) for steps in collected.clouds.values())
    evaluated = sorted(last for last in collected.clouds if last + future < len(sequence))
    print("Chamfer distance (m^2) of each predicted step against the scan that really came next")
    print("scans   " + "".join(f"{'t+' + str(k):>9}" for k in range(1, future + 1)))
    for last in evaluated:
        clouds = collected.clouds[last]
        cells = [
            f"{chamfer_distance(clouds[k], truth[last + k].points()):9.3f}"
            if len(clouds[k]) else f"{'empty':>9}"
            for k in range(1, future + 1)
        ]  # fmt: skip
        print(f"{last - past + 1:>2}-{last:<4} " + "".join(cells))

    first = evaluated[0]
    predicted = collected.ranges[first]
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
