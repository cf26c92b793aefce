"""Semantic labels of predicted range images: a RangeNet++ run on PCPNet's future steps.

`Labeller` turns the masked range images of a Prediction [F, H, W] (-1 where the mask rejects a
pixel) into the segmentation network's raw input and runs it on the chosen steps, one image
per call (faster than one batch on a CPU). A range-only network gets the ranges [S, 1, H, W];
a five-channel one gets range, x, y, z (the predicted range times the pixel's re-projection
direction, as the predicted cloud is built) and remission, which no prediction has: it is taken
from the newest observed scan at the same pixel (0 where that scan had no point). Pixels the
prediction leaves empty hold -1 in every channel, as a projection's empty pixels do, and the
network ignores them. `label_scan` labels one observed scan instead (its own points and
remission, as lidar-bonnetal projects it) in one call, for labels carried to a prediction
(`semantics.carry`).

load_semantic_model switches TorchScript's oneDNN fuser on process-wide, and a PCPNet export
warmed up or re-optimised under it fails ("bad optional access"): the Labeller switches it back
off and on only around its own network's calls, so predictor and labeller share a process.

The softmax is kept whole at every pixel (it sums to 1 even where the prediction is empty); the
labels, their raw SemanticKITTI ids and their probabilities are set only where the prediction
keeps a point: class 0 and probability 0 elsewhere. The probabilities stay as the network gives
them, [S, C, H, W] in channels-last memory (strides of [S, H, W, C]): a step's [H, W, C] image,
what a 32FC<C> message holds, is a contiguous view, and the most likely class (`most_likely`) is a
reduction over each pixel's contiguous classes.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch

from pcpnet_ros.range_image import EMPTY, KITTI_HDL64, SensorGeometry, reprojection_factors
from pcpnet_ros.semantics.errors import SemanticModelError
from pcpnet_ros.semantics.runtime import (
    SemanticMetadata,
    SemanticModel,
    load_semantic_model,
    require_semantic_kitti_classes,
)

__all__ = [
    "Labeller",
    "Labelling",
    "check_geometry",
    "chosen_steps",
    "classes_json",
    "most_likely",
    "network_geometry",
    "open_labeller",
]


def classes_json(metadata: SemanticMetadata) -> str:
    """The class list as the node publishes it: names, learning_map_inv (raw SemanticKITTI id of
    each class index) and RGB colours, one entry per output channel."""
    classes = range(metadata.n_classes)
    return json.dumps(
        {
            "names": list(metadata.class_names),
            "learning_map_inv": [metadata.learning_map_inv[c] for c in classes],
            "colours_rgb": [list(metadata.colours_rgb[c]) for c in classes],
        }
    )


def most_likely(
    probabilities: npt.NDArray[np.float32],
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint16]]:
    """Per pixel of [S, C, H, W] the highest probability and its class [S, H, W]: torch.max over
    the classes (the first one on ties, as argmax). Fastest on the exported model's channels-last
    memory, where each pixel's classes are contiguous (numpy's reductions over that short last
    axis are as slow, and planar passes over its strided planes slower)."""
    best, index = torch.max(torch.from_numpy(probabilities), dim=1)
    return best.numpy(), index.to(torch.uint16).numpy()


@dataclass(frozen=True)
class Labelling:
    """Semantics of the S labelled steps (`steps`, 0-based, ascending): class probabilities
    [S, C, H, W] (channels-last memory: `probabilities[k].transpose(1, 2, 0)` is contiguous), and
    where the prediction keeps a point the class index `classes` [S, H, W] (uint16), its raw
    SemanticKITTI id `ids` (uint16) and its probability `confidence` (0 / 0 / 0 elsewhere).
    `seconds` is the whole labelling, `network_seconds` the segmentation network alone."""

    steps: tuple[int, ...]
    probabilities: npt.NDArray[np.float32]
    classes: npt.NDArray[np.uint16]
    ids: npt.NDArray[np.uint16]
    confidence: npt.NDArray[np.float32]
    seconds: float
    network_seconds: float

    def position(self, step: int) -> int | None:
        """Index into the arrays of step `step` (0-based), or None when it was not labelled."""
        return self.steps.index(step) if step in self.steps else None


def chosen_steps(steps: Sequence[int] | None, count: int) -> tuple[int, ...]:
    """The steps to label of `count` (0-based, ascending, once each; None: all); ValueError
    when none or one outside 0..count - 1."""
    chosen = tuple(sorted(set(range(count) if steps is None else steps)))
    if not chosen or not all(0 <= step < count for step in chosen):
        raise ValueError(f"steps must be non-empty and within 0..{count - 1}: {steps}")
    return chosen


def check_geometry(metadata: SemanticMetadata, geometry: SensorGeometry) -> None:
    """SemanticModelError unless the network was trained on the predictions' image geometry."""
    theirs = metadata.geometry
    fov = (float(theirs["fov_up_deg"]), float(theirs["fov_down_deg"]))
    same = (int(theirs["height"]), int(theirs["width"])) == geometry.shape and all(
        math.isclose(a, b, abs_tol=1e-6)
        for a, b in zip(fov, (geometry.fov_up_deg, geometry.fov_down_deg), strict=True)
    )
    if not same:
        raise SemanticModelError(
            f"its range images ({theirs['height']} x {theirs['width']}, fov "
            f"{theirs['fov_up_deg']} to {theirs['fov_down_deg']} deg) are not the prediction "
            f"model's ({geometry.height} x {geometry.width}, fov {geometry.fov_up_deg} to "
            f"{geometry.fov_down_deg} deg)"
        )


def network_geometry(metadata: SemanticMetadata) -> SensorGeometry:
    """The image geometry a network was trained on (KITTI's range limits: it names none)."""
    given = metadata.geometry
    return replace(
        KITTI_HDL64,
        height=int(given["height"]),
        width=int(given["width"]),
        fov_up_deg=float(given["fov_up_deg"]),
        fov_down_deg=float(given["fov_down_deg"]),
    )


def open_labeller(
    path: str | Path,
    geometry: SensorGeometry | None = None,
    *,
    semantic_kitti_classes: bool = False,
) -> Labeller:
    """The one way to open a segmentation network: the semantic model file at `path`, loaded
    and warmed up, as a Labeller of range images of `geometry` (None: the network's own).

    Raises SemanticModelError whose message starts with the path: the file is missing, corrupt
    or inconsistent, its images are not of `geometry`, or (with `semantic_kitti_classes`, for
    scores against labels) its classes are not SemanticKITTI's 20 training classes.
    """
    path = Path(path)
    model = load_semantic_model(path)  # its errors name the path already
    try:
        if semantic_kitti_classes:
            require_semantic_kitti_classes(model.metadata)
        return Labeller(model, network_geometry(model.metadata) if geometry is None else geometry)
    except SemanticModelError as error:
        raise SemanticModelError(f"{path}: {error}") from None


class Labeller:
    """A loaded semantic model applied to predicted range images of `geometry`."""

    def __init__(self, model: SemanticModel, geometry: SensorGeometry) -> None:
        check_geometry(model.metadata, geometry)
        self.model = model
        self.metadata = model.metadata
        self.geometry = geometry
        self.five_channel = model.metadata.input_channels > 1
        # [3, H, W]: x, y, z = range * direction, channel-first as the network's input is
        self._directions = np.ascontiguousarray(reprojection_factors(geometry).transpose(2, 0, 1))
        ids = [model.metadata.learning_map_inv[c] for c in range(model.metadata.n_classes)]
        self._ids = np.asarray(ids, dtype=np.uint16)
        self._ids.setflags(write=False)

    @property
    def class_ids(self) -> npt.NDArray[np.uint16]:
        """The raw SemanticKITTI id of each class index (read-only), as `Labelling.ids` maps."""
        return self._ids

    def inputs(
        self,
        ranges: npt.NDArray[np.float32],
        remission: npt.NDArray[np.float32] | None = None,
    ) -> npt.NDArray[np.float32]:
        """The network's raw input [S, 1 or 5, H, W] for masked range images [S, H, W] and the
        newest observed scan's remission [H, W] (None: 0 everywhere)."""
        ranges = np.asarray(ranges, dtype=np.float32)
        if not self.five_channel:
            return np.ascontiguousarray(ranges[:, None])
        kept = (ranges > 0)[:, None]  # [S, 1, H, W]
        channels = np.empty((len(ranges), 5, *self.geometry.shape), dtype=np.float32)
        channels[:, 0] = ranges
        np.multiply(ranges[:, None], self._directions[None], out=channels[:, 1:4])
        channels[:, 4] = 0.0 if remission is None else remission
        np.copyto(channels[:, 1:], np.float32(EMPTY), where=~kept)
        return channels

    def scan_inputs(
        self,
        range_image: npt.NDArray[np.float32],
        xyz: npt.NDArray[np.float32] | None = None,
        remission: npt.NDArray[np.float32] | None = None,
    ) -> npt.NDArray[np.float32]:
        """The network's raw input [1, 1 or 5, H, W] for one observed scan, as lidar-bonnetal
        projects it (range_image.scan_channels): its range image [H, W] (-1 empty), its pixels'
        own points [H, W, 3] (None: range times the pixel's direction, as for a prediction)
        and remission [H, W] (None: 0), -1 in every channel where it is empty."""
        channels = self.inputs(np.asarray(range_image, dtype=np.float32)[None], remission)
        if self.five_channel and xyz is not None:
            kept = channels[0, 0] > 0
            np.copyto(channels[0, 1:4], np.moveaxis(xyz, -1, 0), where=kept)
        return channels

    def label_scan(
        self,
        range_image: npt.NDArray[np.float32],
        xyz: npt.NDArray[np.float32] | None = None,
        remission: npt.NDArray[np.float32] | None = None,
    ) -> Labelling:
        """Label one observed scan (`scan_inputs`) in one network call: a Labelling of one step
        (0), which `semantics.carry` carries to a prediction's pixels."""
        start = time.perf_counter()
        channels = torch.from_numpy(self.scan_inputs(range_image, xyz, remission))
        network_start = time.perf_counter()
        probabilities = self.model(channels).numpy()
        return self._labelling((0,), probabilities, channels[:, 0].numpy(), start, network_start)

    def _labelling(
        self,
        steps: tuple[int, ...],
        probabilities: npt.NDArray[np.float32],
        ranges: npt.NDArray[np.float32],
        start: float,
        network_start: float,
    ) -> Labelling:
        """The Labelling of the network's `probabilities` on range images [S, H, W]: the most
        likely class where a range is > 0; timed from `start` (the network from
        `network_start` until now)."""
        network_seconds = time.perf_counter() - network_start
        confidence, classes = most_likely(probabilities)
        kept = ranges > 0
        np.multiply(confidence, kept, out=confidence)  # arithmetic: a masked copy is far slower
        np.multiply(classes, kept, out=classes)
        return Labelling(
            steps=steps,
            probabilities=probabilities,
            classes=classes,
            ids=np.take(self._ids, classes),
            confidence=confidence,
            seconds=time.perf_counter() - start,
            network_seconds=network_seconds,
        )

    def label(
        self,
        ranges: npt.NDArray[np.float32],
        steps: Sequence[int] | None = None,
        remission: npt.NDArray[np.float32] | None = None,
    ) -> Labelling:
        """Label `steps` (0-based; default all) of masked range images [F, H, W], one image per
        network call: on a CPU five calls of one image take 0.71 s, one call of five 1.19 s
        (2 threads, 64 x 2048: one image's activations stay in cache)."""
        start = time.perf_counter()
        chosen = chosen_steps(steps, len(ranges))
        selected = np.asarray(ranges[list(chosen)], dtype=np.float32)
        channels = torch.from_numpy(self.inputs(selected, remission))
        network_start = time.perf_counter()
        images = [self.model(channels[i : i + 1]) for i in range(len(channels))]
        probabilities = torch.cat(images).numpy()  # channels-last in, channels-last out
        return self._labelling(chosen, probabilities, selected, start, network_start)
