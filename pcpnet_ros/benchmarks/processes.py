"""The predictor as deployed: node, LiDAR publisher and consumer in three processes.

`run_stream` starts the predictor (any command line: `ros2 run pcpnet_ros predictor`, or the
module), plays a KITTI-layout drive into it from a second process at a fixed rate
(`pcpnet_ros.ros.scan_player`), and collects the predicted clouds and the node's diagnostics in
this process. Which Fast DDS profile each process loads comes from the environment it is given.
`stream_timings` compares Fast DDS's defaults with the shipped profile (`benchmark node
--processes`).
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["StreamRun", "run_stream", "stream_timings"]

FUTURE_STEPS = 5


@dataclass
class StreamRun:
    """What crossed the processes: the scans sent (stamp -> wall ns), the predicted clouds received
    per step (stamp, wall ns at receipt, points), the node's last diagnostics and its log."""

    sent: dict[int, int]
    period_ns: int
    clouds: dict[int, list[tuple[int, int, int]]] = field(default_factory=dict)
    diagnostics: dict[str, str] = field(default_factory=dict)
    log: str = ""

    def value(self, key: str) -> int:
        """An integer diagnostics value (0 when absent)."""
        return int(float(self.diagnostics.get(key, "0")))

    def windows(self) -> list[int]:
        """Stamps of the windows' last scans, from step 1's clouds."""
        return sorted(stamp - self.period_ns for stamp, _, _ in self.clouds.get(1, []))


class _Collector:
    """Subscriptions of this process to the predictor's clouds and diagnostics."""

    def __init__(self, node: Any, steps: int) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import PointCloud2

        from pcpnet_ros.ros import messages
        from pcpnet_ros.ros.local_graph import OUTPUT_QOS

        self.lock = threading.Lock()
        self.clouds: dict[int, list[tuple[int, int, int]]] = {k: [] for k in range(1, steps + 1)}
        self.diagnostics: dict[str, str] = {}
        for k in self.clouds:

            def on_cloud(message: PointCloud2, k: int = k) -> None:
                entry = (messages.nanoseconds(message.header.stamp), time.time_ns(), message.width)
                with self.lock:
                    self.clouds[k].append(entry)

            node.create_subscription(
                PointCloud2, f"/pcpnet/future_cloud_t{k}", on_cloud, OUTPUT_QOS
            )

        def on_diagnostics(message: DiagnosticArray) -> None:
            for status in message.status:
                if status.name == "pcpnet_ros: predictor":
                    with self.lock:
                        self.diagnostics = {v.key: v.value for v in status.values}
                        self.diagnostics["level"] = str(int.from_bytes(status.level, "little"))
                        self.diagnostics["message"] = status.message

        node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 10)

    def snapshot(self) -> tuple[dict[int, list[tuple[int, int, int]]], dict[str, str]]:
        with self.lock:
            return {k: list(v) for k, v in self.clouds.items()}, dict(self.diagnostics)


def _wait(condition: Any, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return bool(condition())


def run_stream(
    predictor: Sequence[str],
    environment: Mapping[str, str],
    sequence: Path,
    scans: int = 100,
    rate: float = 10.0,
    drop_every: int = 0,
    timeout: float = 60.0,
) -> StreamRun:
    """Start `predictor`, play `scans` stamps of `sequence` into it from another process and
    collect what it publishes; RuntimeError (with the node's log) if it does not come up."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    workdir = Path(tempfile.mkdtemp(prefix="pcpnet_stream_"))
    node_log = workdir / "predictor.log"
    with node_log.open("w") as log_file:
        process = subprocess.Popen(
            list(predictor), env=dict(environment), stdout=log_file, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
    context = Context()
    rclpy.init(context=context)
    client: Any = rclpy.create_node("pcpnet_stream_collector", context=context)
    collector = _Collector(client, FUTURE_STEPS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(client)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        topics = [f"/pcpnet/future_cloud_t{k}" for k in range(1, FUTURE_STEPS + 1)]
        if not _wait(lambda: all(client.count_publishers(t) for t in topics), timeout):
            raise RuntimeError(f"the predictor did not come up:\n{node_log.read_text()}")
        time.sleep(1.0)  # the predictor's side of our subscriptions
        record = workdir / "sent.json"
        player = [
            sys.executable, "-m", "pcpnet_ros.ros.scan_player", str(sequence), "--rate", str(rate),
            "--scans", str(scans), "--drop-every", str(drop_every), "--log", str(record),
        ]  # fmt: skip
        subprocess.run(
            player, env=dict(environment), check=True, timeout=timeout + scans / rate,
            capture_output=True,
        )  # fmt: skip
        sent = json.loads(record.read_text())

        def settled() -> bool:
            """The node's counters stopped moving and every predicted window arrived."""
            before = collector.snapshot()[1].get("scans_received")
            time.sleep(1.0)
            clouds, diagnostics = collector.snapshot()
            predicted = int(diagnostics.get("windows_predicted", "-1"))
            steady = before is not None and diagnostics.get("scans_received") == before
            return steady and predicted == len(clouds[FUTURE_STEPS])

        _wait(settled, 20.0)
        clouds, diagnostics = collector.snapshot()
    finally:
        executor.shutdown(timeout_sec=1.0)
        spinner.join(2.0)
        client.destroy_node()
        rclpy.shutdown(context=context)
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGINT)
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
    return StreamRun(
        sent={int(k): v for k, v in sent["sent"].items()},
        period_ns=int(sent["period_ns"]),
        clouds=clouds,
        diagnostics=diagnostics,
        log=node_log.read_text(),
    )


def _latencies_ms(run: StreamRun) -> list[float]:
    """Scan sent -> its window's last step received, across the three processes (wall clock)."""
    return [
        (received - run.sent[stamp - FUTURE_STEPS * run.period_ns]) / 1e6
        for stamp, received, _ in run.clouds.get(FUTURE_STEPS, [])
        if stamp - FUTURE_STEPS * run.period_ns in run.sent
    ]


def stream_timings(sequence: Path, model: Path, scans: int = 100) -> list[str]:
    """Printable rows: delivery, windows and latency at 10 Hz, Fast DDS defaults vs the profile."""
    from pcpnet_ros.ros.transport import (
        large_data_profile,
        profile_environment,
        write_defaults_profile,
    )

    predictor = [
        sys.executable, "-m", "pcpnet_ros.ros.predictor_node", "--ros-args",
        "-p", f"model_path:={model}", "-p", "diagnostics_period:=0.5",
    ]  # fmt: skip
    rows = [f"node across processes: {scans} scans of {sequence} at 10 Hz from another process"]
    with tempfile.TemporaryDirectory() as folder:
        profiles = {
            "Fast DDS defaults": write_defaults_profile(Path(folder) / "defaults.xml"),
            "shipped profile": large_data_profile(),
        }
        for label, profile in profiles.items():
            run = run_stream(predictor, profile_environment(profile), sequence, scans)
            latencies = _latencies_ms(run)
            median = f"{statistics.median(latencies):6.0f} ms" if latencies else "     n/a"
            rows.append(
                f"  {label:<18} scans received {run.value('scans_received'):3d}/{len(run.sent)}"
                f"  lost {run.value('scans_lost'):3d}  windows predicted"
                f" {run.value('windows_predicted'):3d} dropped {run.value('windows_dropped'):2d}"
                f"  scan sent -> t+5 received {median} (median)"
            )
    return rows
