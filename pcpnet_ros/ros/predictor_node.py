"""`predictor`: the rclpy node that turns a live LiDAR stream into F predicted future clouds.

A thin shell around the core, composed of rooms of their own: node_settings (parameters),
outputs (publishers and messages), diagnostics (counters and the status), ego_motion (odometry
matching and messages) and the core's LatestWorker. The subscription callback turns each message
into a Scan once (to_scan), projects it once, gives it its pose (ego-motion: KISS-ICP registers
it, or it waits for its odometry message) and pushes it into the ScanWindow, publishing the pose
on pcpnet/odometry; the worker runs the model on the newest full window
(a slow model skips windows instead of queueing them) and publishes its clouds and range images;
the labelling stage, a worker of its own, labels the newest prediction with the semantic model
when it is free (skipping older ones) and publishes its probability and label images, so a
slow labeller never delays a cloud (clouds with label fields wait for their labels); a timer
publishes diagnostics. Bad input is counted and
warned about, never raised into the executor.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import sys
import threading
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.memory import release_freed_memory
from pcpnet_ros.model.runtime import ModelRuntime, default_model_path
from pcpnet_ros.odometry import OdometryError, StreamOdometry, track_breaks
from pcpnet_ros.pipeline import (
    Arrival,
    Prediction,
    Predictor,
    ProjectedScan,
    ResetReason,
    ScanWindow,
    Window,
    project_scan,
)
from pcpnet_ros.pointcloud2 import PointCloudError, to_scan
from pcpnet_ros.range_image import SCRATCH_POINTS, RangeImageError
from pcpnet_ros.ros import diagnostics, messages
from pcpnet_ros.ros.diagnostics import (
    ODOMETRY_FAILED,
    ODOMETRY_MISSING,
    TRANSPORT_HINT,
    Diagnostics,
)
from pcpnet_ros.ros.ego_motion import OdometryMatcher, Released, extrinsic_matrix, odometry_message
from pcpnet_ros.ros.log_throttle import ReasonThrottle
from pcpnet_ros.ros.node_settings import (
    DEFAULT_TOPIC,
    PredictorSettings,
    SettingsError,
    declare_class_names,
    declare_settings,
    resolve_input_topic,
    review,
)
from pcpnet_ros.ros.outputs import (
    CLASSES_QOS,
    CLOUD,
    LABELS,
    OUTPUT_NAMESPACE,
    RANGE,
    SEMANTICS,
    Output,
    Outputs,
    Toggles,
)
from pcpnet_ros.ros.transport import use_large_data_profile
from pcpnet_ros.semantics.errors import SemanticModelError
from pcpnet_ros.semantics.labelling import Labeller, Labelling, open_labeller
from pcpnet_ros.semantics.runtime import default_semantic_model_path
from pcpnet_ros.worker import LatestWorker

__all__ = [
    "CLASSES_QOS",
    "DEFAULT_TOPIC",
    "OUTPUT_NAMESPACE",
    "PredictorNode",
    "PredictorSettings",
    "main",
]

OUTLIER_POINTS = 4 * SCRATCH_POINTS
"""After a cloud this large the freed heap is handed back to the system (next diagnostics tick)."""
ODOMETRY_BACKLOG = 10
"""Scans waiting for KISS-ICP at most (a second at 10 Hz): the odometry thread registers every
scan in order and catches up after a burst; beyond this the oldest waiting is dropped (counted
as odometry_dropped) rather than the transport losing clouds behind a busy callback."""
ODOMETRY_SUBSCRIPTION_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
"""Reliable, as odometry is published (nav_msgs convention, KISS-ICP's node): a best-effort
subscription loses samples of a burst under Fast DDS's data sharing. A deep history keeps a
100 Hz odometry while the callback thread handles a cloud."""


@dataclass(frozen=True)
class _Waiting:
    """A scan waiting for its ego-motion (in the odometry matcher's or KISS-ICP's queue):
    projected (with its arrival time), or a cloud rejected while scans waited, skipped in the
    window in its turn."""

    frame_id: str
    projected: ProjectedScan | None = None
    arrival: float = 0.0
    stamp_ns: int = 0


@dataclass(frozen=True)
class _ToLabel:
    """A published prediction handed to the labelling stage: its window, the scan's arrival
    time and the steps (0-based) someone receives labels of."""

    window: Window
    prediction: Prediction
    arrival: float
    steps: list[int]


class PredictorNode(Node):
    """Subscribes to a PointCloud2 stream and publishes PCPNet's predicted future clouds."""

    def __init__(self, **node_options: Any) -> None:
        super().__init__("pcpnet_predictor", **node_options)
        self.settings = declare_settings(self)
        # before any model loads: a name only the expansion shows invalid (/a//b) is one line
        resolve_input_topic(self, self.settings.input_topic)

        path = self.settings.model_path or str(default_model_path())
        self.runtime = ModelRuntime(path, self.settings.device, self.settings.precision)
        metadata = self.runtime.metadata
        self.ego_motion = self.settings.ego_motion
        if metadata.ego_motion and self.ego_motion == "none":
            raise SettingsError(
                f"model {path} needs ego-motion (it predicts around the {metadata.prior!r} "
                "prior), but ego_motion is 'none': set ego_motion to kiss_icp or odometry_topic"
            )
        self.geometry = metadata.geometry
        self.future_steps = metadata.future_steps
        self.settings.check(self.future_steps)
        self.labeller = self._load_labeller()
        self.predictor = Predictor(
            self.runtime,
            self.geometry,
            metadata.mask_threshold,
            self.labeller,
            prior_steps=self.future_steps if metadata.ego_motion else 0,
        )
        self.window = ScanWindow(
            metadata.past_steps, self.settings.scan_period, self.settings.max_gap_factor
        )
        if metadata.is_placeholder:
            self.get_logger().warning(
                f"model {path} is an UNTRAINED placeholder: predictions are not meaningful; "
                "set model_path to a trained export (see README: export_model)"
            )
        self.get_logger().info(
            f"model {path}: P={metadata.past_steps} F={metadata.future_steps} "
            f"{self.geometry.height}x{self.geometry.width} on {self.runtime.device} "
            f"({self.runtime.precision})"
        )

        self._lock = threading.Lock()  # the window, and the last scan it saw
        self._last_scan: tuple[str, int] | None = None
        self.odometry: StreamOdometry | None = None
        self.matcher: OdometryMatcher[_Waiting] | None = None
        self._matcher_lock = threading.Lock()  # the matcher; scans leave it in order
        if self.ego_motion == "kiss_icp":
            self.odometry = StreamOdometry(voxel_size=self.settings.kiss_icp_voxel_size)
        elif self.ego_motion == "odometry_topic":
            self.matcher = OdometryMatcher(
                extrinsic_matrix(self.settings.odometry_extrinsic),
                round(self.settings.odometry_stamp_tolerance * 1e9),
            )
        self.diagnostics = Diagnostics(semantics=self.labeller is not None)
        self._throttle = ReasonThrottle(self.settings.warning_period)
        self._last_window_number = 0
        self._release_memory = False

        self.outputs = Outputs(
            self,
            self.future_steps,
            self.settings.output_qos_depth,
            self.labeller,
            odometry=self.ego_motion != "none",
            compact_probabilities=self.settings.semantic_encoding == "8UC",
        )
        self.cloud_publishers = self.outputs.clouds
        self.range_publishers = self.outputs.ranges
        self.semantics_publishers = self.outputs.semantics
        self.labels_publishers = self.outputs.labels
        self.class_names: list[str] = []
        if self.labeller is not None:
            self.class_names = list(self.labeller.metadata.class_names)
            declare_class_names(self, self.class_names)
        self.subscription = self.create_subscription(
            PointCloud2, self.settings.input_topic, self._on_cloud, qos_profile_sensor_data
        )
        if self.matcher is not None:
            self.odometry_subscription = self.create_subscription(
                Odometry, self.settings.odometry_topic, self._on_odometry, ODOMETRY_SUBSCRIPTION_QOS
            )
        self.add_on_set_parameters_callback(self._on_set_parameters)
        # A steady clock: with use_sim_time and no /clock yet, diagnostics must still flow.
        self.create_timer(
            self.settings.diagnostics_period,
            self._publish_diagnostics,
            clock=Clock(clock_type=ClockType.STEADY_TIME),
        )
        # builds step k + 1's messages while the worker publishes step k's
        self._builder = concurrent.futures.ThreadPoolExecutor(1, "pcpnet-outputs")
        self._worker: LatestWorker[tuple[Window, float]] = LatestWorker(
            self._predict_and_publish, self._on_failure, "pcpnet-inference"
        )
        self._worker.start()
        self._labelling: LatestWorker[_ToLabel] | None = None
        if self.labeller is not None:
            self._labelling = LatestWorker(
                self._label_and_publish, self._on_failure, "pcpnet-labelling"
            )
            self._labelling.start()
        # one stage at a time writes and publishes semantic images (their messages are reused)
        self._semantic_lock = threading.Lock()
        # KISS-ICP registers every scan in order in a thread of its own, so a slow registration
        # delays the window instead of stalling the subscription (where DDS would drop clouds)
        self._odometry_worker: LatestWorker[_Waiting] | None = None
        if self.odometry is not None:
            self._odometry_worker = LatestWorker(
                self._register_and_accept, self._on_failure, "pcpnet-odometry", ODOMETRY_BACKLOG
            )
            self._odometry_worker.start()
        self.get_logger().info(f"ego-motion: {self._ego_motion_text()}")
        self.get_logger().info(f"listening on {self.subscription.topic_name}")

    def _ego_motion_text(self) -> str:
        settings = self.settings
        if self.ego_motion == "kiss_icp":
            return f"KISS-ICP on the scans (voxel {settings.kiss_icp_voxel_size:g} m)"
        if self.ego_motion == "odometry_topic":
            return (
                f"nav_msgs/Odometry on {self.odometry_subscription.topic_name}, extrinsic "
                f"{settings.odometry_extrinsic}, stamps within "
                f"{settings.odometry_stamp_tolerance * 1e3:g} ms"
            )
        return "none"

    def _load_labeller(self) -> Labeller | None:
        """The semantic model of semantic_model_path (empty: the packaged one) on this node's
        geometry; None with semantics off."""
        if not self.settings.semantics:
            return None
        path = self.settings.semantic_model_path or str(default_semantic_model_path())
        try:
            labeller = open_labeller(path, self.geometry)
        except SemanticModelError as error:
            raise SettingsError(f"semantic_model_path: {error}") from None
        semantic = labeller.metadata
        self.get_logger().info(
            f"semantic model {path}: {semantic.backbone}, {semantic.n_classes} classes, input "
            f"{'range, x, y, z, remission' if labeller.five_channel else 'range'}; labelling "
            f"steps {self.settings.semantic_steps}"
        )
        return labeller

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        settings, result = review(
            self, self.settings, parameters, self.future_steps, self.class_names
        )
        if settings is not None:
            self.settings = settings
            with self._lock:
                self.window.scan_period = settings.scan_period
                self.window.max_gap_factor = settings.max_gap_factor
            self._throttle.period_s = settings.warning_period
            if self.matcher is not None:
                with self._matcher_lock:
                    self.matcher.tolerance_ns = round(settings.odometry_stamp_tolerance * 1e9)
        return result

    # One call site per severity: rclpy refuses two severities from one line of code.
    # Silent once Ctrl-C shut the context down: the odometry and inference threads may still
    # finish a scan before close() joins them, and rosout cannot take their lines any more.
    def _info(self, message: str) -> None:
        if self.context.ok():
            self.get_logger().info(message)

    def _warn(self, message: str) -> None:
        if self.context.ok():
            self.get_logger().warning(message)

    def _error(self, message: str) -> None:
        if self.context.ok():
            self.get_logger().error(message)

    def _reject(self, message: PointCloud2, reason: str, detail: str, cause: str) -> None:
        """Count and log (throttled per cause) a refused cloud; a cloud that is the stream's
        next scan (same frame, later stamp) is first skipped in the window, so the gap it leaves
        is not taken for lost scans. While scans wait for their odometry it queues behind them."""
        stamp_ns = messages.nanoseconds(message.header.stamp)
        frame_id = message.header.frame_id
        skipped = None
        queued = False
        if self._odometry_worker is not None:  # behind the scans waiting for KISS-ICP
            queued = True
            self._odometry_worker.put(_Waiting(frame_id, stamp_ns=stamp_ns))
        elif self.matcher is not None:
            with self._matcher_lock:
                if self.matcher.waiting:
                    queued = True
                    self._handle_released(self.matcher.add_scan(stamp_ns, _Waiting(frame_id)))
        if not queued:
            skipped = self._skip_rejected(stamp_ns, frame_id)
        self.diagnostics.reject(reason)  # counted once the window shows it
        self._throttle(
            f"rejected_{reason}:{cause}", self._warn, f"rejected a cloud ({reason}): {detail}"
        )
        if skipped is not None and skipped.reset is not None:
            self._log_reset(skipped)

    def _skip_rejected(self, stamp_ns: int, frame_id: str) -> Arrival | None:
        """Skip a rejected cloud in the window when it is the stream's next scan (what that
        did), else None."""
        skipped = None
        with self._lock:
            last = self._last_scan
            if last is not None and last[0] == frame_id and stamp_ns > last[1]:
                skipped = self.window.skip(stamp_ns, frame_id)
                self._last_scan = (frame_id, stamp_ns)
        if skipped is not None:
            self.diagnostics.arrival(skipped, kept=False)
        return skipped

    def _skip_without_odometry(
        self, stamp_ns: int, frame_id: str, reason: str, detail: str
    ) -> None:
        """A scan without ego-motion: skipped in the window (a reset for ODOMETRY_FAILED when it
        dropped scans), counted as rejected for `reason`, warned about (throttled)."""
        with self._lock:
            skipped = self.window.skip(stamp_ns, frame_id)
            if not skipped.duplicate:
                self._last_scan = (frame_id, stamp_ns)
        if skipped.reset is ResetReason.SCAN_REJECTED:
            skipped = replace(skipped, reset=ResetReason.ODOMETRY_FAILED)
        self.diagnostics.arrival(skipped, kept=False)
        if skipped.duplicate:
            return
        self.diagnostics.reject(reason)
        self._throttle(f"rejected_{reason}", self._warn, f"skipped a scan ({reason}): {detail}")
        if skipped.reset is not None:
            self._log_reset(skipped)

    def _on_cloud(self, message: PointCloud2) -> None:
        """Read, project and push one scan into the window; hand a full window to the worker."""
        arrival = time.perf_counter()
        self.diagnostics.count("received")
        points = int(message.height) * int(message.width)
        if points > OUTLIER_POINTS:
            self._release_memory = True
        if points > self.settings.max_points:
            detail = f"{points} points, more than max_points = {self.settings.max_points}"
            self._reject(message, "oversized", detail, "oversized")
            return
        five_channel = self.labeller is not None and self.labeller.five_channel
        try:
            scan = to_scan(message, intensity=five_channel)
        except PointCloudError as error:
            self._reject(message, "malformed", str(error), error.cause)
            return
        if not len(scan.points):
            self._reject(message, "empty", "the cloud has no points", "empty")
            return
        try:
            projected = project_scan(scan, self.geometry)
        except RangeImageError as error:
            self._reject(message, "unprojectable", str(error), "unprojectable")
            return
        if not projected.projection.valid.any():
            detail = "no finite point with a range above 0"
            self._reject(message, "no_valid_points", detail, "no_valid_points")
            return
        self.diagnostics.timings.add("projection_ms", (time.perf_counter() - arrival) * 1e3)
        if self.matcher is not None:
            waiting = _Waiting(scan.frame_id, projected, arrival)
            with self._matcher_lock:
                self._handle_released(self.matcher.add_scan(scan.stamp_ns, waiting))
            return
        if self._odometry_worker is not None:
            self._odometry_worker.put(_Waiting(scan.frame_id, projected, arrival, scan.stamp_ns))
            return
        self._accept(projected, None, arrival, self.settings.odometry_frame)

    def _register_and_accept(self, waiting: _Waiting) -> None:
        """The odometry thread's step: register one scan with KISS-ICP and push it with its
        pose (skipped without one); a cloud rejected behind it is skipped in its turn."""
        if not self.context.ok():  # Ctrl-C: the scans still waiting are not registered
            return
        if waiting.projected is None:
            skipped = self._skip_rejected(waiting.stamp_ns, waiting.frame_id)
            if skipped is not None and skipped.reset is not None:
                self._log_reset(skipped)
            return
        try:
            pose = self._register(waiting.projected)
        except OdometryError as error:
            self._skip_without_odometry(
                waiting.stamp_ns, waiting.frame_id, ODOMETRY_FAILED, str(error)
            )
            return
        self._accept(waiting.projected, pose, waiting.arrival, self.settings.odometry_frame)

    def _register(self, projected: ProjectedScan) -> npt.NDArray[np.float64] | None:
        """KISS-ICP's pose of a scan (None for a duplicate, which the window drops unregistered),
        the odometry started over first where the track breaks (`odometry.track_breaks`)."""
        assert self.odometry is not None
        scan = projected.scan
        with self._lock:
            last = self._last_scan
            period_ns = self.window.scan_period_ns
        if last == (scan.frame_id, scan.stamp_ns):
            return None
        if track_breaks(last, scan.frame_id, scan.stamp_ns, period_ns):
            self.odometry.reset()
        start = time.perf_counter()
        pose = self.odometry.register(scan.points)
        self.diagnostics.timings.add("odometry_ms", (time.perf_counter() - start) * 1e3)
        return pose

    def _on_odometry(self, message: Odometry) -> None:
        """Keep one odometry message; push the waiting scans it releases."""
        self.diagnostics.count("odometry_received")
        with self._matcher_lock:
            assert self.matcher is not None
            self._handle_released(self.matcher.add_odometry(message))

    def _handle_released(self, released: list[Released[_Waiting]]) -> None:
        """Scans leaving the odometry matcher, in order (the matcher lock held): pushed with
        their pose, skipped without one, or skipped as rejected."""
        assert self.matcher is not None
        for item in released:
            waiting = item.scan
            if waiting.projected is None:
                skipped = self._skip_rejected(item.stamp_ns, waiting.frame_id)
                if skipped is not None and skipped.reset is not None:
                    self._log_reset(skipped)
            elif item.pose is None:
                detail = (
                    f"no odometry on {self.odometry_subscription.topic_name} within "
                    f"{self.matcher.tolerance_ns / 1e6:g} ms of its stamp {item.stamp_ns} ns"
                )
                self._skip_without_odometry(
                    item.stamp_ns, waiting.frame_id, ODOMETRY_MISSING, detail
                )
            else:
                self._accept(waiting.projected, item.pose, waiting.arrival, item.frame_id)

    def _accept(
        self,
        projected: ProjectedScan,
        pose: npt.NDArray[np.float64] | None,
        arrival: float,
        odometry_frame: str,
    ) -> None:
        """Push a scan with its pose (publishing the pose on pcpnet/odometry, in
        `odometry_frame`, unless the window dropped the scan as a duplicate); hand a full window
        to the worker."""
        scan = projected.scan
        with self._lock:
            pushed = self.window.push_scan(projected, pose=pose)
            window = self.window.window()
            if not pushed.duplicate:
                self._last_scan = (scan.frame_id, scan.stamp_ns)
        self.diagnostics.arrival(pushed)
        if pushed.duplicate:
            self._throttle(
                "duplicate",
                self._warn,
                f"dropped a duplicate scan: stamp {scan.stamp_ns} ns again (sent twice?)",
            )
            return
        if pushed.reset is not None:
            self._log_reset(pushed)
        if window is not None:
            self._worker.put((window, arrival))
        if pose is not None and self.outputs.odometry is not None:
            stamp = messages.stamp_ns(scan.stamp_ns)
            self.outputs.odometry.publish(
                odometry_message(stamp, odometry_frame, scan.frame_id, pose)
            )
            self.diagnostics.count("odometry_published")

    def _log_reset(self, pushed: Arrival) -> None:
        """Log a window reset, at most once per reason per warning period."""
        assert pushed.reset is not None
        message = f"window reset: {pushed.reset.value}"
        log = self._info
        if pushed.reset is ResetReason.ODOMETRY_FAILED:
            log = self._warn
        elif pushed.reset is ResetReason.SCANS_LOST:
            message += f"; {pushed.lost} scan(s) lost before this one ({TRANSPORT_HINT})"
            log = self._warn
        self._throttle(f"reset_{pushed.reset.name}", log, message)

    def _on_failure(self, error: Exception) -> None:
        """A window the worker could not predict or publish. A publish refused because Ctrl-C
        shut the context down is the end of the run, not an error."""
        if not self.context.ok():
            return
        self.diagnostics.count("failed")
        self._throttle(
            f"prediction_failed:{type(error).__name__}",
            self._error,
            f"prediction failed: {error}",
        )

    def _toggles(self) -> Toggles:
        settings = self.settings
        return Toggles(
            settings.publish_clouds,
            settings.publish_range_images,
            settings.publish_semantics,
            settings.publish_labels,
            settings.cloud_labels,
        )

    def _predict_and_publish(self, item: tuple[Window, float]) -> None:
        """Worker: predict one window (never one handled already), publish its clouds and range
        images and hand it to the labelling stage; clouds with label fields (cloud_labels,
        received by someone) wait for their labels instead, all outputs labelled here."""
        window, arrival = item
        if window.number <= self._last_window_number:
            return
        self._last_window_number = window.number
        settings, toggles = self.settings, self._toggles()
        label_steps = self.outputs.label_steps(toggles, settings.semantic_steps)
        coupled = bool(self.outputs.label_steps(toggles, settings.semantic_steps, True))
        prediction = self.predictor.predict_window(window, [])
        if coupled:
            prediction = self.predictor.label_window(prediction, window, label_steps)
        kinds = (CLOUD, RANGE, SEMANTICS, LABELS) if coupled else (CLOUD, RANGE)
        published = self._publish(window, prediction, kinds, self._worker)
        if published is None:
            return
        done = time.perf_counter()
        semantics = prediction.semantics
        self.diagnostics.window_done(published, labelled=semantics is not None)
        timings = self.diagnostics.timings
        model_ms = prediction.model_seconds * 1e3
        networks_ms = model_ms + (semantics.network_seconds * 1e3 if semantics else 0.0)
        timings.add("inference_ms", model_ms)
        if self.predictor.prior_steps:
            timings.add("prior_ms", prediction.prior_seconds * 1e3)
        if semantics is not None:
            self._time_labelling(semantics, done - arrival)
        timings.add("end_to_end_ms", (done - arrival) * 1e3)
        timings.add("overhead_ms", (done - arrival) * 1e3 - networks_ms)
        if label_steps and not coupled and self._labelling is not None:
            self._labelling.put(_ToLabel(window, prediction, arrival, label_steps))

    def _label_and_publish(self, item: _ToLabel) -> None:
        """Labelling stage: label the newest published prediction and publish its probability
        and label images, stamped as its clouds were."""
        assert self._labelling is not None
        prediction = self.predictor.label_window(item.prediction, item.window, item.steps)
        published = self._publish(item.window, prediction, (SEMANTICS, LABELS), self._labelling)
        if published is None or prediction.semantics is None:
            return
        self.diagnostics.labels_done(published)
        self._time_labelling(prediction.semantics, time.perf_counter() - item.arrival)

    def _time_labelling(self, semantics: Labelling, latency: float) -> None:
        timings = self.diagnostics.timings
        timings.add("labelling_ms", semantics.seconds * 1e3)
        timings.add("semantic_inference_ms", semantics.network_seconds * 1e3)
        timings.add("label_latency_ms", latency * 1e3)

    def _publish(
        self,
        window: Window,
        prediction: Prediction,
        kinds: tuple[str, ...],
        worker: LatestWorker[Any],
    ) -> collections.Counter[str] | None:
        """Build and publish the outputs among `kinds` someone receives, step after step (step
        k + 1 built while step k is published); the count per kind, None once `worker` was
        cancelled (it stops between steps)."""
        settings, toggles = self.settings, self._toggles()
        semantics = prediction.semantics
        future = settings.stamp_mode == "future"

        def build(step: int) -> concurrent.futures.Future[list[tuple[Output, Any]]]:
            stamp_ns = window.future_stamp_ns(step + 1) if future else window.stamp_ns
            outputs = self.outputs.chosen(step, toggles, semantics, kinds)
            return self._builder.submit(
                self.outputs.build,
                step,
                stamp_ns,
                window.frame_id,
                prediction,
                outputs,
                settings.cloud_labels,
            )

        published: collections.Counter[str] = collections.Counter()
        semantic = SEMANTICS in kinds or LABELS in kinds
        with self._semantic_lock if semantic else contextlib.nullcontext():
            pending = build(0)
            for step in range(self.future_steps):
                built = pending.result()
                if step + 1 < self.future_steps:
                    pending = build(step + 1)  # built while this step is published
                if worker.cancelled:
                    return None
                for output, message in built:
                    output.publisher.publish(message)
                    published[output.kind] += 1
        return published

    def statistics(self) -> dict[str, Any]:
        """Counters and latency medians, as reported on /diagnostics."""
        with self._lock:
            period_ns = self.window.scan_period_ns
            doubted_ns = self.window.doubted_period_ns
        trained = not self.runtime.metadata.is_placeholder
        skipped = 0 if self._labelling is None else self._labelling.replaced
        values = self.diagnostics.statistics(
            period_ns, self._worker.replaced, trained, doubted_ns, skipped
        )
        if self._odometry_worker is not None:
            values["odometry_dropped"] = self._odometry_worker.replaced
        return values

    def _publish_diagnostics(self) -> None:
        self._throttle.flush()
        if self._release_memory:
            self._release_memory = False
            if release_freed_memory():
                self.diagnostics.count("memory_trims")
        values = {
            "model": str(self.runtime.path),
            "device": self.runtime.device,
            "precision": self.runtime.precision,
            "odometry_source": self.ego_motion,
            **self.statistics(),
        }
        if self.labeller is not None:
            values["semantic_model"] = str(self.labeller.model.path)
        status, warnings = diagnostics.status(
            values, self.runtime.metadata.is_placeholder, self.runtime.device
        )
        for reason, warning in warnings.items():
            self._throttle(reason, self._warn, warning)
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self.outputs.diagnostics.publish(array)

    def close(self) -> None:
        """Stop the odometry, inference and labelling workers, waiting for a scan or window in
        progress (the latter two stop between steps), then the message builder and the node."""
        if self._odometry_worker is not None:
            self._odometry_worker.stop()
        self._worker.stop()
        if self._labelling is not None:
            self._labelling.stop()
        self._builder.shutdown(wait=True, cancel_futures=True)
        self.destroy_node()


def main(argv: list[str] | None = None) -> int:
    """Entry point of `ros2 run pcpnet_ros predictor` (ROS arguments: --ros-args ...)."""
    profile = use_large_data_profile()  # before the first DDS participant exists
    rclpy.init(args=argv if argv is not None else sys.argv)
    # Created before the node: Ctrl-C during the model's start-up shuts the context down, and
    # an executor can no longer be made then.
    executor = SingleThreadedExecutor()
    node = None
    try:
        node = PredictorNode()
        node.get_logger().info(f"Fast DDS profile: {profile or 'not Fast DDS'}")
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (PcpnetError, ParameterException) as error:
        print(f"predictor: {error}", file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.close()  # the worker is joined before the context goes
        executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
