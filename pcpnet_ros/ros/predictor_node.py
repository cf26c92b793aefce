"""`predictor`: the rclpy node that turns a live LiDAR stream into F predicted future clouds.

A thin shell around the core, composed of rooms of their own: node_settings (parameters),
scan_intake (the window and its ego-motion, in a thread of its own: KISS-ICP, or odometry
matched by stamp), outputs (publishers and messages), diagnostics (counters and the status) and
the core's LatestWorker. The subscription callback only turns each message into a Scan (a view
of its buffer, to_scan) and queues it, so the DDS reader never waits on the node; the intake
projects it, gives it its pose, pushes it into the ScanWindow and publishes the pose on
pcpnet/odometry; the inference worker runs the model on the newest full window (a slow model
skips windows instead of queueing them) and publishes its clouds and range images, recording
per step the latency from the scan's arrival and the lead of the predicted moment over the
publication; the labelling stage, a worker of its own, labels the newest
prediction when it is free (skipping older ones) and publishes its probability and label
images, so a slow labeller never delays a cloud (clouds with label fields wait for their
labels); a timer publishes diagnostics. Bad input is counted and warned about, never raised
into the executor.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import QoSMessageLostInfo, SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.memory import release_freed_memory
from pcpnet_ros.model.runtime import ModelRuntime, default_model_path
from pcpnet_ros.pointcloud2 import PointCloudError, to_scan
from pcpnet_ros.predictor import Prediction, model_predictor
from pcpnet_ros.range_image import SCRATCH_POINTS
from pcpnet_ros.ros import diagnostics, messages
from pcpnet_ros.ros.diagnostics import Diagnostics
from pcpnet_ros.ros.ego_motion import odometry_message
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
from pcpnet_ros.ros.scan_intake import IntakeHooks, ScanIntake
from pcpnet_ros.ros.transport import use_large_data_profile
from pcpnet_ros.semantics.errors import SemanticModelError
from pcpnet_ros.semantics.labelling import Labeller, Labelling, open_labeller
from pcpnet_ros.semantics.runtime import default_semantic_model_path
from pcpnet_ros.window import ScanWindow, Window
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
INFERENCE_NICE, LABELLING_NICE = 5, 10
"""How much lower the inference and labelling stages (and their networks' threads) run than the
rest of the node: on a CPU that cannot keep up, the intake (every scan, its odometry) and the
DDS executor come first, then the clouds, and the labels get what is left."""
ODOMETRY_SUBSCRIPTION_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
"""Reliable, as odometry is published (nav_msgs convention, KISS-ICP's node): a best-effort
subscription loses samples of a burst under Fast DDS's data sharing. A deep history keeps a
100 Hz odometry while the callback thread handles a cloud."""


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

        if self.settings.network_threads:
            torch.set_num_threads(self.settings.network_threads)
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
        self.predictor = model_predictor(
            self.runtime,
            self.labeller,
            labelling=self._labelling_mode(),
            standing_step=self.settings.standing_step,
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

        self.diagnostics = Diagnostics(semantics=self.labeller is not None)
        self._throttle = ReasonThrottle(self.settings.warning_period)
        hooks = IntakeHooks(
            self._hand_to_worker,
            self._publish_pose,
            self._info,
            self._warn,
            self._on_failure,
            self.context.ok,
        )
        self.intake = ScanIntake(
            self.window, self.geometry, self.settings, self.diagnostics, self._throttle, hooks
        )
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
            PointCloud2,
            self.settings.input_topic,
            self._on_cloud,
            qos_profile_sensor_data,
            event_callbacks=SubscriptionEventCallbacks(message_lost=self._on_message_lost),
        )
        if self.intake.matcher is not None:
            self.odometry_subscription = self.create_subscription(
                Odometry,
                self.settings.odometry_topic,
                self.intake.odometry_message,
                ODOMETRY_SUBSCRIPTION_QOS,
            )
            self.intake.odometry_topic = self.odometry_subscription.topic_name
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
            self._predict_and_publish, self._on_failure, "pcpnet-inference", nice=INFERENCE_NICE
        )
        self._worker.start()
        self._labelling: LatestWorker[_ToLabel] | None = None
        if self.labeller is not None:
            self._labelling = LatestWorker(
                self._label_and_publish, self._on_failure, "pcpnet-labelling", nice=LABELLING_NICE
            )
            self._labelling.start()
        # one stage at a time writes and publishes semantic images (their messages are reused)
        self._semantic_lock = threading.Lock()
        self.intake.start()
        self.get_logger().info(f"ego-motion: {self._ego_motion_text()}")
        self.get_logger().info(f"listening on {self.subscription.topic_name}")

    def _ego_motion_text(self) -> str:
        settings = self.settings
        if self.ego_motion == "kiss_icp":
            return (
                f"KISS-ICP on 1 in {settings.kiss_icp_point_stride} points of the scans (voxel "
                f"{settings.kiss_icp_voxel_size:g} m), in a process of its own"
            )
        if self.ego_motion == "odometry_topic":
            return (
                f"nav_msgs/Odometry on {self.odometry_subscription.topic_name}, extrinsic "
                f"{settings.odometry_extrinsic}, stamps within "
                f"{settings.odometry_stamp_tolerance * 1e3:g} ms"
            )
        return "none"

    def _labelling_mode(self) -> str:
        """The `labelling` parameter's mode; carried labels need ego-motion (carried by the
        identity they were worse on a street measured), so without it the predicted ones."""
        mode = self.settings.labelling
        if self.labeller is None:
            return mode
        if mode == "carried" and self.ego_motion == "none":
            mode = "predicted"
            self.get_logger().info("labelling: predicted (carried labels need ego-motion)")
        else:
            self.get_logger().info(f"labelling: {mode}")
        return mode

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
            self.intake.configure(settings)
            self.predictor.standing_step = settings.standing_step
            self._throttle.period_s = settings.warning_period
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
        """Log (throttled per cause) a refused cloud, skipped in the window and counted in its
        turn (`ScanIntake.refused`)."""
        stamp_ns = messages.nanoseconds(message.header.stamp)
        self.intake.refused(stamp_ns, message.header.frame_id, reason)
        self._throttle(
            f"rejected_{reason}:{cause}", self._warn, f"rejected a cloud ({reason}): {detail}"
        )

    def _on_message_lost(self, info: QoSMessageLostInfo) -> None:
        """DDS saw samples of the input topic lost in transport (counted, named as a cause)."""
        self.diagnostics.count("transport_lost", info.total_count_change)

    def _on_cloud(self, message: PointCloud2) -> None:
        """Decode one scan (a view of the message's buffer) and queue it for the intake."""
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
        self.diagnostics.timings.add("decode_ms", (time.perf_counter() - arrival) * 1e3)
        self.intake.scan(scan, arrival)

    def _hand_to_worker(self, window: Window, arrival: float) -> None:
        self._worker.put((window, arrival))

    def _publish_pose(
        self, stamp_ns: int, frame_id: str, child_frame_id: str, pose: npt.NDArray[np.float64]
    ) -> None:
        """Publish a scan's pose on pcpnet/odometry (when the node has ego-motion)."""
        if self.outputs.odometry is None:
            return
        stamp = messages.stamp_ns(stamp_ns)
        self.outputs.odometry.publish(odometry_message(stamp, frame_id, child_frame_id, pose))
        self.diagnostics.count("odometry_published")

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

        def step_published(step: int) -> None:
            """Step `step`'s latency from the scan's arrival, and its lead: how long before the
            moment it predicts (k scan periods after the scan) it was out, for a scan that
            arrives at its stamp (a clock-free measure: replayed stamps are not the node's time)."""
            latency_ms = (time.perf_counter() - arrival) * 1e3
            ahead_ms = (window.future_stamp_ns(step) - window.stamp_ns) / 1e6
            self.diagnostics.timings.add(f"latency_ms_t{step}", latency_ms)
            self.diagnostics.timings.add(f"lead_ms_t{step}", ahead_ms - latency_ms)

        published = self._publish(window, prediction, kinds, self._worker, step_published)
        if published is None:
            return
        done = time.perf_counter()
        semantics = prediction.semantics
        self.diagnostics.window_done(
            published, labelled=semantics is not None, standing=prediction.standing
        )
        timings = self.diagnostics.timings
        model_ms = prediction.model_seconds * 1e3
        networks_ms = model_ms + (semantics.network_seconds * 1e3 if semantics else 0.0)
        if not prediction.standing:  # a standing window runs neither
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
        step_published: Callable[[int], None] | None = None,
    ) -> collections.Counter[str] | None:
        """Build and publish the outputs among `kinds` someone receives, step after step (step
        k + 1 built while step k is published, `step_published(k)` told once step k is out);
        the count per kind, None once `worker` was cancelled (it stops between steps)."""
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
                if built and step_published is not None:
                    step_published(step + 1)
        return published

    def statistics(self) -> dict[str, Any]:
        """Counters and latency medians, as reported on /diagnostics."""
        period_ns, doubted_ns = self.intake.periods()
        trained = not self.runtime.metadata.is_placeholder
        skipped = 0 if self._labelling is None else self._labelling.replaced
        return self.diagnostics.statistics(
            period_ns, self._worker.replaced, trained, doubted_ns, skipped, self.intake.dropped
        )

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
            "network_threads": torch.get_num_threads(),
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
        """Stop the intake, inference and labelling workers, waiting for a scan or window in
        progress (the latter two stop between steps), then the message builder and the node."""
        self.intake.close()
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
