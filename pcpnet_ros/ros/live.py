"""A source's scans into a running predictor, its predictions back: what `evaluate --live` and the
demo score against the offline pipeline and the baselines.

The scans are published from this process at the source's pace (or by `play`, e.g. `replay` in
another process); the predicted range images come back through `PredictorClient`. Each output is
matched to the window it predicts by its stamp: step k of the window ending at scan s is stamped
s + k * period (the node's default stamp_mode `future`), matched to the source scan nearest to
stamp - k * period with the source's median spacing as period, within half a period.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pcpnet_ros.evaluation import Evaluation, EvaluationConfig, evaluate
from pcpnet_ros.evaluation.methods import NODE, recorded
from pcpnet_ros.pipeline import EvaluationWindow
from pcpnet_ros.range_image import EMPTY
from pcpnet_ros.ros.client import PredictorClient
from pcpnet_ros.ros.local_graph import spun_node
from pcpnet_ros.ros.predictor_node import DEFAULT_TOPIC
from pcpnet_ros.ros.transport import use_large_data_profile
from pcpnet_ros.sources import ScanSource

__all__ = ["LiveEvaluation", "LivePredictions", "collect_predictions", "evaluate_live"]


@dataclass(frozen=True)
class LivePredictions:
    """The node's complete windows (last scan stamp -> masked range [F, H, W], -1 rejected), the
    stamps of the windows whose steps did not all arrive, and its last diagnostics."""

    ranges: dict[int, npt.NDArray[np.float32]]
    incomplete: list[int]
    diagnostics: dict[str, str]


def _publish(client: PredictorClient, source: ScanSource, rate: float) -> None:
    """Every scan of `source` at its recorded pace divided by `rate`."""
    start, first = time.monotonic(), None
    for scan in source:
        first = scan.stamp_ns if first is None else first
        delay = start + (scan.stamp_ns - first) / 1e9 / rate - time.monotonic()
        time.sleep(max(0.0, delay))
        client.publish(scan.xyz, scan.stamp_ns, scan.frame_id)


def collect_predictions(
    source: ScanSource,
    future_steps: int,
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
        windows: dict[int, dict[int, npt.NDArray[np.float32]]] = {}
        for step in range(1, future_steps + 1):
            for output in client.ranges(step):
                wanted = output.stamp_ns - step * period
                index = int(np.argmin(np.abs(stamps - wanted)))
                if abs(int(stamps[index]) - wanted) < period // 2:
                    windows.setdefault(int(stamps[index]), {})[step] = output.kept()
    complete = {
        last: np.stack([np.where(steps[k] > 0, steps[k], np.float32(EMPTY)) for k in sorted(steps)])
        for last, steps in windows.items()
        if len(steps) == future_steps
    }
    incomplete = sorted(set(windows) - set(complete))
    return LivePredictions(complete, incomplete, diagnostics)


@dataclass(frozen=True)
class LiveEvaluation:
    """An evaluation with the node's column, and what the node did: its predictions (and
    diagnostics) and the stamps of scored-able windows it left without a prediction."""

    evaluation: Evaluation
    live: LivePredictions
    missed: list[int]

    def summary(self) -> str:
        """One line on what the node published and what was scored."""
        diagnostics = self.live.diagnostics
        missed = f" (last scan stamps {self.missed[:10]})" if self.missed else ""
        return (
            f"live: the node published {len(self.live.ranges)} windows "
            f"({diagnostics.get('windows_dropped', '?')} dropped by the node, "
            f"{len(self.live.incomplete)} incomplete; model {diagnostics.get('inference_ms', '?')}"
            f" ms, its own overhead {diagnostics.get('overhead_ms', '?')} ms per window); scored "
            f"the {len(self.evaluation.windows)} of them with true future scans; "
            f"{len(self.missed)} such windows had no prediction{missed}"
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
        source, metadata.future_steps, play=play, rate=rate, topic=topic, timeout=timeout
    )
    missed: list[int] = []

    def predicted(window: EvaluationWindow) -> bool:
        if window.past.stamp_ns not in live.ranges:
            missed.append(window.past.stamp_ns)
        return window.past.stamp_ns in live.ranges

    extra = {NODE: recorded(metadata.geometry, live.ranges)}
    evaluation = evaluate(source, config, picture=picture, extra=extra, only=predicted)
    return LiveEvaluation(evaluation, live, missed)
