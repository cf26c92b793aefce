"""The predictor's diagnostics: counters, recent loss, latency medians and the DiagnosticStatus.

Thread-safe: the subscription callback, the worker and the diagnostics timer all count here.
"""

from __future__ import annotations

import collections
import statistics
import threading
import time
from typing import TYPE_CHECKING, Any

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from pcpnet_ros.predictor import Prediction
from pcpnet_ros.window import Arrival, Window

if TYPE_CHECKING:
    from pcpnet_ros.semantics.labelling import Labelling

__all__ = [
    "HIGH_LOSS_FRACTION",
    "LOSS_WINDOW_S",
    "ODOMETRY_FAILED",
    "ODOMETRY_MISSING",
    "TRANSPORT_HINT",
    "Diagnostics",
    "Timings",
    "loss_cause",
]

LOSS_WINDOW_S = 10.0
"""Scans lost per second and the loss fraction are measured over this many recent seconds."""
HIGH_LOSS_FRACTION = 0.05
TRANSPORT_HINT = "see README, section 'Large clouds across processes'"
STATUS_NAME = "pcpnet_ros: predictor"
ODOMETRY_FAILED, ODOMETRY_MISSING = "odometry_failed", "odometry_missing"
"""Rejection reasons of scans without ego-motion: registration failed or jumped, or no odometry
message matched the scan's stamp; `odometry_failures` counts both."""


def loss_cause(dropped_busy: int, lost_in_transport: int) -> str:
    """What lost scans are put down to, from what the node sees: scans its intake dropped while
    starved of CPU, samples DDS reported lost in transport (a gap in the writer's sequence), or
    neither, when the scans never reached this node's reader."""
    causes = []
    if dropped_busy:
        causes.append(f"{dropped_busy} dropped by this node, starved of CPU for seconds")
    if lost_in_transport:
        causes.append(f"{lost_in_transport} reported lost in transport by DDS ({TRANSPORT_HINT})")
    if causes:
        return "; ".join(causes)
    return (
        "this node was keeping up and DDS reported no loss: the publisher did not send them, or "
        f"they were lost before reaching this node's reader ({TRANSPORT_HINT})"
    )


class Timings:
    """Rolling medians of the last few latencies, in milliseconds."""

    def __init__(self, size: int = 50) -> None:
        self._values: dict[str, collections.deque[float]] = collections.defaultdict(
            lambda: collections.deque(maxlen=size)
        )
        self._lock = threading.Lock()

    def add(self, name: str, milliseconds: float) -> None:
        with self._lock:
            self._values[name].append(milliseconds)

    def medians(self) -> dict[str, float]:
        with self._lock:
            return {name: statistics.median(v) for name, v in self._values.items() if v}

    def median(self, name: str) -> float:
        """The median of `name`'s latencies, 0 before the first."""
        with self._lock:
            values = self._values.get(name)
            return statistics.median(values) if values else 0.0


class _RecentCounts:
    """Event counts over the last `window_s` seconds (monotonic clock)."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self._events: collections.deque[tuple[float, str, int]] = collections.deque()
        self._lock = threading.Lock()

    def add(self, name: str, count: int = 1) -> None:
        with self._lock:
            self._events.append((time.monotonic(), name, count))

    def totals(self) -> collections.Counter[str]:
        horizon = time.monotonic() - self.window_s
        with self._lock:
            while self._events and self._events[0][0] < horizon:
                self._events.popleft()
            totals: collections.Counter[str] = collections.Counter()
            for _, name, count in self._events:
                totals[name] += count
        return totals


class Diagnostics:
    """What the node counts (scans, rejections by reason, resets by reason, windows, outputs,
    odometry, memory trims) and its latency medians; `statistics` is /diagnostics' table."""

    def __init__(self, semantics: bool) -> None:
        self.semantics = semantics
        self.timings = Timings()
        self._recent = _RecentCounts(LOSS_WINDOW_S)
        self._lock = threading.Lock()
        self._counters: collections.Counter[str] = collections.Counter()
        self._rejections: collections.Counter[str] = collections.Counter()
        self._resets: collections.Counter[str] = collections.Counter()

    def count(self, name: str, number: int = 1) -> None:
        """Add `number` to counter `name` (received, failed, memory_trims, transport_lost,
        odometry_received, odometry_published, odometry_shed, odometry_restarts, speculated,
        speculation_refuted, superseded: a window the intake did not hand on, the stream's
        next scan waiting already to be predicted at its guess; windows_dropped counts it;
        tracking_shed: a window predicted without the moving world's tracker, late)."""
        with self._lock:
            self._counters[name] += number

    def counter(self, name: str) -> int:
        """The value of counter `name` (0 before its first count)."""
        with self._lock:
            return self._counters[name]

    def reject(self, reason: str) -> None:
        with self._lock:
            self._rejections[reason] += 1

    def arrival(self, pushed: Arrival, kept: bool = True) -> None:
        """Count what pushing (`kept`) or skipping a scan into the window did."""
        with self._lock:
            if pushed.duplicate:
                self._counters["duplicates"] += 1
            elif kept:
                self._counters["buffered"] += 1
            self._counters["lost"] += pushed.lost
            if pushed.reset is not None:
                self._resets[pushed.reset.name] += 1
        self._recent.add("buffered", int(kept and not pushed.duplicate))
        self._recent.add("lost", pushed.lost)

    def record_step(self, window: Window, step: int, arrival: float) -> None:
        """Step `step` (1..F) of `window` is out: its latency from the scan's arrival (at
        `arrival`, perf_counter) and its lead, how long before the moment it predicts (k scan
        periods after the scan) it was out for a scan that arrives at its stamp (clock-free:
        a replayed bag's stamps are not the node's time)."""
        latency_ms = (time.perf_counter() - arrival) * 1e3
        ahead_ms = (window.future_stamp_ns(step) - window.stamp_ns) / 1e6
        self.timings.add(f"latency_ms_t{step}", latency_ms)
        self.timings.add(f"lead_ms_t{step}", ahead_ms - latency_ms)

    def record_window(
        self,
        prediction: Prediction,
        published: collections.Counter[str],
        arrival: float,
        prior: bool,
    ) -> None:
        """Count one published window (a standing sensor's: no network call) and the outputs of
        each kind it published, and time it: the network (`prior`: and the prior's rendering),
        its labelling when it was labelled with it, its latency and what was not the networks."""
        latency = time.perf_counter() - arrival
        semantics = prediction.semantics
        with self._lock:
            self._counters["predicted"] += 1
            self._counters["standing"] += prediction.standing
            self._count_published(published, labelled=semantics is not None)
        model_ms = prediction.model_seconds * 1e3
        networks_ms = model_ms + (semantics.network_seconds * 1e3 if semantics else 0.0)
        if not prediction.standing:  # a standing window runs neither
            self.timings.add("inference_ms", model_ms)
            if prior:
                self.timings.add("prior_ms", prediction.prior_seconds * 1e3)
        if semantics is not None:
            self._time_labelling(semantics, latency)
        self.timings.add("end_to_end_ms", latency * 1e3)
        self.timings.add("overhead_ms", latency * 1e3 - networks_ms)

    def record_labels(
        self, semantics: Labelling, published: collections.Counter[str], arrival: float
    ) -> None:
        """Count one window labelled by the labelling stage and the images it published, and
        time its labelling."""
        with self._lock:
            self._count_published(published, labelled=True)
        self._time_labelling(semantics, time.perf_counter() - arrival)

    def _time_labelling(self, semantics: Labelling, latency: float) -> None:
        self.timings.add("labelling_ms", semantics.seconds * 1e3)
        self.timings.add("semantic_inference_ms", semantics.network_seconds * 1e3)
        self.timings.add("label_latency_ms", latency * 1e3)

    def _count_published(self, published: collections.Counter[str], labelled: bool) -> None:
        for kind, count in published.items():
            self._counters[f"{kind}_published"] += count
        self._counters["labelled"] += labelled

    def recent_loss(self) -> tuple[float, float]:
        """(scans lost per second, lost fraction of the scans sent) over the last LOSS_WINDOW_S."""
        totals = self._recent.totals()
        lost, kept = totals["lost"], totals["buffered"]
        return lost / LOSS_WINDOW_S, lost / (lost + kept) if lost + kept else 0.0

    def statistics(
        self,
        period_ns: int | None,
        windows_dropped: int,
        model_trained: bool,
        doubted_period_ns: int | None = None,
        labelling_skipped: int = 0,
        dropped_busy: int = 0,
        pending: int = 0,
    ) -> dict[str, Any]:
        """Counters and latency medians, as reported on /diagnostics; `doubted_period_ns` is
        ScanWindow.doubted_period_ns (0 s in the values when there is none);
        `labelling_skipped` the predictions the labelling stage skipped for a newer one;
        `dropped_busy` the scans the intake dropped from its full queue; `pending` the scans
        and windows its stages hold (work_pending: 0 once everything received is handled)."""
        lost_per_s, lost_fraction = self.recent_loss()
        with self._lock:
            counters = self._counters
            values: dict[str, Any] = {
                "scans_received": counters["received"],
                "scans_buffered": counters["buffered"],
                "scans_rejected": sum(self._rejections.values()),
                "scans_duplicate": counters["duplicates"],
                "scans_lost": counters["lost"],
                "scans_dropped_busy": dropped_busy,
                "scans_lost_in_transport": counters["transport_lost"],
                "scans_lost_per_s": round(lost_per_s, 2),
                "scans_lost_fraction": round(lost_fraction, 4),
                "scan_period_s": period_ns / 1e9 if period_ns else 0.0,
                "scan_spacing_doubted_s": doubted_period_ns / 1e9 if doubted_period_ns else 0.0,
                "windows_predicted": counters["predicted"],
                "windows_standing": counters["standing"],
                "windows_dropped": windows_dropped + counters["superseded"],
                "windows_superseded": counters["superseded"],
                "windows_failed": counters["failed"],
                "work_pending": pending,
                "model_trained": model_trained,
                "buffer_resets": sum(self._resets.values()),
                "memory_trims": counters["memory_trims"],
                "odometry_received": counters["odometry_received"],
                "odometry_published": counters["odometry_published"],
                "odometry_shed": counters["odometry_shed"],
                "odometry_restarts": counters["odometry_restarts"],
                "windows_speculated": counters["speculated"],
                "speculations_refuted": counters["speculation_refuted"],
                "tracking_shed": counters["tracking_shed"],
                "odometry_failures": sum(
                    self._rejections[reason] for reason in (ODOMETRY_FAILED, ODOMETRY_MISSING)
                ),
                "clouds_published": counters["clouds_published"],
                "range_images_published": counters["range_images_published"],
            }
            if self.semantics:
                values["windows_labelled"] = counters["labelled"]
                values["windows_labelling_skipped"] = labelling_skipped
                values["semantic_images_published"] = counters["semantic_images_published"]
                values["label_images_published"] = counters["label_images_published"]
            values.update({f"rejected_{k}": v for k, v in sorted(self._rejections.items())})
            values.update({f"reset_{k.lower()}": v for k, v in sorted(self._resets.items())})
        values.update({k: round(v, 2) for k, v in self.timings.medians().items()})
        return values


def status(
    values: dict[str, Any], placeholder: bool, hardware_id: str
) -> tuple[Any, dict[str, str]]:
    """The DiagnosticStatus of `values` (level WARN for an untrained model, high loss or a doubted
    scan period) and the warnings to log, by throttle reason."""
    level, problems, warnings = DiagnosticStatus.OK, [], {}
    if placeholder:
        level = DiagnosticStatus.WARN
        problems.append("untrained placeholder model")
    lost_fraction = values["scans_lost_fraction"]
    if lost_fraction > HIGH_LOSS_FRACTION:
        level = DiagnosticStatus.WARN
        cause = loss_cause(values["scans_dropped_busy"], values["scans_lost_in_transport"])
        warnings["high_loss"] = (
            f"losing {lost_fraction:.0%} of scans ({values['scans_lost_per_s']}/s); since the "
            f"start: {cause}"
        )
        problems.append(warnings["high_loss"])
    spacing, period = values["scan_spacing_doubted_s"], values["scan_period_s"]
    if spacing and period:
        level = DiagnosticStatus.WARN
        warnings["doubted_period"] = (
            f"every recent scan spacing is {spacing * 1e3:.0f} ms, {spacing / period:.1f} x the "
            f"scan period {period * 1e3:.0f} ms: scans are lost, or the sensor slowed; keeping "
            f"{period * 1e3:.0f} ms (set scan_period to the sensor's period to be sure)"
        )
        problems.append(warnings["doubted_period"])
    summary = "; ".join(problems) or (
        "waiting for scans" if values["scans_received"] == 0 else "predicting"
    )
    message = DiagnosticStatus(
        level=level,
        name=STATUS_NAME,
        message=summary,
        hardware_id=hardware_id,
        values=[KeyValue(key=k, value=str(v)) for k, v in values.items()],
    )
    return message, warnings
