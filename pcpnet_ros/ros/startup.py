"""The predictor's start: its models opened and checked against its settings (a conditioned
model needs ego-motion, the output steps must exist, the segmentation network must fit the
geometry), the Predictor made for them, and the lines the node logs about them."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import torch

from pcpnet_ros.model.runtime import ModelRuntime, default_model_path
from pcpnet_ros.predictor import Predictor, model_predictor
from pcpnet_ros.ros.node_settings import PredictorSettings, SettingsError
from pcpnet_ros.semantics.errors import SemanticModelError
from pcpnet_ros.semantics.labelling import Labeller, open_labeller
from pcpnet_ros.semantics.runtime import default_semantic_model_path

__all__ = ["PRIOR_RENDER_THREADS", "Models", "ego_motion_text", "network_threads", "open_models"]


@dataclass(frozen=True)
class Models:
    """The node's PCPNet runtime, its segmentation network (None with semantics off) and the
    Predictor of both."""

    runtime: ModelRuntime
    labeller: Labeller | None
    predictor: Predictor


PRIOR_RENDER_THREADS = 2
"""Threads that render the node's prior (its two newest scans, one each) where the CPU has
the cores: the prior is on the path from a scan to its forecast, and the network of the window
before is done by then."""


def network_threads(setting: int, cores: int) -> int:
    """The networks' threads for the `network_threads` setting on `cores` cores: the setting, or
    for 0 one per core but one, left to the intake and KISS-ICP (at least one)."""
    return setting or max(1, cores - 1)


def open_models(
    settings: PredictorSettings, info: Callable[[str], None], warn: Callable[[str], None]
) -> Models:
    """The models of `settings` (an empty path: the packaged one), checked against them;
    SettingsError naming the parameter at fault. Logs what was loaded through `info` / `warn`."""
    cores = len(os.sched_getaffinity(0))  # not torch's count: a node before may have set it
    torch.set_num_threads(network_threads(settings.network_threads, cores))
    path = settings.model_path or str(default_model_path())
    runtime = ModelRuntime(path, settings.device, settings.precision)
    metadata = runtime.metadata
    if metadata.ego_motion and settings.ego_motion == "none":
        raise SettingsError(
            f"model {path} needs ego-motion (it predicts around the {metadata.prior!r} "
            "prior), but ego_motion is 'none': set ego_motion to kiss_icp or odometry_topic"
        )
    settings.check(metadata.future_steps)
    labeller = _open_labeller(settings, runtime, info)
    predictor = model_predictor(
        runtime,
        labeller,
        labelling=_labelling(settings, labeller, info),
        standing_step=settings.standing_step,
        render_threads=min(PRIOR_RENDER_THREADS, cores),
    )
    if metadata.is_placeholder:
        warn(
            f"model {path} is an UNTRAINED placeholder: predictions are not meaningful; "
            "set model_path to a trained export (see README: export_model)"
        )
    geometry = metadata.geometry
    info(
        f"model {path}: P={metadata.past_steps} F={metadata.future_steps} "
        f"{geometry.height}x{geometry.width} on {runtime.device} ({runtime.precision})"
    )
    return Models(runtime, labeller, predictor)


def _open_labeller(
    settings: PredictorSettings, runtime: ModelRuntime, info: Callable[[str], None]
) -> Labeller | None:
    """The semantic model of semantic_model_path (empty: the packaged one) on the model's
    geometry; None with semantics off."""
    if not settings.semantics:
        return None
    path = settings.semantic_model_path or str(default_semantic_model_path())
    try:
        labeller = open_labeller(path, runtime.metadata.geometry)
    except SemanticModelError as error:
        raise SettingsError(f"semantic_model_path: {error}") from None
    semantic = labeller.metadata
    info(
        f"semantic model {path}: {semantic.backbone}, {semantic.n_classes} classes, input "
        f"{'range, x, y, z, remission' if labeller.five_channel else 'range'}; labelling "
        f"steps {settings.semantic_steps}"
    )
    return labeller


def _labelling(
    settings: PredictorSettings, labeller: Labeller | None, info: Callable[[str], None]
) -> str:
    """The `labelling` parameter's mode; carried labels need ego-motion (carried by the
    identity they were worse on a street measured), so without it the predicted ones."""
    mode = settings.labelling
    if labeller is None:
        return mode
    if mode == "carried" and settings.ego_motion == "none":
        info("labelling: predicted (carried labels need ego-motion)")
        return "predicted"
    info(f"labelling: {mode}")
    return mode


def ego_motion_text(settings: PredictorSettings, odometry_topic: str) -> str:
    """The node's ego-motion in words (`odometry_topic`: the resolved name it subscribed)."""
    if settings.ego_motion == "kiss_icp":
        return (
            f"KISS-ICP on 1 in {settings.kiss_icp_point_stride} points of the scans (voxel "
            f"{settings.kiss_icp_voxel_size:g} m), in a process of its own"
        )
    if settings.ego_motion == "odometry_topic":
        return (
            f"nav_msgs/Odometry on {odometry_topic}, extrinsic {settings.odometry_extrinsic}, "
            f"stamps within {settings.odometry_stamp_tolerance * 1e3:g} ms"
        )
    return "none"
