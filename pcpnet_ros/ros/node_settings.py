"""The predictor's parameters: the table (description, fixed or not, range), the validated
PredictorSettings, declaring and reading them on a node, and judging a `ros2 param set`."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.exceptions import NameValidationException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.validate_topic_name import validate_topic_name

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.odometry import VOXEL_SIZE
from pcpnet_ros.odometry_process import POINT_STRIDE
from pcpnet_ros.precision import PRECISIONS
from pcpnet_ros.predictor import LABELLINGS, STANDING_STEP
from pcpnet_ros.ros.ego_motion import EGO_MOTION_SOURCES, IDENTITY_EXTRINSIC, extrinsic_matrix
from pcpnet_ros.ros.topics import DEFAULT_TOPIC

__all__ = [
    "CLASSES_PARAMETER",
    "DEFAULT_TOPIC",
    "FIXED",
    "SEMANTIC_ENCODINGS",
    "STAMP_MODES",
    "PredictorSettings",
    "SettingsError",
    "declare_class_names",
    "declare_settings",
    "parameter_table",
    "resolve_input_topic",
    "review",
]

STAMP_MODES = ("future", "input")
SEMANTIC_ENCODINGS = ("32FC", "8UC")
"""How probability images are encoded: float32 per class (32FC<C>) or each probability times
255, rounded, in one byte (8UC<C>: a quarter of the bytes, steps of 1/255)."""
CLASSES_PARAMETER = "semantic_classes"
"""Read-only parameter with the class names in channel order (a string array: a JSON string
would not survive `ros2 param load`, which parses string values as YAML); the latched topic
pcpnet/semantic_classes has names, ids and colours as JSON."""


class SettingsError(PcpnetError, ValueError):
    """A parameter value the node cannot run with; the message names the parameter."""


def _check_topic(name: str, parameter: str = "input_topic") -> None:
    if not name:
        raise SettingsError(f"{parameter} must not be empty")
    try:
        validate_topic_name(name)
    except NameValidationException as error:
        reason = str(error).splitlines()[0]
        raise SettingsError(f"{parameter} {name!r} is not a valid topic name: {reason}") from None


@dataclass(frozen=True)
class PredictorSettings:
    """The node's parameters, validated (see config/predictor.yaml for each one's meaning)."""

    model_path: str = ""
    semantics: bool = True
    semantic_model_path: str = ""
    device: str = "cpu"
    precision: str = "fp32"
    network_threads: int = 0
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
    semantic_encoding: str = "32FC"
    labelling: str = "carried"
    semantic_steps: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5])
    diagnostics_period: float = 1.0
    warning_period: float = 5.0
    ego_motion: str = "kiss_icp"
    kiss_icp_voxel_size: float = VOXEL_SIZE
    kiss_icp_point_stride: int = POINT_STRIDE
    odometry_topic: str = "/odom"
    odometry_extrinsic: list[float] = field(default_factory=lambda: list(IDENTITY_EXTRINSIC))
    odometry_stamp_tolerance: float = 0.005
    odometry_frame: str = "pcpnet_odom"
    standing_step: float = STANDING_STEP

    def check(self, future_steps: int | None = None) -> PredictorSettings:
        """Raise SettingsError naming the first parameter with an invalid value (semantic_steps
        against the model's F once it is known, when a semantic model is set)."""
        if self.stamp_mode not in STAMP_MODES:
            raise SettingsError(f"stamp_mode must be one of {STAMP_MODES}, got {self.stamp_mode!r}")
        if self.labelling not in LABELLINGS:
            raise SettingsError(f"labelling must be one of {LABELLINGS}, got {self.labelling!r}")
        if self.semantic_encoding not in SEMANTIC_ENCODINGS:
            raise SettingsError(
                f"semantic_encoding must be one of {SEMANTIC_ENCODINGS}, got "
                f"{self.semantic_encoding!r}"
            )
        if self.precision not in PRECISIONS:
            raise SettingsError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        _check_topic(self.input_topic)
        if self.ego_motion not in EGO_MOTION_SOURCES:
            raise SettingsError(
                f"ego_motion must be one of {EGO_MOTION_SOURCES}, got {self.ego_motion!r}"
            )
        if self.ego_motion == "odometry_topic":
            _check_topic(self.odometry_topic, "odometry_topic")
        try:
            extrinsic_matrix(self.odometry_extrinsic)
        except ValueError as error:
            raise SettingsError(f"odometry_extrinsic {self.odometry_extrinsic}: {error}") from None
        if not self.odometry_frame:
            raise SettingsError("odometry_frame must not be empty")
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
    "network_threads": (
        "CPU threads of the networks' forward passes; 0 = torch's choice (one per core)",
        True,
        (0, 256),
    ),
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
    "labelling": (
        "carried: label the newest scan once and carry its labels to the predicted points "
        "(with ego-motion); predicted: label each predicted range image (the paper's)",
        True,
        None,
    ),
    "semantic_encoding": (
        "probability images: 32FC (float32 per class) or 8UC (probability x 255, one byte)",
        True,
        None,
    ),
    "semantic_steps": ("predicted steps (1..F) the semantic model labels", False, None),
    "diagnostics_period": ("seconds between /diagnostics messages", True, (0.1, 10.0)),
    "warning_period": ("seconds between two warnings of the same cause", False, (0.1, 600.0)),
    "ego_motion": (
        "where each scan's pose comes from: kiss_icp (odometry run on the scans), "
        "odometry_topic (nav_msgs/Odometry on odometry_topic) or none",
        True,
        None,
    ),
    "kiss_icp_voxel_size": ("metres: KISS-ICP's map voxel (kiss_icp)", True, (0.1, 5.0)),
    "kiss_icp_point_stride": (
        "KISS-ICP registers every n-th point of a scan (kiss_icp)",
        True,
        (1, 16),
    ),
    "odometry_topic": ("nav_msgs/Odometry topic (odometry_topic)", True, None),
    "odometry_extrinsic": (
        "x, y, z, qx, qy, qz, qw of the cloud's frame in the odometry's child frame "
        "(odometry_topic)",
        True,
        None,
    ),
    "odometry_stamp_tolerance": (
        "seconds an odometry stamp may differ from its scan's (odometry_topic)",
        False,
        (0.0, 0.05),
    ),
    "odometry_frame": ("frame_id of pcpnet/odometry with kiss_icp", True, None),
    "standing_step": (
        "metres: with a model conditioned on ego-motion, a window whose last step moved less "
        "is predicted as its newest scan repeated, without the network; 0 = never",
        False,
        (0.0, 1.0),
    ),
}
FIXED = frozenset(name for name, (_, fixed, _) in _PARAMETERS.items() if fixed)
"""Parameters fixed once the node runs: nobody on the network can make it load another file.
Setting one to its current value succeeds, so `ros2 param load` of a dump round-trips."""


def parameter_table() -> str:
    """The node's parameters as a Markdown table (name, default, range, whether it can change at
    run time, meaning): docs/node.md holds it, and a test keeps the two equal."""
    defaults = PredictorSettings()
    rows = [
        "| parameter | default | range | at run time | meaning |",
        "|---|---|---|---|---|",
    ]
    for name, (description, fixed, limits) in _PARAMETERS.items():
        default = getattr(defaults, name)
        shown = f"`{json.dumps(default)}`"  # as YAML reads it: true, "", [1, 2]
        integer = isinstance(default, int) and not isinstance(default, bool)
        span = (
            ""
            if limits is None
            else "-".join(f"{int(limit)}" if integer else f"{limit:g}" for limit in limits)
        )
        rows.append(
            f"| `{name}` | {shown} | {span} | {'fixed' if fixed else 'changeable'} | "
            f"{description} |"
        )
    return "\n".join(rows) + "\n"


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


def _read(node: Node, overrides: dict[str, Any] | None = None) -> PredictorSettings:
    """Settings from the declared parameters; overrides of other (standard) parameters such as
    use_sim_time are rclpy's business and ignored here."""
    values = {name: node.get_parameter(name).value for name in _PARAMETERS}
    values.update({k: v for k, v in (overrides or {}).items() if k in _PARAMETERS})
    values["semantic_steps"] = [int(step) for step in values["semantic_steps"]]
    values["odometry_extrinsic"] = [float(value) for value in values["odometry_extrinsic"]]
    return PredictorSettings(**values)


def declare_settings(node: Node) -> PredictorSettings:
    """Declare every parameter on `node` (defaults from PredictorSettings) and return the
    checked settings (SettingsError naming the first invalid one)."""
    defaults = PredictorSettings()
    for name in _PARAMETERS:
        default = getattr(defaults, name)
        node.declare_parameter(name, default, _descriptor(name, default))
    return _read(node).check()


def resolve_input_topic(node: Node, topic: str) -> str:
    """`topic` fully expanded and remapped as a subscription on `node` names it; SettingsError
    with rcl's reason when the expanded name is invalid (e.g. `/a//b`, which passes the check of
    the name as given)."""
    try:
        return node.resolve_topic_name(topic)
    except Exception as error:  # rclpy raises its RCLError, which it does not export
        reason = str(error).removeprefix("failed to resolve name: ").split(", at ")[0]
        raise SettingsError(f"input_topic {topic!r} is not a valid topic name: {reason}") from None


def declare_class_names(node: Node, names: list[str]) -> None:
    """The read-only CLASSES_PARAMETER with the semantic model's class names."""
    node.declare_parameter(
        CLASSES_PARAMETER,
        names,
        ParameterDescriptor(
            name=CLASSES_PARAMETER,
            description="the semantic model's class names, channel order (fixed: set by "
            "the model; ids and colours on pcpnet/semantic_classes)",
        ),
        ignore_override=True,
    )


def _same(value: Any, current: Any) -> bool:
    """Whether a parameter value equals the setting (an array parameter arrives as an array)."""
    if isinstance(current, list):
        return list(value or []) == current
    return bool(value == current)


def review(
    node: Node,
    settings: PredictorSettings,
    parameters: list[Parameter],
    future_steps: int,
    class_names: list[str],
) -> tuple[PredictorSettings | None, SetParametersResult]:
    """Judge a parameter change: the new settings (None when refused) and rclpy's result. A fixed
    parameter (or the class names) may only be set to the value it has."""
    changed = [
        p.name
        for p in parameters
        if (p.name in FIXED and not _same(p.value, getattr(settings, p.name)))
        or (p.name == CLASSES_PARAMETER and list(p.value or []) != class_names)
    ]
    if changed:
        reason = f"{', '.join(changed)}: fixed once the node runs (restart it to change)"
        return None, SetParametersResult(successful=False, reason=reason)
    try:
        updated = _read(node, {p.name: p.value for p in parameters}).check(future_steps)
    except (SettingsError, TypeError) as error:
        return None, SetParametersResult(successful=False, reason=str(error))
    return updated, SetParametersResult(successful=True)
