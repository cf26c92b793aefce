"""A source's scans into a running predictor, its predictions back: what `evaluate --live` and the
demo score against the offline pipeline and the baselines.

The scans are published from this process at the source's pace (or by `play`, e.g. `replay` in
another process); the predicted range images come back through `PredictorClient`. Each output is
matched to the window it predicts by its stamp: step k of the window ending at scan s is stamped
s + k * period (the node's default stamp_mode `future`), matched to the source scan nearest to
stamp - k * period with the source's median spacing as period, within half a period.

What the node did is reported against what the source offered, so that a busy node (one slower
than the scans, or sharing its CPU) is scored only on the windows it published, and says so.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from pcpnet_ros.evaluation import Evaluation, EvaluationConfig, EvaluationError, evaluate
from pcpnet_ros.evaluation.methods import NODE, recorded
from pcpnet_ros.evaluation.windows import EvaluationWindow
from pcpnet_ros.range_image import EMPTY
from pcpnet_ros.ros.client import Output, PredictorClient
from pcpnet_ros.ros.local_graph import spun_node
from pcpnet_ros.ros.topics import DEFAULT_TOPIC
from pcpnet_ros.ros.transport import use_large_data_profile
from pcpnet_ros.sources import ScanSource
from pcpnet_ros.window import ScanWindow

__all__ = [
    "LiveEvaluation",
    "LivePredictions",
    "collect_predictions",
    "evaluate_live",
    "stream_windows",
]


def stream_windows(stamps: npt.NDArray[np.int64], past: int, period_ns: int) -> int:
    """How many windows of `past` consecutive scans the stamps hold: those the node forms when it
    receives every scan (a spacing above its max_gap_factor periods breaks a window)."""
    starts = np.ones(len(stamps), dtype=bool)  # each scan that starts a run of consecutive ones
    starts[1:] = np.diff(stamps) > ScanWindow.max_gap_factor * period_ns
    run, windows = 0, 0
    for start in starts:
        run = 1 if start else run + 1
        windows += run >= past
    return windows


@dataclass(frozen=True)
class LivePredictions:
    """What came back from the node: its complete windows (last scan stamp -> masked range
    [F, H, W], -1 rejected), the last stamps of windows whose steps did not all arrive and of
    windows a step of which arrived more than once, the stamps of outputs that match no scan of
    the source, and its last diagnostics; `scans` and `windows` are what the source offered
    (its scans, its windows of P consecutive scans)."""

    ranges: dict[int, npt.NDArray[np.float32]]
    incomplete: list[int]
    repeated: list[int]
    unmatched: list[int]
    diagnostics: dict[str, str]
    scans: int
    windows: int

    def count(self, key: str) -> int:
        """An integer value of the node's diagnostics (0 when absent)."""
        return int(float(self.diagnostics.get(key, "0")))


def _publish(client: PredictorClient, source: ScanSource, rate: float) -> None:
    """Every scan of `source` at its recorded pace divided by `rate`."""
    start, first = time.monotonic(), None
    for scan in source:
        first = scan.stamp_ns if first is None else first
        delay = start + (scan.stamp_ns - first) / 1e9 / rate - time.monotonic()
        time.sleep(max(0.0, delay))
        client.publish(scan.xyz, scan.stamp_ns, scan.frame_id)


def _match(
    outputs: dict[int, list[Output]], stamps: npt.NDArray[np.int64], period: int
) -> tuple[dict[int, dict[int, list[Output]]], list[int]]:
    """The outputs per window (last scan stamp -> step -> outputs received) and the stamps of
    those that match no scan of the source."""
    windows: dict[int, dict[int, list[Output]]] = {}
    unmatched = []
    for step, received in outputs.items():
        for output in received:
            wanted = output.stamp_ns - step * period
            index = int(np.argmin(np.abs(stamps - wanted)))
            if abs(int(stamps[index]) - wanted) < period // 2:
                windows.setdefault(int(stamps[index]), {}).setdefault(step, []).append(output)
            else:
                unmatched.append(output.stamp_ns)
    return windows, sorted(unmatched)


def collect_predictions(
    source: ScanSource,
    future_steps: int,
    past_steps: int,
    *,
    play: Callable[[], object] | None = None,
    rate: float = 1.0,
    topic: str = DEFAULT_TOPIC,
    timeout: float = 60.0,
) -> LivePredictions:
    """Play `source` into the predictor listening on `topic` (or let `play` do it) and collect
    the range images it predicts; ClientTimeoutError when no predictor answers."""
    stamps = np.array([scan.stamp_ns for scan in source], dtype=np.int64)
    period = int(np.median(np.diff(stamps))) if len(stamps) > 1 else 100_000_000
    use_large_data_profile()
    with spun_node("pcpnet_live_evaluation") as node:
        client = PredictorClient(
            node, future_steps, clouds=False, ranges=True, keep=True,
            input_topic=topic if play is None else None,
        )  # fmt: skip
        client.wait_connected(timeout)
        if play is None:
            _publish(client, source, rate)
        else:
            play()
        diagnostics = client.wait_settled(timeout)
        outputs = {step: client.ranges(step) for step in client.steps}
    windows, unmatched = _match(outputs, stamps, period)
    complete = {
        last: np.stack(
            [np.where(s[k][0].kept() > 0, s[k][0].kept(), np.float32(EMPTY)) for k in sorted(s)]
        )
        for last, s in windows.items()
        if len(s) == future_steps
    }
    return LivePredictions(
        ranges=complete,
        incomplete=sorted(set(windows) - set(complete)),
        repeated=sorted(last for last, s in windows.items() if any(len(o) > 1 for o in s.values())),
        unmatched=unmatched,
        diagnostics=diagnostics,
        scans=len(stamps),
        windows=stream_windows(stamps, past_steps, period),
    )


@dataclass(frozen=True)
class LiveEvaluation:
    """An evaluation with the node's column, scored on the windows the node published; what the
    node did (its predictions and diagnostics); and the last stamps of the windows with true
    future scans that it left without a prediction (`missed`)."""

    evaluation: Evaluation
    live: LivePredictions
    missed: list[int]

    def record(self) -> dict[str, Any]:
        """What the source offered, what the node did and what was scored, as JSON values."""
        live = self.live
        predicted, dropped = live.count("windows_predicted"), live.count("windows_dropped")
        failed = live.count("windows_failed")
        return {
            "scans": live.scans,
            "windows": live.windows,
            "scans_received": live.count("scans_received"),
            "scans_lost": live.count("scans_lost"),
            "windows_predicted": predicted,
            "windows_dropped": dropped,
            "windows_failed": failed,
            "windows_not_formed": live.windows - predicted - dropped - failed,
            "complete": sorted(live.ranges),
            "incomplete": live.incomplete,
            "repeated": live.repeated,
            "unmatched": live.unmatched,
            "scored": [window.stamp_ns for window in self.evaluation.windows],
            "missed": self.missed,
            "diagnostics": live.diagnostics,
        }

    def summary(self) -> str:
        """Six lines: what the source offered, what the node did with it, how late, the
        ego-motion it used, what came back and what was scored."""
        r, diagnostics = self.record(), self.live.diagnostics
        steps = [int(key[len("lead_ms_t") :]) for key in diagnostics if key.startswith("lead_ms_t")]
        latency = "no step published"
        if steps:
            first, last = min(steps), max(steps)
            latency = (
                f"scan arrival -> t+{first} published {diagnostics[f'latency_ms_t{first}']} ms "
                f"(lead {diagnostics[f'lead_ms_t{first}']} ms), t+{last} "
                f"{diagnostics[f'latency_ms_t{last}']} ms (lead {diagnostics[f'lead_ms_t{last}']}"
                " ms); a negative lead: published after the moment it predicts (medians)"
            )
        missed = f" (last scan stamps {self.missed[:10]})" if self.missed else ""
        faults = f", {len(r['repeated'])} twice" if r["repeated"] else ""
        faults += f"; {len(r['unmatched'])} outputs matched no scan" if r["unmatched"] else ""
        return "\n".join(
            [
                f"live: the source's {r['scans']} scans hold {r['windows']} windows of consecutive"
                f" scans; the node received {r['scans_received']} scans ({r['scans_lost']} lost "
                "on the way)",
                f"live: the node predicted {r['windows_predicted']} windows and dropped "
                f"{r['windows_dropped']} while busy with an earlier one (model "
                f"{diagnostics.get('inference_ms', '?')} ms, its own overhead "
                f"{diagnostics.get('overhead_ms', '?')} ms per window; a scan every "
                f"{diagnostics.get('scan_period_s', '?')} s); {r['windows_failed']} failed, "
                f"{r['windows_not_formed']} never formed (scans missing)",
                f"live: its latency: {latency}",
                f"live: its ego-motion: {diagnostics.get('odometry_source', '?')} "
                f"({diagnostics.get('odometry_published', '0')} poses published on "
                f"pcpnet/odometry, {diagnostics.get('odometry_failures', '0')} scans without; "
                f"odometry {diagnostics.get('odometry_ms', '-')} ms a scan); "
                f"{diagnostics.get('windows_standing', '0')} windows standing (the newest scan)",
                f"live: {len(r['complete'])} of its windows came back complete, "
                f"{len(r['incomplete'])} incomplete{faults}",
                f"live: scored the node on the {len(r['scored'])} of its windows with true future "
                f"scans, the other methods on the same windows; {len(self.missed)} such windows "
                f"had no prediction{missed}",
            ]
        )


def evaluate_live(
    source: ScanSource,
    config: EvaluationConfig,
    *,
    play: Callable[[], object] | None = None,
    rate: float = 1.0,
    topic: str = DEFAULT_TOPIC,
    timeout: float = 60.0,
    picture: int = 0,
) -> LiveEvaluation:
    """Play `source` into the running predictor (or let `play` do it) and score what it
    published (column `node`) beside `config`'s methods, on the windows it predicted."""
    metadata = config.metadata
    live = collect_predictions(
        source, metadata.future_steps, metadata.past_steps, play=play, rate=rate, topic=topic,
        timeout=timeout,
    )  # fmt: skip
    missed: list[int] = []

    def predicted(window: EvaluationWindow) -> bool:
        if window.past.stamp_ns not in live.ranges:
            missed.append(window.past.stamp_ns)
        return window.past.stamp_ns in live.ranges

    extra = {NODE: recorded(metadata.geometry, live.ranges)}
    try:
        evaluation = evaluate(source, config, picture=picture, extra=extra, only=predicted)
    except EvaluationError:
        if not missed:
            raise
        raise EvaluationError(
            f"{source}: the node predicted none of the {len(missed)} windows with true future "
            f"scans ({len(live.ranges)} predicted in all): a node behind the stream predicts "
            "the newest window only; play more scans"
        ) from None
    return LiveEvaluation(evaluation, live, missed)
