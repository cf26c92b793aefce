"""The predictor's parameters on its node: declared from PredictorSettings (descriptions and
ranges for `ros2 param describe`), read back, the class names as a read-only parameter, and a
`ros2 param set` judged (fixed parameters refused, the rest validated together)."""

from __future__ import annotations

from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.node import Node
from rclpy.parameter import Parameter

from pcpnet_ros.ros.node_settings import (
    CLASSES_PARAMETER,
    FIXED,
    PARAMETERS,
    PredictorSettings,
    SettingsError,
)

__all__ = ["declare_class_names", "declare_settings", "resolve_input_topic", "review"]


def _descriptor(name: str, default: Any) -> ParameterDescriptor:
    meta = PARAMETERS[name]
    description, limits = meta["meaning"], meta["limits"]
    if meta["fixed"]:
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
    values = {name: node.get_parameter(name).value for name in PARAMETERS}
    values.update({k: v for k, v in (overrides or {}).items() if k in PARAMETERS})
    values["semantic_steps"] = [int(step) for step in values["semantic_steps"]]
    values["odometry_extrinsic"] = [float(value) for value in values["odometry_extrinsic"]]
    return PredictorSettings(**values)


def declare_settings(node: Node) -> PredictorSettings:
    """Declare every parameter on `node` (defaults from PredictorSettings) and return the
    checked settings (SettingsError naming the first invalid one)."""
    defaults = PredictorSettings()
    for name in PARAMETERS:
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
