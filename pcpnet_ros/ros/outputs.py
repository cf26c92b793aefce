"""The predictor's outputs: publishers and QoS, which outputs a window needs, their messages
(clouds with optional label fields, range images, probability and label images written into the
message each topic published last time), and a window published step after step (step k + 1's
messages built while step k's are published; or step 1 at once and the others later, by the
message builder while the caller goes on)."""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, PointCloud2
from std_msgs.msg import String

from pcpnet_ros.predictor import Prediction
from pcpnet_ros.ros import messages
from pcpnet_ros.ros.ego_motion import odometry_message
from pcpnet_ros.ros.node_settings import PredictorSettings
from pcpnet_ros.ros.topics import OUTPUT_NAMESPACE
from pcpnet_ros.semantics.labelling import Labeller, Labelling, classes_json
from pcpnet_ros.window import Window

__all__ = [
    "CLASSES_QOS",
    "CLOUD",
    "LABELS",
    "ODOMETRY_QOS",
    "RANGE",
    "SEMANTICS",
    "LaterSteps",
    "Output",
    "Outputs",
    "Toggles",
]

CLASSES_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
"""Latched: a subscriber that comes late still gets the class list."""
ODOMETRY_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
"""pcpnet/odometry: small messages, every one kept (as a robot's odometry is published)."""

CLOUD, RANGE, SEMANTICS, LABELS = "clouds", "range_images", "semantic_images", "label_images"
"""Output kinds; `<kind>_published` counts each in the diagnostics."""


@dataclass(frozen=True)
class Output:
    """One output of one step: its kind and its publisher."""

    kind: str
    publisher: Publisher


@dataclass(frozen=True)
class Toggles:
    """Which outputs are switched on (the publish_* parameters and cloud_labels)."""

    clouds: bool
    range_images: bool
    semantics: bool
    labels: bool
    cloud_labels: bool

    @classmethod
    def of(cls, settings: PredictorSettings) -> Toggles:
        """The toggles of the node's settings."""
        return cls(
            settings.publish_clouds,
            settings.publish_range_images,
            settings.publish_semantics,
            settings.publish_labels,
            settings.cloud_labels,
        )


@dataclass(frozen=True)
class LaterSteps:
    """Where `Outputs.publish_window` reports a window whose steps after the first the message
    builder published: `finished` gets the count per kind, `failed` an error."""

    finished: Callable[[collections.Counter[str]], None]
    failed: Callable[[Exception], None]


class Outputs:
    """The F steps' publishers (clouds, range images and, with a labeller, probability and label
    images: 32FC<C>, or 8UC<C> with `compact_probabilities`), the latched class list,
    /diagnostics, pcpnet/odometry when the node has ego-motion (`odometry`), and the messages
    they publish."""

    def __init__(
        self,
        node: Node,
        future_steps: int,
        depth: int,
        labeller: Labeller | None,
        odometry: bool = False,
        compact_probabilities: bool = False,
    ) -> None:
        qos = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
        steps = range(1, future_steps + 1)

        def publishers(kind: type, name: str) -> list[Publisher]:
            topic = f"{OUTPUT_NAMESPACE}/{name}_t"
            return [node.create_publisher(kind, f"{topic}{k}", qos) for k in steps]

        self.clouds = publishers(PointCloud2, "future_cloud")
        self.ranges = publishers(Image, "future_range")
        self.semantics: list[Publisher] = []
        self.labels: list[Publisher] = []
        self._labelled = labeller is not None
        self._compact = compact_probabilities
        # per topic, the last semantic image published: the next one is written into it
        self._images: dict[str, Image] = {}
        if labeller is not None:
            self.semantics = publishers(Image, "future_semantics")
            self.labels = publishers(Image, "future_labels")
            self._palette = np.asarray(labeller.metadata.colours_rgb, dtype=np.uint8)
            classes = node.create_publisher(
                String, f"{OUTPUT_NAMESPACE}/semantic_classes", CLASSES_QOS
            )
            classes.publish(String(data=classes_json(labeller.metadata)))
        self.diagnostics = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.odometry = (
            node.create_publisher(Odometry, f"{OUTPUT_NAMESPACE}/odometry", ODOMETRY_QOS)
            if odometry
            else None
        )
        self.future_steps = future_steps
        self._builder = concurrent.futures.ThreadPoolExecutor(1, "pcpnet-outputs")
        self._publishing = 0  # windows whose later steps the builder has yet to publish
        self._publishing_lock = threading.Lock()
        # one stage at a time writes and publishes semantic images (their messages are reused)
        self._semantic_lock = threading.Lock()

    def publish_pose(
        self, stamp_ns: int, frame_id: str, child_frame_id: str, pose: npt.NDArray[np.float64]
    ) -> bool:
        """Publish a scan's pose on pcpnet/odometry; False when the node has no ego-motion."""
        if self.odometry is None:
            return False
        stamp = messages.stamp_ns(stamp_ns)
        self.odometry.publish(odometry_message(stamp, frame_id, child_frame_id, pose))
        return True

    def publish_window(
        self,
        window: Window,
        prediction: Prediction,
        kinds: tuple[str, ...],
        settings: PredictorSettings,
        cancelled: Callable[[], bool],
        step_published: Callable[[int], None] | None = None,
        later: LaterSteps | None = None,
    ) -> collections.Counter[str] | None:
        """Build and publish the outputs among `kinds` someone receives, step after step (step
        k + 1 built while step k is published, `step_published(k)` told once step k is out),
        stamped as `settings` say; the count per kind, None once `cancelled()` (checked between
        steps). With `later` (no semantic images among `kinds`), step 1 goes out here and the
        others by the message builder, in order, while the caller goes on (a busy node's next
        window need not wait for this one's t+F): None, and `later` is told the count once the
        last step is out (counted in `pending` until then)."""
        steps = _Steps(self, window, prediction, kinds, settings, step_published)
        semantic = SEMANTICS in kinds or LABELS in kinds
        if later is not None:
            if semantic:
                raise ValueError("semantic images are published step after step, not later")
            self._publish_later(steps, cancelled, later)
            return None
        with self._semantic_lock if semantic else contextlib.nullcontext():
            pending = self._builder.submit(steps.build, 0)
            for step in range(self.future_steps):
                built = pending.result()
                if step + 1 < self.future_steps:
                    pending = self._builder.submit(steps.build, step + 1)  # while this goes out
                if cancelled():
                    return None
                steps.publish(step, built)
        return steps.published

    def _publish_later(
        self, steps: _Steps, cancelled: Callable[[], bool], later: LaterSteps
    ) -> None:
        """Step 1 of `steps` here, the others by the message builder (`publish_window`)."""

        def publish(step: int) -> bool:
            """Build and publish one step; False once cancelled."""
            built = steps.build(step)
            if cancelled():
                return False
            steps.publish(step, built)
            return True

        def publish_the_rest() -> None:
            try:
                if all(publish(step) for step in range(1, self.future_steps)):
                    later.finished(steps.published)
            except Exception as error:  # a failed window must not stop the builder
                later.failed(error)
            finally:
                with self._publishing_lock:
                    self._publishing -= 1

        if not publish(0):
            return
        with self._publishing_lock:
            self._publishing += 1
        self._builder.submit(publish_the_rest)

    @property
    def pending(self) -> int:
        """Windows whose later steps the message builder has yet to publish."""
        with self._publishing_lock:
            return self._publishing

    def close(self) -> None:
        """Stop the message builder (a step being built is finished first)."""
        self._builder.shutdown(wait=True, cancel_futures=True)

    def label_steps(
        self, toggles: Toggles, semantic_steps: list[int], clouds_only: bool = False
    ) -> list[int]:
        """The semantic steps (0-based) someone receives a labelled output of: their semantics
        or label image, or their cloud with cloud_labels (`clouds_only`: that one alone)."""
        if not self._labelled:
            return []
        wanted = []
        for k in semantic_steps:
            outputs = [(toggles.clouds and toggles.cloud_labels, self.clouds[k - 1])]
            if not clouds_only:
                outputs += [
                    (toggles.semantics, self.semantics[k - 1]),
                    (toggles.labels, self.labels[k - 1]),
                ]
            if any(on and publisher.get_subscription_count() for on, publisher in outputs):
                wanted.append(k - 1)
        return wanted

    def chosen(
        self,
        step: int,
        toggles: Toggles,
        semantics: Labelling | None,
        kinds: tuple[str, ...] = (CLOUD, RANGE, SEMANTICS, LABELS),
    ) -> list[Output]:
        """The outputs of step `step` (0-based) among `kinds` to build: enabled and received by
        someone."""
        labelled = semantics is not None and step in semantics.steps
        chosen = [
            Output(kind, publishers[step])
            for kind, on, publishers in (
                (CLOUD, toggles.clouds, self.clouds),
                (RANGE, toggles.range_images, self.ranges),
                (SEMANTICS, toggles.semantics and labelled, self.semantics),
                (LABELS, toggles.labels and labelled, self.labels),
            )
            if on and kind in kinds
        ]
        return [output for output in chosen if output.publisher.get_subscription_count()]

    def build(
        self,
        step: int,
        stamp_ns: int,
        frame_id: str,
        prediction: Prediction,
        outputs: list[Output],
        toggles: Toggles,
    ) -> list[tuple[Output, Any]]:
        """The messages of `outputs` for step `step`, not yet published."""
        step_header = messages.header_ns(frame_id, stamp_ns)
        built: list[tuple[Output, Any]] = []
        for output in outputs:
            if output.kind == CLOUD:
                message = _cloud(step, step_header, prediction, toggles.cloud_labels)
            elif output.kind == RANGE:
                message = messages.range_image(
                    step_header, prediction.range[step], prediction.mask[step]
                )
            else:
                assert prediction.semantics is not None
                message = self._semantic_image(output, step, step_header, prediction.semantics)
            built.append((output, message))
        return built

    def _semantic_image(
        self, output: Output, step: int, step_header: Any, semantics: Labelling
    ) -> Image:
        """Step `step`'s probability (32FC<C>) or label (rgb8) image, written into the message
        this topic published last time."""
        position = semantics.position(step)
        assert position is not None
        topic = output.publisher.topic_name
        if output.kind == SEMANTICS:
            probabilities = semantics.probabilities[position]  # [C, H, W], channels-last memory
            shape = (*probabilities.shape[1:], len(probabilities))
            dtype = np.uint8 if self._compact else np.float32
            message, pixels = messages.image_buffer(
                step_header, shape, dtype, reuse=self._images.get(topic)
            )
            # the [H, W, C] view is contiguous: one pass straight into the message
            if self._compact:
                quantised = np.multiply(probabilities.transpose(1, 2, 0), np.float32(255.0))
                np.rint(quantised, out=quantised)
                np.copyto(pixels, quantised, casting="unsafe")
            else:
                np.copyto(pixels, probabilities.transpose(1, 2, 0))
        else:
            classes = semantics.classes[position]
            message, pixels = messages.image_buffer(
                step_header, (*classes.shape, 3), np.uint8, "rgb8", self._images.get(topic)
            )
            np.take(self._palette, classes, axis=0, out=pixels)
        self._images[topic] = message
        return message


class _Steps:
    """One window's outputs among `kinds`, built and published a step at a time, stamped as
    `settings` say, counted per kind (`published`), `step_published(k)` told as step k is out."""

    def __init__(
        self,
        outputs: Outputs,
        window: Window,
        prediction: Prediction,
        kinds: tuple[str, ...],
        settings: PredictorSettings,
        step_published: Callable[[int], None] | None,
    ) -> None:
        self._outputs, self._window, self._prediction = outputs, window, prediction
        self._kinds, self._toggles = kinds, Toggles.of(settings)
        self._future = settings.stamp_mode == "future"
        self._step_published = step_published
        self.published: collections.Counter[str] = collections.Counter()

    def build(self, step: int) -> list[tuple[Output, Any]]:
        """Step `step`'s messages (0-based) of the outputs someone receives."""
        window, prediction = self._window, self._prediction
        stamp_ns = window.future_stamp_ns(step + 1) if self._future else window.stamp_ns
        chosen = self._outputs.chosen(step, self._toggles, prediction.semantics, self._kinds)
        return self._outputs.build(
            step, stamp_ns, window.frame_id, prediction, chosen, self._toggles
        )

    def publish(self, step: int, built: list[tuple[Output, Any]]) -> None:
        """Publish step `step`'s messages."""
        for output, message in built:
            output.publisher.publish(message)
            self.published[output.kind] += 1
        if built and self._step_published is not None:
            self._step_published(step + 1)


def _cloud(step: int, step_header: Any, prediction: Prediction, cloud_labels: bool) -> PointCloud2:
    """Step `step`'s cloud; with label and probability fields when the step was labelled and
    cloud_labels is on."""
    semantics = prediction.semantics
    position = None if semantics is None else semantics.position(step)
    if semantics is None or position is None or not cloud_labels:
        return messages.cloud(step_header, prediction.cloud(step))
    kept = prediction.range[step] > 0  # the pixels reproject keeps, in its row-major order
    fields = {
        "label": semantics.ids[position][kept],
        "probability": semantics.confidence[position][kept],
    }
    return messages.cloud(step_header, prediction.cloud(step), fields)
