"""`predictor`: the rclpy node that turns a live LiDAR stream into F predicted future clouds.

A thin shell around the core: the subscription callback decodes and projects each scan once into
the ScanWindow; a worker thread runs the model on the newest full window (a single-slot mailbox, so
a slow model skips windows instead of queueing them), labels the chosen steps with the semantic
model if there is one, and publishes clouds, range images and semantics; a timer publishes
diagnostics. Bad input is counted and warned about, never raised into the executor.
"""

from __future__ import annotations

import collections
import concurrent.futures
import statistics
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.clock import Clock, ClockType
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.validate_topic_name import validate_topic_name
from sensor_msgs.msg import Image, PointCloud2
from std_msgs.msg import String

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.memory import release_freed_memory
from pcpnet_ros.model.runtime import ModelRuntime, default_model_path
from pcpnet_ros.pipeline import (
    Arrival,
    Prediction,
    Predictor,
    ResetReason,
    ScanWindow,
    Window,
    observed_remission,
)
from pcpnet_ros.pointcloud2 import PointCloudError, read_fields, read_xyz
from pcpnet_ros.precision import PRECISIONS
from pcpnet_ros.range_image import SCRATCH_POINTS, Projection, RangeImageError, project
from pcpnet_ros.ros import messages
from pcpnet_ros.ros.log_throttle import ReasonThrottle
from pcpnet_ros.ros.transport import use_large_data_profile
from pcpnet_ros.semantics.errors import SemanticModelError
from pcpnet_ros.semantics.labelling import Labeller, Labelling, classes_json
from pcpnet_ros.semantics.runtime import default_semantic_model_path, load_semantic_model

__all__ = ["PredictorNode", "PredictorSettings", "main"]

STAMP_MODES = ("future", "input")
DEFAULT_TOPIC = "/kitti/velo/pointcloud"
OUTPUT_NAMESPACE = "pcpnet"
"""Outputs are relative names (pcpnet/future_cloud_t<k>): a node started in a namespace keeps its
outputs apart from another predictor's."""
LOSS_WINDOW_S = 10.0
"""Scans lost per second and the loss fraction are measured over this many recent seconds."""
HIGH_LOSS_FRACTION = 0.05
OUTLIER_POINTS = 4 * SCRATCH_POINTS
"""After a cloud this large the freed heap is handed back to the system (next diagnostics tick)."""
TRANSPORT_HINT = "see README, section 'Large clouds across processes'"
CLASSES_PARAMETER = "semantic_classes"
"""Read-only parameter with the class names in channel order (a string array: a JSON string
would not survive `ros2 param load`, which parses string values as YAML); the latched topic
pcpnet/semantic_classes has names, ids and colours as JSON."""
CLASSES_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
"""Latched: a subscriber that comes late still gets the class list."""
REMISSION_FIELD = "intensity"
"""The input field a five-channel semantic model's remission channel is read from."""


class SettingsError(PcpnetError, ValueError):
    """A parameter value the node cannot run with; the message names the parameter."""


def _check_topic(name: str) -> None:
    try:
        validate_topic_name(name)
    except NameValidationException as error:
        reason = str(error).splitlines()[0]
        raise SettingsError(f"input_topic {name!r} is not a valid topic name: {reason}") from None


@dataclass(frozen=True)
class PredictorSettings:
    """The node's parameters, validated (see config/predictor.yaml for each one's meaning)."""

    model_path: str = ""
    semantics: bool = True
    semantic_model_path: str = ""
    device: str = "cpu"
    precision: str = "fp32"
    input_topic: str = DEFAULT_TOPIC
    stamp_mode: str = "future"
    scan_period: float = 0.0
    max_gap_factor: float = 1.5
    max_points: int = 2_000_000
    output_qos_depth: int = 2
    publish_clouds: bool = True
    publish_range_images: bool = True
    publish_semantics: bool = True
    publish_labels: bool = True
    cloud_labels: bool = False
    semantic_steps: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5])
    diagnostics_period: float = 1.0
    warning_period: float = 5.0

    def check(self, future_steps: int | None = None) -> PredictorSettings:
        """Raise SettingsError naming the first parameter with an invalid value (semantic_steps
        against the model's F once it is known, when a semantic model is set)."""
        if self.stamp_mode not in STAMP_MODES:
            raise SettingsError(f"stamp_mode must be one of {STAMP_MODES}, got {self.stamp_mode!r}")
        if self.precision not in PRECISIONS:
            raise SettingsError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if not self.input_topic:
            raise SettingsError("input_topic must not be empty")
        _check_topic(self.input_topic)
        if 0.0 < self.scan_period < 0.01:
            raise SettingsError(
                f"scan_period must be 0 (estimate) or 0.01-1.0 s, got {self.scan_period}"
            )
        if self.model_path and not Path(self.model_path).is_file():
            raise SettingsError(f"model_path {self.model_path!r}: no such file")
        if self.semantic_model_path and not Path(self.semantic_model_path).is_file():
            raise SettingsError(f"semantic_model_path {self.semantic_model_path!r}: no such file")
        steps = self.semantic_steps
        if not steps or min(steps) < 1 or len(set(steps)) != len(steps):
            raise SettingsError(f"semantic_steps must be distinct steps 1..F, got {steps}")
        if self.semantics and future_steps is not None and max(steps) > future_steps:
            raise SettingsError(
                f"semantic_steps {steps}: the model predicts only {future_steps} steps"
            )
        return self


# name -> (description, fixed once running, range (min, max) or None)
_PARAMETERS: dict[str, tuple[str, bool, tuple[float, float] | None]] = {
    "model_path": ("TorchScript model file; empty = the packaged model", True, None),
    "semantics": ("label the predictions with a semantic segmentation model", True, None),
    "semantic_model_path": (
        "semantic segmentation model (with semantics); empty = the packaged one",
        True,
        None,
    ),
    "device": ("cpu, cuda or cuda:N", True, None),
    "precision": ("fp32, bf16 (CPU with AMX or CUDA) or fp16 (CUDA)", True, None),
    "input_topic": ("PointCloud2 topic to predict from (remappable)", True, None),
    "stamp_mode": (
        "future: step k at last stamp + k * scan_period; input: last stamp",
        False,
        None,
    ),
    "scan_period": (
        "the sensor's seconds between scans; 0 = estimate from stamps",
        False,
        (0.0, 1.0),
    ),
    "max_gap_factor": (
        "a spacing above factor * scan_period means scans were lost: the window restarts",
        False,
        (1.1, 10.0),
    ),
    "max_points": ("clouds with more points are refused (oversized)", False, (1, 100_000_000)),
    "output_qos_depth": ("history depth of the reliable output publishers", True, (1, 5)),
    "publish_clouds": ("publish pcpnet/future_cloud_t<k>", False, None),
    "publish_range_images": ("publish pcpnet/future_range_t<k> (32FC1)", False, None),
    "publish_semantics": ("publish pcpnet/future_semantics_t<k> (semantic model)", False, None),
    "publish_labels": ("publish pcpnet/future_labels_t<k> (rgb8, semantic model)", False, None),
    "cloud_labels": (
        "clouds of labelled steps carry label and probability fields (their subscribers then "
        "make the node label)",
        False,
        None,
    ),
    "semantic_steps": ("predicted steps (1..F) the semantic model labels", False, None),
    "diagnostics_period": ("seconds between /diagnostics messages", True, (0.1, 10.0)),
    "warning_period": ("seconds between two warnings of the same reason", False, (0.1, 600.0)),
}
FIXED = frozenset(name for name, (_, fixed, _) in _PARAMETERS.items() if fixed)
"""Parameters fixed once the node runs: nobody on the network can make it load another file.
Setting one to its current value succeeds, so `ros2 param load` of a dump round-trips."""


def _descriptor(name: str, default: Any) -> ParameterDescriptor:
    description, fixed, limits = _PARAMETERS[name]
    if fixed:
        description += " (fixed once the node runs)"
    descriptor = ParameterDescriptor(name=name, description=description)
    if limits is not None and isinstance(default, int) and not isinstance(default, bool):
        descriptor.integer_range = [
            IntegerRange(from_value=int(limits[0]), to_value=int(limits[1]))
        ]
    elif limits is not None:
        descriptor.floating_point_range = [
            FloatingPointRange(from_value=limits[0], to_value=limits[1])
        ]
    return descriptor


_CLOUD, _RANGE, _SEMANTICS, _LABELS = "clouds", "range_images", "semantic_images", "label_images"
"""Output kinds; `<kind>_published` counts each in the diagnostics."""


@dataclass(frozen=True)
class _Output:
    """One output of one step: its kind and its publisher."""

    kind: str
    publisher: Publisher


class _LatestWindow:
    """Single-slot mailbox: the worker always gets the newest window; replaced ones are counted."""

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self._item: tuple[Window, float] | None = None
        self.replaced = 0

    def put(self, window: Window, arrival: float) -> None:
        with self._condition:
            if self._item is not None:
                self.replaced += 1
            self._item = (window, arrival)
            self._condition.notify()

    def take(self, timeout: float) -> tuple[Window, float] | None:
        with self._condition:
            if self._item is None:
                self._condition.wait(timeout)
            item, self._item = self._item, None
            return item

    def wake(self) -> None:
        with self._condition:
            self._condition.notify_all()


class _Timings:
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


class PredictorNode(Node):
    """Subscribes to a PointCloud2 stream and publishes PCPNet's predicted future clouds."""

    def __init__(self, **node_options: Any) -> None:
        super().__init__("pcpnet_predictor", **node_options)
        defaults = PredictorSettings()
        for name in _PARAMETERS:
            default = getattr(defaults, name)
            self.declare_parameter(name, default, _descriptor(name, default))
        self.settings = self._read_settings().check()

        path = self.settings.model_path or str(default_model_path())
        self.runtime = ModelRuntime(path, self.settings.device, self.settings.precision)
        metadata = self.runtime.metadata
        self.geometry = metadata.geometry
        self.future_steps = metadata.future_steps
        self.settings.check(self.future_steps)
        self.labeller = self._load_labeller()
        self.predictor = Predictor(
            self.runtime, self.geometry, metadata.mask_threshold, self.labeller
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

        self._lock = threading.Lock()
        self._mailbox = _LatestWindow()
        self._timings = _Timings()
        self._recent = _RecentCounts(LOSS_WINDOW_S)
        self._throttle = ReasonThrottle(self.settings.warning_period)
        self._stop = threading.Event()
        self.counters: collections.Counter[str] = collections.Counter()
        self.rejections: collections.Counter[str] = collections.Counter()
        self.resets: collections.Counter[str] = collections.Counter()
        self._last_window_number = 0
        self._release_memory = False
        # per topic, the last semantic image published: the next one is written into it
        self._images: dict[str, Image] = {}

        output_qos = QoSProfile(
            depth=self.settings.output_qos_depth, reliability=ReliabilityPolicy.RELIABLE
        )
        steps = range(1, self.future_steps + 1)
        self.cloud_publishers = [
            self.create_publisher(PointCloud2, f"{OUTPUT_NAMESPACE}/future_cloud_t{k}", output_qos)
            for k in steps
        ]
        self.range_publishers = [
            self.create_publisher(Image, f"{OUTPUT_NAMESPACE}/future_range_t{k}", output_qos)
            for k in steps
        ]
        self.semantics_publishers = []
        self.labels_publishers = []
        self.classes_json = ""
        self.class_names: list[str] = []
        if self.labeller is not None:
            self.semantics_publishers = [
                self.create_publisher(
                    Image, f"{OUTPUT_NAMESPACE}/future_semantics_t{k}", output_qos
                )
                for k in steps
            ]
            self.labels_publishers = [
                self.create_publisher(Image, f"{OUTPUT_NAMESPACE}/future_labels_t{k}", output_qos)
                for k in steps
            ]
            self._palette = np.asarray(self.labeller.metadata.colours_rgb, dtype=np.uint8)
            self.classes_json = classes_json(self.labeller.metadata)
            self.class_names = list(self.labeller.metadata.class_names)
            self.declare_parameter(
                CLASSES_PARAMETER,
                self.class_names,
                ParameterDescriptor(
                    name=CLASSES_PARAMETER,
                    description="the semantic model's class names, channel order (fixed: set by "
                    "the model; ids and colours on pcpnet/semantic_classes)",
                ),
                ignore_override=True,
            )
            self.classes_publisher = self.create_publisher(
                String, f"{OUTPUT_NAMESPACE}/semantic_classes", CLASSES_QOS
            )
            self.classes_publisher.publish(String(data=self.classes_json))
        self.diagnostics_publisher = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.subscription = self.create_subscription(
            PointCloud2, self.settings.input_topic, self._on_cloud, qos_profile_sensor_data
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
        self._worker = threading.Thread(target=self._work, name="pcpnet-inference", daemon=True)
        self._worker.start()
        self.get_logger().info(f"listening on {self.subscription.topic_name}")

    def _load_labeller(self) -> Labeller | None:
        """The semantic model of semantic_model_path (empty: the packaged one) on this node's
        geometry; None with semantics off."""
        if not self.settings.semantics:
            return None
        path = self.settings.semantic_model_path or str(default_semantic_model_path())
        if not Path(path).is_file():
            raise SettingsError(
                f"semantic_model_path: the packaged segmentation network {path} is missing; "
                "name a file or set semantics:=false"
            )
        try:
            model = load_semantic_model(path)
        except SemanticModelError as error:
            raise SettingsError(f"semantic_model_path: {error}") from None
        try:
            labeller = Labeller(model, self.geometry)
        except SemanticModelError as error:
            raise SettingsError(f"semantic_model_path: {path}: {error}") from None
        semantic = model.metadata
        self.get_logger().info(
            f"semantic model {path}: {semantic.backbone}, {semantic.n_classes} classes, input "
            f"{'range, x, y, z, remission' if labeller.five_channel else 'range'}; labelling "
            f"steps {self.settings.semantic_steps}"
        )
        return labeller

    def _read_settings(self, overrides: dict[str, Any] | None = None) -> PredictorSettings:
        """Settings from the declared parameters; overrides of other (standard) parameters such
        as use_sim_time are rclpy's business and ignored here."""
        values = {name: self.get_parameter(name).value for name in _PARAMETERS}
        values.update({k: v for k, v in (overrides or {}).items() if k in _PARAMETERS})
        values["semantic_steps"] = [int(step) for step in values["semantic_steps"]]
        return PredictorSettings(**values)

    def _on_set_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        changed = [
            p.name
            for p in parameters
            if (p.name in FIXED and p.value != getattr(self.settings, p.name))
            or (p.name == CLASSES_PARAMETER and list(p.value or []) != self.class_names)
        ]
        if changed:
            return SetParametersResult(
                successful=False,
                reason=f"{', '.join(changed)}: fixed once the node runs (restart it to change)",
            )
        try:
            settings = self._read_settings({p.name: p.value for p in parameters}).check(
                self.future_steps
            )
        except (SettingsError, TypeError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        self.settings = settings
        with self._lock:
            self.window.scan_period = settings.scan_period
            self.window.max_gap_factor = settings.max_gap_factor
        self._throttle.period_s = settings.warning_period
        return SetParametersResult(successful=True)

    # One call site per severity: rclpy refuses two severities from one line of code.
    def _info(self, message: str) -> None:
        self.get_logger().info(message)

    def _warn(self, message: str) -> None:
        self.get_logger().warning(message)

    def _error(self, message: str) -> None:
        self.get_logger().error(message)

    def _reject(self, reason: str, detail: str) -> None:
        with self._lock:
            self.rejections[reason] += 1
        self._throttle(
            f"rejected_{reason}",
            self._warn,
            f"rejected a cloud ({reason}): {detail}",
        )

    def _on_cloud(self, message: PointCloud2) -> None:
        """Decode and project one scan into the window; hand a full window to the worker."""
        arrival = time.perf_counter()
        with self._lock:
            self.counters["received"] += 1
        points = int(message.height) * int(message.width)
        if points > OUTLIER_POINTS:
            self._release_memory = True
        if points > self.settings.max_points:
            self._reject(
                "oversized",
                f"{points} points, more than max_points = {self.settings.max_points}",
            )
            return
        try:
            xyz = read_xyz(message)
        except PointCloudError as error:
            self._reject("malformed", str(error))
            return
        if not len(xyz):
            self._reject("empty", "the cloud has no points")
            return
        try:
            projection = project(xyz, self.geometry)
        except RangeImageError as error:
            self._reject("unprojectable", str(error))
            return
        if not projection.valid.any():
            self._reject("no_valid_points", "no finite point with a range above 0")
            return
        stamp_ns = messages.nanoseconds(message.header.stamp)
        remission = self._remission(message, projection)
        with self._lock:
            pushed = self.window.push(
                stamp_ns, message.header.frame_id, projection.range, remission
            )
            window = self.window.window()
            if pushed.duplicate:
                self.counters["duplicates"] += 1
            else:
                self.counters["buffered"] += 1
                self.counters["lost"] += pushed.lost
            if pushed.reset is not None:
                self.resets[pushed.reset.name] += 1
        self._recent.add("buffered", 0 if pushed.duplicate else 1)
        self._recent.add("lost", pushed.lost)
        if pushed.duplicate:
            self._throttle(
                "duplicate",
                self._warn,
                f"dropped a duplicate scan: stamp {stamp_ns} ns again (sent twice?)",
            )
            return
        if pushed.reset is not None:
            self._log_reset(pushed)
        if window is not None:
            self._mailbox.put(window, arrival)
        self._timings.add("projection_ms", (time.perf_counter() - arrival) * 1e3)

    def _remission(
        self, message: PointCloud2, projection: Projection
    ) -> npt.NDArray[np.float32] | None:
        """The scan's remission image when a five-channel semantic model needs it (None: the
        model reads only ranges, or the cloud has no intensity field and remission is 0)."""
        if self.labeller is None or not self.labeller.five_channel:
            return None
        if not any(f.name == REMISSION_FIELD for f in message.fields):
            return None
        intensity = read_fields(message, (REMISSION_FIELD,))[REMISSION_FIELD]
        return observed_remission(projection.index, intensity)

    def _log_reset(self, pushed: Arrival) -> None:
        """Log a window reset, at most once per reason per warning period."""
        assert pushed.reset is not None
        message = f"window reset: {pushed.reset.value}"
        log = self._info
        if pushed.reset is ResetReason.SCANS_LOST:
            message += f"; {pushed.lost} scan(s) lost before this one ({TRANSPORT_HINT})"
            log = self._warn
        self._throttle(f"reset_{pushed.reset.name}", log, message)

    def _work(self) -> None:
        """Worker thread: predict the newest full window and publish it, until stopped."""
        while not self._stop.is_set():
            item = self._mailbox.take(timeout=0.2)
            if item is None or self._stop.is_set():
                continue
            window, arrival = item
            if window.number <= self._last_window_number:
                continue
            self._last_window_number = window.number
            try:
                self._predict_and_publish(window, arrival)
            except Exception as error:  # a failed window must not end the worker
                with self._lock:
                    self.counters["failed"] += 1
                self._throttle("prediction_failed", self._error, f"prediction failed: {error}")

    def _label_steps(self) -> list[int]:
        """The semantic steps (0-based) someone receives a labelled output of: their semantics
        or label image, or their cloud with cloud_labels."""
        if self.labeller is None:
            return []
        settings = self.settings
        wanted = []
        for k in settings.semantic_steps:
            outputs = (
                (settings.publish_clouds and settings.cloud_labels, self.cloud_publishers[k - 1]),
                (settings.publish_semantics, self.semantics_publishers[k - 1]),
                (settings.publish_labels, self.labels_publishers[k - 1]),
            )
            if any(on and publisher.get_subscription_count() for on, publisher in outputs):
                wanted.append(k - 1)
        return wanted

    def _outputs(self, step: int, semantics: Labelling | None) -> list[_Output]:
        """The outputs of step `step` (0-based) to build: enabled and received by someone. Asked
        in the worker thread; the builder thread only fills messages."""
        settings = self.settings
        labelled = semantics is not None and step in semantics.steps
        chosen = [
            _Output(kind, publishers[step])
            for kind, on, publishers in (
                (_CLOUD, settings.publish_clouds, self.cloud_publishers),
                (_RANGE, settings.publish_range_images, self.range_publishers),
                (_SEMANTICS, settings.publish_semantics and labelled, self.semantics_publishers),
                (_LABELS, settings.publish_labels and labelled, self.labels_publishers),
            )
            if on
        ]
        return [output for output in chosen if output.publisher.get_subscription_count()]

    def _build(
        self,
        step: int,
        stamp_ns: int,
        frame_id: str,
        prediction: Prediction,
        outputs: list[_Output],
    ) -> list[tuple[_Output, Any]]:
        """The messages of `outputs` for step `step`, not yet published (runs in the builder
        thread: numpy's copies there overlap the worker's publishing, which holds the GIL)."""
        step_header = messages.header_ns(frame_id, stamp_ns)
        built: list[tuple[_Output, Any]] = []
        for output in outputs:
            if output.kind == _CLOUD:
                message = self._cloud(step, step_header, prediction)
            elif output.kind == _RANGE:
                kept = np.where(prediction.mask[step], prediction.range[step], np.float32(0.0))
                message = messages.image(step_header, kept)
            else:
                assert prediction.semantics is not None
                message = self._semantic_image(output, step, step_header, prediction.semantics)
            built.append((output, message))
        return built

    def _semantic_image(
        self, output: _Output, step: int, step_header: Any, semantics: Labelling
    ) -> Image:
        """Step `step`'s probability (32FC<C>) or label (rgb8) image, written into the message
        this topic published last time."""
        position = semantics.position(step)
        assert position is not None
        topic = output.publisher.topic_name
        if output.kind == _SEMANTICS:
            probabilities = semantics.probabilities[position]  # [C, H, W], channels-last memory
            shape = (*probabilities.shape[1:], len(probabilities))
            message, pixels = messages.image_buffer(
                step_header, shape, np.float32, reuse=self._images.get(topic)
            )
            # the [H, W, C] view is contiguous: one memcpy straight into the message
            np.copyto(pixels, probabilities.transpose(1, 2, 0))
        else:
            classes = semantics.classes[position]
            message, pixels = messages.image_buffer(
                step_header, (*classes.shape, 3), np.uint8, "rgb8", self._images.get(topic)
            )
            np.take(self._palette, classes, axis=0, out=pixels)
        self._images[topic] = message
        return message

    def _cloud(self, step: int, step_header: Any, prediction: Prediction) -> PointCloud2:
        """Step `step`'s cloud; with label and probability fields when the step was labelled and
        cloud_labels is on."""
        semantics = prediction.semantics
        position = None if semantics is None else semantics.position(step)
        if semantics is None or position is None or not self.settings.cloud_labels:
            return messages.cloud(step_header, prediction.cloud(step))
        kept = prediction.range[step] > 0  # the pixels reproject keeps, in its row-major order
        fields = {
            "label": semantics.ids[position][kept],
            "probability": semantics.confidence[position][kept],
        }
        return messages.cloud(step_header, prediction.cloud(step), fields)

    def _predict_and_publish(self, window: Window, arrival: float) -> None:
        prediction = self.predictor.predict(window.ranges, window.remission, self._label_steps())
        semantics = prediction.semantics
        model_ms = prediction.model_seconds * 1e3
        networks_ms = model_ms + (semantics.network_seconds * 1e3 if semantics else 0.0)
        future = self.settings.stamp_mode == "future"

        def build(step: int) -> concurrent.futures.Future[list[tuple[_Output, Any]]]:
            stamp_ns = window.future_stamp_ns(step + 1) if future else window.stamp_ns
            outputs = self._outputs(step, semantics)
            return self._builder.submit(
                self._build, step, stamp_ns, window.frame_id, prediction, outputs
            )

        published: collections.Counter[str] = collections.Counter()
        pending = build(0)
        for step in range(self.future_steps):
            built = pending.result()
            if step + 1 < self.future_steps:
                pending = build(step + 1)  # built while this step is published
            if self._stop.is_set():
                return
            for output, message in built:
                output.publisher.publish(message)
                published[output.kind] += 1
        done = time.perf_counter()
        with self._lock:
            self.counters["predicted"] += 1
            for kind, count in published.items():
                self.counters[f"{kind}_published"] += count
            self.counters["labelled"] += semantics is not None
        self._timings.add("inference_ms", model_ms)
        if semantics is not None:
            self._timings.add("labelling_ms", semantics.seconds * 1e3)
            self._timings.add("semantic_inference_ms", semantics.network_seconds * 1e3)
        self._timings.add("end_to_end_ms", (done - arrival) * 1e3)
        self._timings.add("overhead_ms", (done - arrival) * 1e3 - networks_ms)

    def recent_loss(self) -> tuple[float, float]:
        """(scans lost per second, lost fraction of the scans sent) over the last LOSS_WINDOW_S."""
        totals = self._recent.totals()
        lost, kept = totals["lost"], totals["buffered"]
        return lost / LOSS_WINDOW_S, lost / (lost + kept) if lost + kept else 0.0

    def statistics(self) -> dict[str, Any]:
        """Counters and latency medians, as reported on /diagnostics."""
        lost_per_s, lost_fraction = self.recent_loss()
        with self._lock:
            period_ns = self.window.scan_period_ns
            values: dict[str, Any] = {
                "scans_received": self.counters["received"],
                "scans_buffered": self.counters["buffered"],
                "scans_rejected": sum(self.rejections.values()),
                "scans_duplicate": self.counters["duplicates"],
                "scans_lost": self.counters["lost"],
                "scans_lost_per_s": round(lost_per_s, 2),
                "scans_lost_fraction": round(lost_fraction, 4),
                "scan_period_s": period_ns / 1e9 if period_ns else 0.0,
                "windows_predicted": self.counters["predicted"],
                "windows_dropped": self._mailbox.replaced,
                "windows_failed": self.counters["failed"],
                "model_trained": not self.runtime.metadata.is_placeholder,
                "buffer_resets": sum(self.resets.values()),
                "clouds_published": self.counters["clouds_published"],
                "range_images_published": self.counters["range_images_published"],
            }
            if self.labeller is not None:
                values["windows_labelled"] = self.counters["labelled"]
                values["semantic_images_published"] = self.counters["semantic_images_published"]
                values["label_images_published"] = self.counters["label_images_published"]
            values.update({f"rejected_{k}": v for k, v in sorted(self.rejections.items())})
            values.update({f"reset_{k.lower()}": v for k, v in sorted(self.resets.items())})
        values.update({k: round(v, 2) for k, v in self._timings.medians().items()})
        return values

    def _publish_diagnostics(self) -> None:
        self._throttle.flush()
        if self._release_memory:
            self._release_memory = False
            release_freed_memory()
        metadata = self.runtime.metadata
        values = {
            "model": str(self.runtime.path),
            "device": self.runtime.device,
            "precision": self.runtime.precision,
            **self.statistics(),
        }
        if self.labeller is not None:
            values["semantic_model"] = str(self.labeller.model.path)
        level, problems = DiagnosticStatus.OK, []
        if metadata.is_placeholder:
            level = DiagnosticStatus.WARN
            problems.append("untrained placeholder model")
        lost_fraction = values["scans_lost_fraction"]
        if lost_fraction > HIGH_LOSS_FRACTION:
            level = DiagnosticStatus.WARN
            loss = (
                f"losing {lost_fraction:.0%} of scans ({values['scans_lost_per_s']}/s): "
                f"{TRANSPORT_HINT}"
            )
            problems.append(loss)
            self._throttle("high_loss", self._warn, loss)
        summary = "; ".join(problems) or (
            "waiting for scans" if values["scans_received"] == 0 else "predicting"
        )
        status = DiagnosticStatus(
            level=level,
            name="pcpnet_ros: predictor",
            message=summary,
            hardware_id=self.runtime.device,
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()],
        )
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics_publisher.publish(array)

    def close(self, timeout: float = 1.5) -> None:
        """Stop the worker (waiting at most `timeout` s for a running inference) and the node."""
        self._stop.set()
        self._mailbox.wake()
        self._worker.join(timeout)
        self._builder.shutdown(wait=False, cancel_futures=True)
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
            node.close()
        executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
