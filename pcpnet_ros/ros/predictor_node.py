"""`predictor`: the rclpy node that turns a live LiDAR stream into F predicted future clouds.

A thin shell composing rooms of their own: startup (the models, checked against node_settings),
scan_intake (decoding in the subscription callback, then the window and its ego-motion in a
thread of its own), outputs (publishers, messages, a window published step by step),
diagnostics (counters, timings, the status) and the core's LatestWorker. The inference worker
runs the model on the newest full window (a slow model skips windows instead of queueing them)
and publishes its clouds and range images; the labelling stage, a worker of its own, labels the
newest prediction when it is free and publishes its probability and label images, so a slow
labeller never delays a cloud (clouds with label fields wait for their labels); a timer
publishes diagnostics. Bad input is counted and warned about, never raised into the executor.
"""

from __future__ import annotations

import collections
import functools
import sys
import time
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
from pcpnet_ros.predictor import ModelInputs, Prediction
from pcpnet_ros.prior import RenderedAhead
from pcpnet_ros.range_image import SCRATCH_POINTS
from pcpnet_ros.ros import diagnostics
from pcpnet_ros.ros.diagnostics import Diagnostics
from pcpnet_ros.ros.log_throttle import ReasonThrottle
from pcpnet_ros.ros.outputs import (
    CLOUD,
    LABELS,
    RANGE,
    SEMANTICS,
    LaterSteps,
    Outputs,
    Toggles,
)
from pcpnet_ros.ros.parameters import (
    declare_class_names,
    declare_settings,
    resolve_input_topic,
    review,
)
from pcpnet_ros.ros.scan_intake import IntakeHooks, ScanIntake
from pcpnet_ros.ros.speculation import Speculation
from pcpnet_ros.ros.startup import ego_motion_text, open_models
from pcpnet_ros.ros.transport import use_large_data_profile
from pcpnet_ros.window import ProjectedScan, ScanWindow, Window
from pcpnet_ros.worker import LatestWorker

__all__ = ["PredictorNode", "main"]

OUTLIER_POINTS = 4 * SCRATCH_POINTS
"""After a cloud this large the freed heap is handed back to the system (next diagnostics tick)."""
INFERENCE_NICE, LABELLING_NICE = 0, 10
"""How much lower the inference and labelling stages (and their networks' threads) run than the
rest of the node: on a CPU that cannot keep up, the labels get what is left. The clouds run at
the node's own priority: lowered (+5), they fell behind the robot's other processes as well (two
CPU-bound processes beside, Zen 3: the network 105 against 80 ms in the node, 36 against 39 of
51 windows), with every scan received either way."""
ODOMETRY_SUBSCRIPTION_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
"""Reliable, as odometry is published (nav_msgs convention, KISS-ICP's node): a best-effort
subscription loses samples of a burst under Fast DDS's data sharing. A deep history keeps a
100 Hz odometry while the callback thread handles a cloud."""


@dataclass(frozen=True)
class _ToPredict:
    """A full window handed to the inference worker: its newest scan's arrival time, when it
    was handed (perf_counter seconds, both) and, for a window at a guessed pose, the
    Speculation to wait for before publishing."""

    window: Window
    arrival: float
    handed: float
    speculation: Speculation | None = None


def _same_window(waiting: _ToPredict, item: _ToPredict) -> _ToPredict | None:
    """The window predicted again from its registered pose takes the place of its refuted guess
    still waiting (not a window dropped)."""
    return item if item.window.number == waiting.window.number else None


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
        models = open_models(self.settings, self._info, self._warn)
        self.runtime, self.labeller, self.predictor = (
            models.runtime,
            models.labeller,
            models.predictor,
        )
        metadata = self.runtime.metadata
        self.future_steps = metadata.future_steps
        self.window = ScanWindow(
            metadata.past_steps, self.settings.scan_period, self.settings.max_gap_factor
        )
        self.diagnostics = Diagnostics(semantics=self.labeller is not None)
        self._throttle = ReasonThrottle(self.settings.warning_period)
        self._ahead: RenderedAhead | None = None
        hooks = IntakeHooks(
            self._hand_to_worker,
            self._publish_pose,
            self._render_ahead,
            self._info,
            self._warn,
            self._on_failure,
            self.context.ok,
        )
        five_channel = self.labeller is not None and self.labeller.five_channel
        self.intake = ScanIntake(
            self.window,
            metadata.geometry,
            self.settings,
            self.diagnostics,
            self._throttle,
            hooks,
            intensity=five_channel,
        )
        self._last_window_number = 0
        self._release_memory = False
        self.outputs = Outputs(
            self,
            self.future_steps,
            self.settings.output_qos_depth,
            self.labeller,
            odometry=self.settings.ego_motion != "none",
            compact_probabilities=self.settings.semantic_encoding == "8UC",
        )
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
        odometry_topic = self.settings.odometry_topic
        if self.intake.matcher is not None:
            subscription = self.create_subscription(
                Odometry, odometry_topic, self.intake.odometry_message, ODOMETRY_SUBSCRIPTION_QOS
            )
            odometry_topic = self.intake.odometry_topic = subscription.topic_name
        self.add_on_set_parameters_callback(self._on_set_parameters)
        # A steady clock: with use_sim_time and no /clock yet, diagnostics must still flow.
        self.create_timer(
            self.settings.diagnostics_period,
            self._publish_diagnostics,
            clock=Clock(clock_type=ClockType.STEADY_TIME),
        )
        self._worker: LatestWorker[_ToPredict] = LatestWorker(
            self._predict_and_publish, self._on_failure, "pcpnet-inference", nice=INFERENCE_NICE
        )
        self._worker.start()
        self._labelling: LatestWorker[_ToLabel] | None = None
        if self.labeller is not None:
            self._labelling = LatestWorker(
                self._label_and_publish, self._on_failure, "pcpnet-labelling", nice=LABELLING_NICE
            )
            self._labelling.start()
        self.intake.start()
        self.get_logger().info(f"ego-motion: {ego_motion_text(self.settings, odometry_topic)}")
        self.get_logger().info(f"listening on {self.subscription.topic_name}")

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

    def _on_message_lost(self, info: QoSMessageLostInfo) -> None:
        """DDS saw samples of the input topic lost in transport (counted, named as a cause)."""
        self.diagnostics.count("transport_lost", info.total_count_change)

    def _on_cloud(self, message: PointCloud2) -> None:
        """Hand one cloud to the intake: decoded there (a view of its buffer) and queued."""
        if self.intake.cloud(message, time.perf_counter()) > OUTLIER_POINTS:
            self._release_memory = True

    def _hand_to_worker(
        self, window: Window, arrival: float, speculation: Speculation | None
    ) -> None:
        handed = time.perf_counter()
        self.diagnostics.timings.add("intake_ms", (handed - arrival) * 1e3)
        self._worker.put(_ToPredict(window, arrival, handed, speculation), _same_window)

    def _publish_pose(
        self, stamp_ns: int, frame_id: str, child_frame_id: str, pose: npt.NDArray[np.float64]
    ) -> None:
        """Publish a scan's pose on pcpnet/odometry (when the node has ego-motion)."""
        if self.outputs.publish_pose(stamp_ns, frame_id, child_frame_id, pose):
            self.diagnostics.count("odometry_published")

    def _render_ahead(
        self,
        projected: ProjectedScan,
        pose: npt.NDArray[np.float64],
        guess: npt.NDArray[np.float64],
    ) -> None:
        """Intake: render a registered scan's share of the next window's prior, the next scan at
        its guessed pose, while the worker runs the network: a window predicted at that guess
        renders only its newest scan."""
        projection = projected.projection
        self._ahead = self.predictor.render_ahead(projection.range, projection.xyz, pose, guess)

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

    def _predict_and_publish(self, item: _ToPredict) -> None:
        """Worker: predict one window (never one handled already), publish its clouds and range
        images (step 1 here, the others by the message builder while the worker goes on to the
        next window) and hand it to the labelling stage once out; clouds with label fields
        (cloud_labels, received by someone) wait for their labels instead, all outputs labelled
        and published here. A window predicted from a guessed pose is published only once its
        registration confirms it (a refuted one comes again, its pose registered)."""
        window, arrival = item.window, item.arrival
        if window.number <= self._last_window_number:
            return
        self.diagnostics.timings.add("queued_ms", (time.perf_counter() - item.handed) * 1e3)
        settings = self.settings
        toggles = Toggles.of(settings)
        label_steps = self.outputs.label_steps(toggles, settings.semantic_steps)
        coupled = bool(self.outputs.label_steps(toggles, settings.semantic_steps, True))
        # a window at a guessed pose renders on one thread: KISS-ICP registers on the other core
        threads = 1 if item.speculation is not None else None
        track = self._tracks_movers(window, arrival)
        inputs = self.predictor.inputs(window, threads, self._ahead, track)
        self._time_prior(inputs, track)
        if item.speculation is not None and item.speculation.refuted():
            self.diagnostics.count("speculation_refuted")  # refuted during the prior: no network
            return
        prediction = self.predictor.predict_window(inputs, [])
        if item.speculation is not None and not item.speculation.confirmed():
            self.diagnostics.count("speculation_refuted")
            return
        self._last_window_number = window.number
        step_published = functools.partial(self.diagnostics.record_step, window, arrival=arrival)
        if coupled:  # clouds with labels: every output labelled here, published in turn
            prediction = self.predictor.label_window(prediction, window, label_steps)
            kinds = (CLOUD, RANGE, SEMANTICS, LABELS)
            published = self.outputs.publish_window(
                window, prediction, kinds, settings, self._cancelled, step_published
            )
            if published is not None:
                self._window_published(window, prediction, arrival, [], published)
            return
        finished = functools.partial(
            self._window_published, window, prediction, arrival, label_steps
        )
        later = LaterSteps(finished, self._on_failure)
        self.outputs.publish_window(
            window, prediction, (CLOUD, RANGE), settings, self._cancelled, step_published, later
        )

    def _cancelled(self) -> bool:
        """Whether the node is stopping: a window being published stops between steps."""
        return self._worker.cancelled

    def _window_published(
        self,
        window: Window,
        prediction: Prediction,
        arrival: float,
        label_steps: list[int],
        published: collections.Counter[str],
    ) -> None:
        """A window's last step is out: count and time it, and hand it to the labelling stage
        when `label_steps` are to be labelled there."""
        prior = bool(self.predictor.prior_steps)
        self.diagnostics.record_window(prediction, published, arrival, prior)
        if label_steps and self._labelling is not None:
            self._labelling.put(_ToLabel(window, prediction, arrival, label_steps))

    def _tracks_movers(self, window: Window, arrival: float) -> bool:
        """Whether a window's moving-world prior tracks its movers: not when its t+1 would then
        be published after its moment (the time since its scan arrived and the recent medians
        of tracking, rendering and the network add up to more than a scan period). A node that
        cannot keep up sheds the tracker before it sheds windows: such a window's prior is the
        rigid world, the one the default's network was trained around."""
        if self.predictor.prior_name != "moving_world":
            return True
        timings = self.diagnostics.timings
        expected_ms = sum(
            timings.median(name) for name in ("tracking_ms", "rendering_ms", "inference_ms")
        )
        elapsed_ms = (time.perf_counter() - arrival) * 1e3
        return elapsed_ms + expected_ms <= window.scan_period_ns / 1e6

    def _time_prior(self, inputs: ModelInputs, tracked: bool) -> None:
        """Time a moving-world prior's tracker and the rest of its rendering, or count the
        tracker shed."""
        if self.predictor.prior_name != "moving_world" or inputs.standing:
            return
        timings = self.diagnostics.timings
        if tracked:
            timings.add("tracking_ms", inputs.tracking_seconds * 1e3)
        else:
            self.diagnostics.count("tracking_shed")
        timings.add("rendering_ms", (inputs.prior_seconds - inputs.tracking_seconds) * 1e3)

    def _label_and_publish(self, item: _ToLabel) -> None:
        """Labelling stage: label the newest published prediction and publish its probability
        and label images, stamped as its clouds were."""
        labelling = self._labelling
        assert labelling is not None
        prediction = self.predictor.label_window(item.prediction, item.window, item.steps)
        published = self.outputs.publish_window(
            item.window, prediction, (SEMANTICS, LABELS), self.settings, lambda: labelling.cancelled
        )
        if published is not None and prediction.semantics is not None:
            self.diagnostics.record_labels(prediction.semantics, published, item.arrival)

    def statistics(self) -> dict[str, Any]:
        """Counters and latency medians, as reported on /diagnostics."""
        period_ns, doubted_ns = self.intake.periods()
        trained = not self.runtime.metadata.is_placeholder
        skipped = 0 if self._labelling is None else self._labelling.replaced
        # read in the order work flows, so that an item handed on between two reads is seen
        pending = self.intake.pending + self._worker.pending + self.outputs.pending
        pending += 0 if self._labelling is None else self._labelling.pending
        return self.diagnostics.statistics(
            period_ns,
            self._worker.replaced,
            trained,
            doubted_ns,
            skipped,
            self.intake.dropped,
            pending,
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
            "odometry_source": self.settings.ego_motion,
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
        self.outputs.close()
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
    except RuntimeError:  # rclpy's RCLError
        # Ctrl-C shut the context down between the executor's check and its wait set, which
        # rcl then refuses ("the given context is not valid"): the end of the run, not a fault
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.close()  # the worker is joined before the context goes
        executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
