"""The predictor's parameters, each declared once as a field of PredictorSettings (its default,
meaning, whether it is fixed once the node runs, its range) and validated together; declaring
them on a node and judging a `ros2 param set` is `parameters`."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from rclpy.exceptions import NameValidationException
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
    "FIXED",
    "PARAMETERS",
    "SEMANTIC_ENCODINGS",
    "STAMP_MODES",
    "PredictorSettings",
    "SettingsError",
    "parameter_table",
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


def _about(
    meaning: str, fixed: bool = False, limits: tuple[float, float] | None = None
) -> dict[str, Any]:
    """A parameter's metadata: its meaning, whether it is fixed once the node runs, its range."""
    return {"meaning": meaning, "fixed": fixed, "limits": limits}


def _parameter(
    default: Any, meaning: str, fixed: bool = False, limits: tuple[float, float] | None = None
) -> Any:
    """A node parameter, declared once: its default and `_about` it."""
    return field(default=default, metadata=_about(meaning, fixed, limits))


@dataclass(frozen=True)
class PredictorSettings:
    """The node's parameters, validated (see config/predictor.yaml for each one's meaning)."""

    model_path: str = _parameter(
        "", "TorchScript model file; empty = the packaged model", fixed=True
    )
    semantics: bool = _parameter(
        True, "label the predictions with a semantic segmentation model", fixed=True
    )
    semantic_model_path: str = _parameter(
        "", "semantic segmentation model (with semantics); empty = the packaged one", fixed=True
    )
    device: str = _parameter("cpu", "cpu, cuda or cuda:N", fixed=True)
    precision: str = _parameter(
        "fp32", "fp32, bf16 (CPU with AMX or CUDA) or fp16 (CUDA)", fixed=True
    )
    network_threads: int = _parameter(
        0,
        "CPU threads of the networks' forward passes; 0 = one per core but one (left to the "
        "intake and KISS-ICP), at least one",
        fixed=True,
        limits=(0, 256),
    )
    input_topic: str = _parameter(
        DEFAULT_TOPIC, "PointCloud2 topic to predict from (remappable)", fixed=True
    )
    stamp_mode: str = _parameter(
        "future", "future: step k at last stamp + k * scan_period; input: last stamp"
    )
    scan_period: float = _parameter(
        0.0, "the sensor's seconds between scans; 0 = estimate from stamps", limits=(0.0, 1.0)
    )
    max_gap_factor: float = _parameter(
        1.5,
        "a spacing above factor * scan_period means scans were lost: the window restarts",
        limits=(1.1, 10.0),
    )
    max_points: int = _parameter(
        2_000_000, "clouds with more points are refused (oversized)", limits=(1, 100000000)
    )
    output_qos_depth: int = _parameter(
        2, "history depth of the reliable output publishers", fixed=True, limits=(1, 5)
    )
    publish_clouds: bool = _parameter(True, "publish pcpnet/future_cloud_t<k>")
    publish_range_images: bool = _parameter(True, "publish pcpnet/future_range_t<k> (32FC1)")
    publish_semantics: bool = _parameter(
        True, "publish pcpnet/future_semantics_t<k> (semantic model)"
    )
    publish_labels: bool = _parameter(
        True, "publish pcpnet/future_labels_t<k> (rgb8, semantic model)"
    )
    cloud_labels: bool = _parameter(
        False,
        "clouds of labelled steps carry label and probability fields (their subscribers then make"
        " the node label)",
    )
    semantic_encoding: str = _parameter(
        "32FC",
        "probability images: 32FC (float32 per class) or 8UC (probability x 255, one byte)",
        fixed=True,
    )
    labelling: str = _parameter(
        "carried",
        "carried: label the newest scan once and carry its labels to the predicted points (with "
        "ego-motion); predicted: label each predicted range image (the paper's)",
        fixed=True,
    )
    semantic_steps: list[int] = field(
        default_factory=lambda: [1, 2, 3, 4, 5],
        metadata=_about("predicted steps (1..F) the semantic model labels"),
    )
    diagnostics_period: float = _parameter(
        1.0, "seconds between /diagnostics messages", fixed=True, limits=(0.1, 10.0)
    )
    warning_period: float = _parameter(
        5.0, "seconds between two warnings of the same cause", limits=(0.1, 600.0)
    )
    ego_motion: str = _parameter(
        "kiss_icp",
        "where each scan's pose comes from: kiss_icp (odometry run on the scans), odometry_topic "
        "(nav_msgs/Odometry on odometry_topic) or none",
        fixed=True,
    )
    kiss_icp_voxel_size: float = _parameter(
        VOXEL_SIZE, "metres: KISS-ICP's map voxel (kiss_icp)", fixed=True, limits=(0.1, 5.0)
    )
    kiss_icp_point_stride: int = _parameter(
        POINT_STRIDE,
        "KISS-ICP registers every n-th point of a scan (kiss_icp)",
        fixed=True,
        limits=(1, 16),
    )
    kiss_icp_speculate: bool = _parameter(
        True,
        "where the constant-velocity guess held for the scan before, predict each window from "
        "its newest scan's pose guessed at the last step's motion while KISS-ICP registers it, "
        "published once the registration confirms the guess (kiss_icp)",
        fixed=True,
    )
    odometry_topic: str = _parameter(
        "/odom", "nav_msgs/Odometry topic (odometry_topic)", fixed=True
    )
    odometry_extrinsic: list[float] = field(
        default_factory=lambda: list(IDENTITY_EXTRINSIC),
        metadata=_about(
            "x, y, z, qx, qy, qz, qw of the cloud's frame in the odometry's child frame "
            "(odometry_topic)",
            fixed=True,
        ),
    )
    odometry_stamp_tolerance: float = _parameter(
        0.005,
        "seconds an odometry stamp may differ from its scan's (odometry_topic)",
        limits=(0.0, 0.05),
    )
    odometry_frame: str = _parameter(
        "pcpnet_odom", "frame_id of pcpnet/odometry with kiss_icp", fixed=True
    )
    standing_step: float = _parameter(
        STANDING_STEP,
        "metres: with a model conditioned on ego-motion, a window whose last step moved less is "
        "predicted as its newest scan repeated, without the network; 0 = never",
        limits=(0.0, 1.0),
    )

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


PARAMETERS = {item.name: item.metadata for item in fields(PredictorSettings)}
"""Each parameter's meaning, whether it is fixed once the node runs and its range, by name."""
FIXED = frozenset(name for name, meta in PARAMETERS.items() if meta["fixed"])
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
    for name, meta in PARAMETERS.items():
        description, fixed, limits = meta["meaning"], meta["fixed"], meta["limits"]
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
