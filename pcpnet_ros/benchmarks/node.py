"""End-to-end latency of the predictor node over real DDS, model time subtracted.

The figure is the node's own: from a scan's arrival in the subscription callback to the
publication of its F-th output, minus the model's forward pass, for real 125k-point scans, with a
subscriber on every cloud topic (and, in a second run, on every range-image topic as well). The
model keeps every pixel (the worst case for the clouds: 131,072 points per step). With a semantic
model, two more runs label all F steps and subscribe to every output (clouds with labels, range,
probability and label images), the probability images as float32 and as 8-bit: their figures
subtract both networks' forward passes.

The node registers every scan with KISS-ICP (its default ego-motion) before pushing it: the
end-to-end figure includes that, and the odometry time is printed beside it; the sample is
played forward again and again, each time after a pause, so the odometry starts over instead of
seeing the drive jump back. `ego_motion_timings` registers the same full scans in this process at
several voxel sizes and renders the default model's prior (rigid or moving world) from the poses.

The node runs in a process of its own, as deployed (`ros2 run pcpnet_ros predictor`), with the
shipped Fast DDS profile unless one is set; the scans are published and the outputs received in
this process, one window at a time, and the figures come from the node's /diagnostics. A
subscriber in the node's own process would compete with it for the GIL and charge the receiving
of 52 MB of probabilities a window to the node.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from pcpnet_ros.model.config import PCPNetConfig
    from pcpnet_ros.window import Window

DIAGNOSTICS_PERIOD = 0.2
REPLAY_PAUSE = 20
"""Scan periods between two plays of the sample: a pause, after which the node's odometry
starts over."""
VOXEL_SIZES = (1.0, 1.5)
START_TIMEOUT = 120.0
"""Seconds the node process may take to come up (loading torch and both models on a busy CPU)."""


def dense_model(folder: Path, config: PCPNetConfig | None = None, name: str = "dense") -> Path:
    """A seeded random PCPNet export (small configuration unless `config`) whose mask keeps every
    pixel: the worst case for the node's output path."""
    import torch

    from pcpnet_ros.model.config import SMALL
    from pcpnet_ros.model.export import export_model
    from pcpnet_ros.model.pcpnet import PCPNet

    torch.manual_seed(0)
    model = PCPNet(config or SMALL).eval()
    with torch.no_grad():
        model.output_layer.conv.bias[1] += 3.0
    path = folder / f"{name}.pt"
    weights = {"source": "random", "seed": 0, "trained": False}
    export_model(model, weights, path, log=lambda _: None, verdicts=False)
    return path


def _run(
    model: Path,
    scans: Sequence[npt.NDArray[np.float32]],
    windows: int,
    range_images: bool,
    semantic_model: Path | None = None,
    semantic_encoding: str = "32FC",
) -> dict[str, float]:
    """The node's diagnostics (numbers) after `windows` windows, each awaited in full by a client
    in this process before the next scan is sent; with `semantic_model` every output, its
    probability images in `semantic_encoding`."""
    from pcpnet_ros.benchmarks.processes import predictor_process
    from pcpnet_ros.model.runtime import read_metadata
    from pcpnet_ros.ros.client import ClientTimeoutError, PredictorClient, wait_for
    from pcpnet_ros.ros.local_graph import spun_node

    metadata = read_metadata(model)
    command = [
        sys.executable, "-m", "pcpnet_ros.ros.predictor_node", "--ros-args",
        "-p", f"model_path:={model}", "-p", f"diagnostics_period:={DIAGNOSTICS_PERIOD}",
    ]  # fmt: skip
    if semantic_model is None:
        command += ["-p", "semantics:=false"]
    else:  # every output: clouds with label fields too
        command += [
            "-p", f"semantic_model_path:={semantic_model}", "-p", "cloud_labels:=true",
            "-p", f"semantic_encoding:={semantic_encoding}",
        ]  # fmt: skip
    semantics = semantic_model is not None
    with tempfile.TemporaryDirectory() as folder:
        log = Path(folder) / "predictor.log"
        with predictor_process(command, os.environ, log), spun_node("pcpnet_benchmark") as node:
            client = PredictorClient(
                node, metadata.future_steps, ranges=range_images, semantics=semantics
            )
            try:
                client.wait_connected(START_TIMEOUT)
            except ClientTimeoutError as error:
                raise ClientTimeoutError(f"{error}; its log:\n{log.read_text()}") from None
            past, period = metadata.past_steps, 100_000_000
            kinds: tuple[str, ...] = ("clouds", "ranges") if range_images else ("clouds",)
            kinds += ("semantics", "labels") if semantics else ()
            awaited, number = 0, 0
            while awaited < windows:
                play, index = divmod(number, len(scans))
                stamp_ns = (number + play * REPLAY_PAUSE) * period
                client.publish(scans[index], stamp_ns, "velodyne")
                number += 1
                if index >= past - 1:
                    for kind in kinds:
                        client.wait_window(stamp_ns, period, 30.0, kind)
                    awaited += 1

            def counted() -> bool:
                return client.diagnostics().get("windows_predicted") == str(windows)

            if not wait_for(counted, 10.0, 0.01):
                raise ClientTimeoutError(f"no diagnostics counting {windows} windows in 10 s")
            time.sleep(2 * DIAGNOSTICS_PERIOD)  # the last window's timings follow its counters
            values = client.diagnostics()
    return {key: float(value) for key, value in values.items() if _is_number(value)}


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def node_timings(
    scans: Sequence[npt.NDArray[np.float32]],
    windows: int = 20,
    semantic_model: Path | None = None,
) -> list[str]:
    """Printable rows: callback-to-F-th-output latency minus model time (KISS-ICP included), two
    output sets, and with `semantic_model` a third with every output, minus both networks; then
    KISS-ICP's registration time per voxel size."""
    from pcpnet_ros.ros.node_settings import SEMANTIC_ENCODINGS
    from pcpnet_ros.ros.transport import use_large_data_profile

    profile = use_large_data_profile()  # this process and the node's, before any participant
    rows = [
        f"node end-to-end, {len(scans[0])}-point scans, {windows} windows, dense model; node in "
        f"its own process, Fast DDS profile {profile or 'none (not Fast DDS)'}"
    ]
    with tempfile.TemporaryDirectory() as folder:
        model = dense_model(Path(folder))
        for range_images, label in ((False, "clouds"), (True, "clouds + range images")):
            result = _run(model, scans, windows, range_images)
            rows.append(
                f"  {label:<24} end-to-end minus model {result['overhead_ms']:7.1f} ms   "
                f"(model {result['inference_ms']:.1f} ms, projection {result['projection_ms']:.1f}"
                f" ms, odometry {result['odometry_ms']:.1f} ms, dropped "
                f"{result['windows_dropped']:.0f}, median of last 50)"
            )
        if semantic_model is None:
            rows.append("  semantic outputs: not measured (pass --semantic-model FILE)")
            return rows + ego_motion_timings(scans, prior=_default_prior())
        for encoding in SEMANTIC_ENCODINGS:
            result = _run(model, scans, windows, True, semantic_model, encoding)
            rows.append(
                f"  every output + semantics ({encoding}<C>) end-to-end minus both networks "
                f"{result['overhead_ms']:7.1f} ms   (model {result['inference_ms']:.1f} ms, "
                f"semantic network {result['semantic_inference_ms']:.1f} ms, labelling "
                f"{result['labelling_ms']:.1f} ms in all, projection "
                f"{result['projection_ms']:.1f} ms, odometry {result['odometry_ms']:.1f} ms, "
                f"dropped {result['windows_dropped']:.0f}, median of last 50)"
            )
    return rows + ego_motion_timings(scans, prior=_default_prior())


def _default_prior() -> str:
    """The prior the packaged default model renders (rigid_world for an unconditioned one)."""
    from pcpnet_ros.model.runtime import default_model_path, read_metadata

    return read_metadata(default_model_path()).prior or "rigid_world"


def ego_motion_timings(
    scans: Sequence[npt.NDArray[np.float32]],
    voxel_sizes: Sequence[float] = VOXEL_SIZES,
    plays: int = 2,
    prior: str = "rigid_world",
) -> list[str]:
    """Printable rows: KISS-ICP's time to register one scan as the node does (one StreamOdometry
    over the stream on every POINT_STRIDE-th point, starting over at each of `plays` plays of
    `scans`), per voxel size, the projection's, and the `prior`'s on the windows those
    poses give, on one thread and on the node's PRIOR_RENDER_THREADS (interleaved), and at the
    guessed pose with the older scan rendered ahead on the windows the node predicts before
    their registration (the scan before's guess held: `speculation.guess_holds`): the rest of
    the ego-motion budget, odometry plus prior per scan, or predicted before its registration
    projection plus that prior, KISS-ICP beside them."""
    from pcpnet_ros.odometry import StreamOdometry
    from pcpnet_ros.odometry_process import POINT_STRIDE
    from pcpnet_ros.prior import prior_images
    from pcpnet_ros.range_image import KITTI_HDL64
    from pcpnet_ros.ros.speculation import guess_holds
    from pcpnet_ros.ros.startup import PRIOR_RENDER_THREADS
    from pcpnet_ros.scan import Scan
    from pcpnet_ros.window import ScanWindow, project_scan

    rows = [
        f"KISS-ICP registration, {len(scans[0])}-point scans, 1 point in {POINT_STRIDE} (the "
        f"node's kiss_icp_point_stride), {plays} x {len(scans)} scans, in this process"
    ]
    lanes = sorted({1, PRIOR_RENDER_THREADS})
    prior_times: dict[int, list[float]] = {threads: [] for threads in lanes}
    ahead_times: list[float] = []
    projection_times: list[float] = []
    medians = []
    for voxel_size in voxel_sizes:
        odometry = StreamOdometry(voxel_size=voxel_size)
        window = ScanWindow(past_steps=5)
        times = []
        for _ in range(plays):
            odometry.reset()
            window.reset()
            held = False  # the guess of the scan before held: the node speculates on this one
            for number, points in enumerate(scans):
                guess = odometry.guess()
                start = time.perf_counter()
                pose = odometry.register(points[::POINT_STRIDE])
                times.append((time.perf_counter() - start) * 1e3)
                speculated, held = held, guess is not None and guess_holds(guess, pose)
                if voxel_size != voxel_sizes[0]:
                    continue
                scan = Scan(int(number * 1e8), "velodyne", points)
                start = time.perf_counter()
                projected = project_scan(scan, KITTI_HDL64)
                projection_times.append((time.perf_counter() - start) * 1e3)
                window.push_scan(projected, pose)
                past = window.window()
                for threads in lanes if past is not None else []:
                    start = time.perf_counter()
                    prior_images(prior, past, 5, KITTI_HDL64, threads=threads)
                    prior_times[threads].append((time.perf_counter() - start) * 1e3)
                if past is not None and guess is not None and speculated:
                    ahead_times.append(_prior_ahead(past, guess, prior))
        medians.append(float(np.median(times)))
        rows.append(
            f"  voxel {voxel_size:.1f} m: median {medians[-1]:6.1f} ms, "
            f"90th percentile {np.percentile(times, 90):6.1f} ms"
        )
    for threads, times in prior_times.items():
        rows.append(
            f"prior {prior} (F = 5, {len(times)} windows of voxel {voxel_sizes[0]:.1f} m "
            f"poses) on {threads} thread(s): median {np.median(times):6.1f} ms, 90th percentile "
            f"{np.percentile(times, 90):6.1f} ms"
        )
    node_prior = float(np.median(prior_times[PRIOR_RENDER_THREADS]))
    rows += [
        f"  odometry + prior ({PRIOR_RENDER_THREADS} threads), voxel {voxel_size:.1f} m: "
        f"{median + node_prior:6.1f} ms median per scan (budget 30 ms)"
        for voxel_size, median in zip(voxel_sizes, medians, strict=True)
    ]
    projection = float(np.median(projection_times))
    windows = len(prior_times[PRIOR_RENDER_THREADS])
    if not ahead_times:
        return [
            *rows,
            f"  predicted before its registration: none of {windows} windows (no guess held)",
        ]
    ahead = float(np.median(ahead_times))
    rows.append(
        f"  predicted before its registration ({len(ahead_times)} of {windows} windows: the "
        f"scan before's guess held): projection {projection:.1f} + prior on 1 thread, its older "
        f"scan rendered ahead, {ahead:.1f} = {projection + ahead:6.1f} ms median per scan, "
        "KISS-ICP beside them (budget 30 ms)"
    )
    return rows


def _prior_ahead(past: Window, guess: npt.NDArray[np.float64], prior: str) -> float:
    """Milliseconds of the prior of `past` at its newest scan's guessed pose `guess` on one
    thread, its older scan rendered ahead (untimed: the node renders it while the network of
    the window before runs; for the moving world without the movers found in it then, here
    in the window of the scans before `past`'s newest)."""
    from pcpnet_ros.prior import mover_pixels, prior_images, render_ahead
    from pcpnet_ros.range_image import KITTI_HDL64
    from pcpnet_ros.tracking import find_movers

    assert past.poses is not None and past.xyz is not None
    left_out = None
    if prior == "moving_world":
        before = dataclasses.replace(
            past, ranges=past.ranges[:-1], poses=past.poses[:-1], xyz=past.xyz[:-1]
        )
        left_out = mover_pixels(find_movers(before, KITTI_HDL64), KITTI_HDL64)
    poses = np.concatenate([past.poses[:-1], guess[None]])
    guessed = dataclasses.replace(past, poses=poses)
    ahead = render_ahead(past.ranges[-2], past.xyz[-2], poses[-2], guess, 5, KITTI_HDL64, left_out)
    start = time.perf_counter()
    prior_images(prior, guessed, 5, KITTI_HDL64, ahead=ahead)
    return (time.perf_counter() - start) * 1e3
