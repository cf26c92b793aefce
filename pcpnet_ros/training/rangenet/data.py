"""Labelled scans for train_semantic: each scan of a labelled source projected once into a
memory-mapped cache of lidar-bonnetal's input channels and per-pixel training classes,
concatenated, sampled and augmented (flip and azimuth roll, x and y turned with the image, and
optionally points dropped at random).

A source's cache folder, named by a hash of its spec, the geometry and the channel count, holds
channels.npy [scans, C, H, W] float32 (the first C of range, x, y, z, remission; -1 where a
pixel is empty) and labels.npy [scans, H, W] uint8 (SemanticKITTI training classes via
LEARNING_MAP, 0 at empty pixels). It is built in a temporary folder and renamed into place.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from pcpnet_ros.labels import label_image
from pcpnet_ros.range_image import EMPTY, SensorGeometry, project, scan_channels
from pcpnet_ros.scan import Scan
from pcpnet_ros.sources import open_source
from pcpnet_ros.training.augment import Turn, sample_rng
from pcpnet_ros.training.cache import building, canonical_spec, entry_name
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.window import observed_remission

__all__ = [
    "CACHE_VERSION",
    "LabelledSource",
    "ScanSet",
    "augment_scan",
    "class_frequencies",
    "labelled_source",
    "load_scans",
]

CACHE_VERSION = 2
"""Bumped whenever the cache layout or the projection changes."""


def cache_key(spec: str, scans: int, geometry: SensorGeometry, channels: int) -> str:
    """Folder name of a labelled source's cache entry."""
    identity: dict[str, object] = {
        "kind": "labelled_scans",
        "version": CACHE_VERSION,
        "spec": canonical_spec(spec),
        "scans": scans,
        "geometry": geometry.to_dict(),
        "channels": channels,
    }
    return entry_name(identity)


@dataclass(frozen=True, eq=False)
class LabelledSource:
    """One source's cached channels [N, C, H, W] and classes [N, H, W] (read-only maps)."""

    spec: str
    name: str
    folder: Path
    channels: npt.NDArray[np.float32]
    labels: npt.NDArray[np.uint8]


def _project(
    scan: Scan, geometry: SensorGeometry, count: int, spec: str, number: int
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8]]:
    """One scan's channels [count, H, W] and training classes [H, W], as the pipeline makes
    them for a labelling network (scan_channels, label_image)."""
    if scan.labels is None:
        raise TrainingError(
            f"{spec}: scan {number} has no labels (train_semantic needs labelled scans: "
            "simulated drives, SemanticKITTI labels/ folders, bags with a label field)"
        )
    if count > 4 and scan.points.shape[1] < 4:
        raise TrainingError(
            f"{spec}: scan {number} has no remission; train without it (--channels range or "
            "geometry)"
        )
    projection = project(scan.points, geometry)
    classes = label_image(projection.index, scan.labels)
    if count == 1:
        return projection.range[None], classes
    remission = None
    if count > 4:
        remission = observed_remission(projection.index, scan.points[:, 3])
    return np.ascontiguousarray(scan_channels(projection, remission)[:count]), classes


def _build(spec: str, geometry: SensorGeometry, count: int, cache: Path) -> Path:
    """The cache folder of `spec`, built first (into a temporary folder) when missing."""
    with open_source(spec) as source:
        folder = cache / cache_key(spec, len(source), geometry, count)
        if (folder / "source.json").is_file():
            return folder
        with building(folder) as temporary:
            shape = (len(source), *geometry.shape)
            channels = np.lib.format.open_memmap(
                temporary / "channels.npy", "w+", np.float32, (shape[0], count, *shape[1:])
            )
            labels = np.lib.format.open_memmap(temporary / "labels.npy", "w+", np.uint8, shape)
            if not len(source):
                raise TrainingError(f"{spec}: no scans")
            for number in tqdm(range(len(source)), desc=f"cache {spec}", unit="scan", disable=None):
                channels[number], labels[number] = _project(
                    source[number], geometry, count, spec, number
                )
            channels.flush()
            labels.flush()
            del channels, labels
            meta = {"spec": spec, "name": str(source), "scans": len(source)}
            (temporary / "source.json").write_text(json.dumps(meta, indent=2))
    return folder


def labelled_source(
    spec: str, geometry: SensorGeometry, channels: int, cache: Path
) -> LabelledSource:
    """The cache entry of `spec` with `channels` (1, 4 or 5) input channels; SourceError on a bad
    spec, TrainingError on scans without labels (or remission, for 5)."""
    folder = _build(spec, geometry, channels, cache)
    meta = json.loads((folder / "source.json").read_text())
    return LabelledSource(
        spec,
        meta["name"],
        folder,
        np.load(folder / "channels.npy", mmap_mode="r"),
        np.load(folder / "labels.npy", mmap_mode="r"),
    )


class ScanSet(Dataset[tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8]]]):
    """The scans of several labelled sources, numbered one after the other."""

    def __init__(self, sources: Sequence[LabelledSource]) -> None:
        self.sources = tuple(sources)
        self._ends = np.cumsum([len(source.labels) for source in self.sources])

    def __len__(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    def __getitem__(self, index: int) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8]]:
        number = int(np.searchsorted(self._ends, index, side="right"))
        local = index - (int(self._ends[number - 1]) if number else 0)
        source = self.sources[number]
        return np.asarray(source.channels[local]), np.asarray(source.labels[local])


def augment_scan(
    channels: npt.NDArray[np.float32],
    labels: npt.NDArray[np.uint8],
    rng: np.random.Generator,
    flip: bool,
    roll: bool,
    crop: int | None = None,
    pixel_drop: float = 0.0,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8]]:
    """A scan turned as augment.Turn draws it (x and y turned with it: y -> -y where it is
    mirrored, rotated about z by its roll), with `crop` cut to that many consecutive columns
    from a random azimuth (wrapping around) and, with `pixel_drop`, a fraction drawn from
    [0, pixel_drop) of its points emptied (label 0)."""
    turn = Turn.draw(rng, channels.shape[-1], flip, roll)
    channels, labels = turn(np.array(channels)), turn(np.array(labels))  # own copies
    if len(channels) > 1:  # x and y turned with the columns, where a point is
        valid = channels[0] > 0
        if turn.mirror:
            channels[2] = np.where(valid, -channels[2], channels[2])
        if turn.shift is not None:
            angle = -2.0 * np.pi * turn.shift / channels.shape[-1]
            cos, sin = np.float32(np.cos(angle)), np.float32(np.sin(angle))
            x, y = channels[1].copy(), channels[2].copy()
            channels[1] = np.where(valid, x * cos - y * sin, x)
            channels[2] = np.where(valid, x * sin + y * cos, y)
    if crop is not None and crop < channels.shape[-1]:
        columns = (int(rng.integers(channels.shape[-1])) + np.arange(crop)) % channels.shape[-1]
        channels, labels = channels[..., columns], labels[..., columns]
    if pixel_drop > 0:
        dropped = (rng.random(labels.shape) < rng.random() * pixel_drop) & (channels[0] > 0)
        channels[:, dropped], labels[dropped] = EMPTY, 0  # own arrays: copied above
    return np.ascontiguousarray(channels), np.ascontiguousarray(labels)


def load_scans(
    scans: ScanSet,
    indices: Sequence[int],
    seed: int,
    epoch: int,
    flip: bool,
    roll: bool,
    crop: int | None = None,
    pixel_drop: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Scans `indices` augmented (cut to `crop` columns, `pixel_drop` as augment_scan): channels
    [B, C, H, W] and classes [B, H, W] (int64); the augmentation depends only on (seed, epoch,
    scan index)."""
    channels, labels = [], []
    for index in indices:
        rng = sample_rng(seed, epoch, index)
        image, classes = augment_scan(*scans[index], rng, flip, roll, crop, pixel_drop)
        channels.append(image)
        labels.append(classes)
    return torch.from_numpy(np.stack(channels)), torch.from_numpy(np.stack(labels)).long()


def class_frequencies(sources: Sequence[LabelledSource], classes: int) -> npt.NDArray[np.float64]:
    """Fraction of the projected points (valid pixels) of each training class, unlabeled
    included: lidar-bonnetal's data_cfg `content`, measured on the training data."""
    counts = np.zeros(classes, dtype=np.int64)
    for source in sources:
        for number in range(len(source.labels)):
            valid = source.channels[number, 0] > 0
            counts += np.bincount(source.labels[number][valid], minlength=classes)[:classes]
    total = counts.sum()
    if total == 0:
        raise TrainingError("the training scans have no points")
    frequencies: npt.NDArray[np.float64] = counts / total
    return frequencies
