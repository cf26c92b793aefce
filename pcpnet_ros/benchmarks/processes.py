"""The predictor as deployed: node, LiDAR publisher and consumer in three processes.

`run_stream` starts the predictor (any command line: `ros2 run pcpnet_ros predictor`, or the
module), plays a KITTI-layout drive into it from a second process at a fixed rate
(`pcpnet_ros.ros.scan_player`), and collects the predicted clouds and the node's diagnostics in
this process. Which Fast DDS profile each process loads comes from the environment it is given.
`stream_timings` compares Fast DDS's defaults with the shipped profile (`benchmark node
--processes`): how many windows were predicted at 10 Hz, dropped, and how late they arrived depend
on the machine, so they are measured there rather than asserted by the tests.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pcpnet_ros.ros.client import Output

__all__ = [
    "StreamRun",
    "cpu_load",
    "labelled_stream_row",
    "predictor_process",
    "run_stream",
    "stream_row",
    "stream_timings",
]

FUTURE_STEPS = 5


@dataclass
class StreamRun:
    """What crossed the processes: the scans sent (stamp -> wall ns), the predicted clouds (and,
    with every output subscribed, label images) received per subscribed step, the node's last
    diagnostics, every (level, message) its diagnostics reported, and its log."""

    sent: dict[int, int]
    period_ns: int
    clouds: dict[int, list[Output]] = field(default_factory=dict)
    labels: dict[int, list[Output]] = field(default_factory=dict)
    diagnostics: dict[str, str] = field(default_factory=dict)
    statuses: set[tuple[int, str]] = field(default_factory=set)
    log: str = ""

    def value(self, key: str) -> int:
        """An integer diagnostics value (0 when absent)."""
        return int(float(self.diagnostics.get(key, "0")))

    def windows(self) -> list[int]:
        """Stamps of the windows' last scans, from the first subscribed step's clouds."""
        step = min(self.clouds)
        return sorted(o.stamp_ns - step * self.period_ns for o in self.clouds[step])


@contextlib.contextmanager
def predictor_process(
    command: Sequence[str], environment: Mapping[str, str], log: Path
) -> Iterator[subprocess.Popen[bytes]]:
    """Run `command` (a predictor) in a session of its own, its output going to `log`; interrupt it
    afterwards (SIGINT as Ctrl-C does, SIGKILL if it has not ended 10 s later)."""
    with log.open("w") as log_file:
        process = subprocess.Popen(
            list(command), env=dict(environment), stdout=log_file, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
    try:
        yield process
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGINT)
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()


def run_stream(
    predictor: Sequence[str],
    environment: Mapping[str, str],
    sequence: Path,
    scans: int = 100,
    rate: float = 10.0,
    drop_every: int = 0,
    timeout: float = 60.0,
    steps: Sequence[int] | None = None,
    every_output: bool = False,
) -> StreamRun:
    """Start `predictor`, play `scans` stamps of `sequence` into it from another process and
    collect the clouds of `steps` (default all) it publishes (`every_output`: subscribed to its
    range, probability and label images too); ClientTimeoutError (with the node's log) if it
    does not come up."""
    from pcpnet_ros.ros.client import ClientTimeoutError, PredictorClient
    from pcpnet_ros.ros.local_graph import spun_node

    workdir = Path(tempfile.mkdtemp(prefix="pcpnet_stream_"))
    node_log = workdir / "predictor.log"
    with (
        predictor_process(predictor, environment, node_log),
        spun_node("pcpnet_stream_collector") as node,
    ):
        client = PredictorClient(
            node,
            FUTURE_STEPS,
            steps=steps,
            ranges=every_output,
            semantics=every_output,
            input_topic=None,
        )
        try:
            client.wait_connected(timeout)
        except ClientTimeoutError as error:
            raise ClientTimeoutError(f"{error}; its log:\n{node_log.read_text()}") from None
        record = workdir / "sent.json"
        player = [
            sys.executable, "-m", "pcpnet_ros.ros.scan_player", str(sequence),
            "--rate", str(rate), "--scans", str(scans), "--drop-every", str(drop_every),
            "--log", str(record),
        ]  # fmt: skip
        subprocess.run(
            player, env=dict(environment), check=True, timeout=timeout + scans / rate,
            capture_output=True,
        )  # fmt: skip
        sent = json.loads(record.read_text())
        with contextlib.suppress(ClientTimeoutError):  # what arrived is the result
            client.wait_settled(timeout)
    run = StreamRun(
        sent={int(k): v for k, v in sent["sent"].items()},
        period_ns=int(sent["period_ns"]),
        clouds={k: client.clouds(k) for k in client.steps},
        labels={k: client.labels(k) for k in client.steps} if every_output else {},
        diagnostics=client.diagnostics(),
        statuses=client.statuses(),
        log=node_log.read_text(),
    )
    shutil.rmtree(workdir, ignore_errors=True)
    return run


def _latencies_ms(run: StreamRun, step: int) -> list[float]:
    """Scan sent -> step `step` of its window received, across the three processes (wall clock)."""
    ahead = step * run.period_ns
    return [
        (o.received_ns - run.sent[o.stamp_ns - ahead]) / 1e6
        for o in run.clouds.get(step, [])
        if o.stamp_ns - ahead in run.sent
    ]


def _median(values: list[float]) -> str:
    return f"{statistics.median(values):4.0f} ms" if values else " n/a"


def stream_row(label: str, run: StreamRun, past: int = 5) -> str:
    """Printable rows: scans delivered, lost, dropped by the busy node and shed by its odometry;
    the windows predicted of those the node formed (its ego-motion restarts the window where
    odometry fails: a looped drive's jump back) and of the stream's, and those it dropped while
    busy; the node's median latency from a scan's arrival
    to the publication of t+1 and t+F and their lead (the step's moment minus its publication,
    negative: late); and, across the three processes, scan sent -> t+1 and t+F received."""
    windows = max(0, len(run.sent) - past + 1)
    formed = sum(run.value(f"windows_{kind}") for kind in ("predicted", "dropped", "failed"))
    diagnostics, last = run.diagnostics, FUTURE_STEPS
    return (
        f"  {label:<18} scans received {run.value('scans_received'):3d}/{len(run.sent)} lost "
        f"{run.value('scans_lost'):3d} (dropped busy {run.value('scans_dropped_busy')}, DDS "
        f"{run.value('scans_lost_in_transport')}), odometry shed {run.value('odometry_shed')}; "
        f"windows predicted {run.value('windows_predicted'):3d}/{formed} formed "
        f"({windows} in the stream, {run.value('odometry_failures')} scans without odometry) "
        f"dropped {run.value('windows_dropped'):3d}, speculated {run.value('windows_speculated')} "
        f"(refuted {run.value('speculations_refuted')}), movers' tracking shed "
        f"{run.value('tracking_shed')} "
        f"(model {diagnostics.get('inference_ms', '?')} ms, "
        f"prior {diagnostics.get('prior_ms', '?')} ms, odometry "
        f"{diagnostics.get('odometry_ms', '?')} ms, projection "
        f"{diagnostics.get('projection_ms', '?')} ms; scan -> window handed "
        f"{diagnostics.get('intake_ms', '?')} ms, waited {diagnostics.get('queued_ms', '?')} ms)\n"
        f"  {'':<18} node: arrival -> t+1 published {diagnostics.get('latency_ms_t1', '?')} ms "
        f"(lead {diagnostics.get('lead_ms_t1', '?')} ms), t+{last} "
        f"{diagnostics.get(f'latency_ms_t{last}', '?')} ms (lead "
        f"{diagnostics.get(f'lead_ms_t{last}', '?')} ms); scan sent -> t+1 received "
        f"{_median(_latencies_ms(run, 1))}, t+{last} {_median(_latencies_ms(run, last))} "
        "(medians)"
    )


def labelled_stream_row(label: str, run: StreamRun, past: int = 5) -> str:
    """One printable row of a run with every output subscribed: `stream_row`'s clouds, then the
    label images of t+1 received, the windows the labelling stage skipped, and the node's median
    latency from a scan's arrival to its window's label images."""
    seconds = len(run.sent) * run.period_ns / 1e9
    labelled = len(run.labels.get(1, []))
    return (
        f"{stream_row(label, run, past)}\n"
        f"  {'':<18} label images t+1 {labelled:3d} ({labelled / seconds:.1f} per s), "
        f"predictions skipped by the labeller {run.value('windows_labelling_skipped'):3d}, "
        f"scan -> labels {run.diagnostics.get('label_latency_ms', '?')} ms, labelling "
        f"{run.diagnostics.get('labelling_ms', '?')} ms (medians)"
    )


@contextlib.contextmanager
def cpu_load(processes: int) -> Iterator[None]:
    """`processes` CPU-bound processes (busy loops, as a robot's other nodes) while inside."""
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(processes)]
    try:
        yield
    finally:
        for process in busy:
            process.kill()
            process.wait()


STREAM_RUNS = ("defaults", "profile", "pcpnet", "packaged")
"""The runs of stream_timings, in order: Fast DDS defaults and the shipped profile (the dense
model), the PCPNet with its clouds, the packaged models with every output."""


def stream_timings(
    sequence: Path,
    model: Path,
    scans: int = 100,
    load: int = 0,
    pcpnet: Path | None = None,
    runs: Sequence[str] = STREAM_RUNS,
    parameters: Sequence[str] = (),
) -> list[str]:
    """Printable rows of the chosen `runs` (STREAM_RUNS): delivery, windows and latency at 10
    Hz, Fast DDS defaults vs the profile (the dense `model`, clouds only), then the packaged
    PCPNet (or the `pcpnet` file) with its clouds and with the packaged segmentation every
    output subscribed, on this machine's CPU, with `load` CPU-bound processes beside them and
    the node's `parameters` (NAME:=VALUE) in every run."""
    from pcpnet_ros.benchmarks.core import cpu_description
    from pcpnet_ros.ros.transport import (
        large_data_profile,
        profile_environment,
        write_defaults_profile,
    )

    given = [argument for parameter in parameters for argument in ("-p", parameter)]
    predictor = [
        sys.executable, "-m", "pcpnet_ros.ros.predictor_node", "--ros-args", *given,
        "-p", f"model_path:={model}", "-p", "diagnostics_period:=0.5",
    ]  # fmt: skip
    rows = [
        f"node across processes: {scans} scans of {sequence} at 10 Hz from another process, "
        f"model {model.name}; {cpu_description()}; {load} CPU-bound process(es) beside"
        + (f"; node parameters {' '.join(parameters)}" if parameters else "")
    ]
    packaged = [*predictor[: 4 + len(given)], "-p", "diagnostics_period:=0.5"]  # default model
    if pcpnet is not None:
        packaged += ["-p", f"model_path:={pcpnet}"]
        rows.append(f"PCPNet model {pcpnet}")
    environment = profile_environment(large_data_profile())
    with tempfile.TemporaryDirectory() as folder, cpu_load(load):
        defaults = write_defaults_profile(Path(folder) / "defaults.xml")
        profiles = {
            "defaults": ("Fast DDS defaults", defaults),
            "profile": ("shipped profile", large_data_profile()),
        }
        for name, (label, profile) in profiles.items():
            if name in runs:
                run = run_stream(predictor, profile_environment(profile), sequence, scans)
                rows.append(stream_row(label, run))
        if "pcpnet" in runs:
            clouds = [*packaged, "-p", "semantics:=false"]
            run = run_stream(clouds, environment, sequence, scans)
            rows.append(stream_row("default PCPNet", run))
        if "packaged" in runs:
            run = run_stream(packaged, environment, sequence, scans, every_output=True)
            rows.append(labelled_stream_row("packaged models", run))
    return rows
