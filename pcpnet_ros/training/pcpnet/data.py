"""Training data: every window of P past and F future scans of each source, projected once into
a memory-mapped cache, concatenated, sampled and augmented (flip and azimuth roll).

A source's cache folder, named by a hash of its spec, the geometry and P, F, holds ranges.npy
[scans, H, W] float32 (rows of scans in no window stay zero) and windows.npy [windows, P + F],
the source indices of each window of evaluation_windows (so its resets hold); for a
network with a prior also priors.npy [windows, F, H, W], each window's prior images, and
motions.npy [windows], the distance its last step moved (metres), from the source's poses (one
KISS-ICP over a source without them, or over every source with prior_poses "kiss_icp": the
odometry the node runs, its errors included; a window the odometry failed in is left out); for
a mover-weighted loss movers.npy [windows, F, H, W] bool, the pixels of each window's future
scans whose point has a moving class (from the source's labels); for an aligned_input network
aligned.npy [windows, P - 1, H, W], each window's older past scans rendered into its newest
scan's frame (prior.aligned_past). It is built in a temporary folder and renamed
into place, so an interrupted build leaves nothing.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from pcpnet_ros.evaluation.windows import evaluation_windows
from pcpnet_ros.odometry import ODOMETRY_VERSION, StreamOdometry
from pcpnet_ros.prior import PRIOR_VERSION, PriorError, aligned_past, prior_images, step_motion
from pcpnet_ros.range_image import SensorGeometry
from pcpnet_ros.scan import Scan
from pcpnet_ros.sources import ScanSource, open_source
from pcpnet_ros.tracking import TRACKING_VERSION
from pcpnet_ros.training.augment import Turn, sample_rng
from pcpnet_ros.training.cache import building, canonical_spec, entry_name
from pcpnet_ros.training.errors import TrainingError

__all__ = [
    "ALIGNED_FILES_VERSION",
    "CACHE_VERSION",
    "MOVER_FILES_VERSION",
    "PRIOR_FILES_VERSION",
    "CachedSource",
    "WindowSet",
    "augment",
    "cached_source",
    "load_batch",
    "moving_windows",
    "network_input",
    "split_movers",
]

CACHE_VERSION = 2
"""Bumped whenever the cache layout or the projection changes."""

PRIOR_FILES_VERSION = 2
"""Bumped whenever the files of an entry with a prior change (2: motions.npy beside priors.npy);
entries without a prior keep their names."""

MOVER_FILES_VERSION = 1
"""Bumped whenever movers.npy changes; entries without movers keep their names."""

ALIGNED_FILES_VERSION = 1
"""Bumped whenever aligned.npy changes; entries without it keep their names."""


def cache_key(
    spec: str,
    scans: int,
    geometry: SensorGeometry,
    past: int,
    future: int,
    prior: str = "",
    prior_poses: str = "source",
    movers: bool = False,
    aligned: bool = False,
) -> str:
    """Folder name of a source's cache entry."""
    identity: dict[str, object] = {
        "version": CACHE_VERSION,
        "spec": canonical_spec(spec),
        "scans": scans,
        "geometry": geometry.to_dict(),
        "past_steps": past,
        "future_steps": future,
    }
    if prior:  # entries without a prior keep their names
        tracking = f"-tracking-{TRACKING_VERSION}" if prior == "moving_world" else ""
        identity["prior"] = f"{prior}-{PRIOR_VERSION}{tracking}"
        identity["prior_files"] = PRIOR_FILES_VERSION
        identity["prior_poses"] = f"{prior_poses}-{ODOMETRY_VERSION}"
    if movers:  # entries without movers keep their names
        identity["movers"] = MOVER_FILES_VERSION
    if aligned:
        identity["aligned"] = f"{ALIGNED_FILES_VERSION}-{PRIOR_VERSION}"
    return entry_name(identity)


@dataclass(frozen=True, eq=False)
class CachedSource:
    """One source's cached range images (read-only memory map), windows and, for a network with
    a prior, each window's prior images and step motion, for an aligned_input network its
    aligned past and for a mover-weighted loss its future mover pixels; equal only to
    itself."""

    spec: str
    name: str
    folder: Path
    ranges: npt.NDArray[np.float32]
    windows: npt.NDArray[np.int64]
    priors: npt.NDArray[np.float32] | None = None
    motions: npt.NDArray[np.float32] | None = None
    movers: npt.NDArray[np.bool_] | None = None
    aligned: npt.NDArray[np.float32] | None = None

    def window(
        self, number: int, motion: bool = False, movers: bool = False
    ) -> npt.NDArray[np.float32]:
        """Range images [P + F, H, W] of window `number`, oldest first, then its F prior images
        when the cache has priors ([P + 2F, H, W]), its P aligned past images when the cache
        has them (the newest scan last, as it is), with `motion` an image filled with its
        step motion (augmenting it keeps it constant) and with `movers` last its F future
        scans' mover pixels as 0 / 1 (`split_movers` takes them off)."""
        images = np.asarray(self.ranges[self.windows[number]])
        stacked = [images]
        if self.priors is not None:
            stacked.append(self.priors[number])
        if self.aligned is not None:
            newest = self.aligned.shape[1]  # the P - 1 older scans are rendered, then it
            stacked += [self.aligned[number], images[newest : newest + 1]]
        if motion and self.priors is not None:
            if self.motions is None:
                raise TrainingError(f"{self.spec}: its cache entry has no step motions")
            stacked.append(np.full((1, *images.shape[1:]), self.motions[number], np.float32))
        if movers:
            if self.movers is None:
                raise TrainingError(f"{self.spec}: its cache entry has no mover pixels")
            stacked.append(np.asarray(self.movers[number], dtype=np.float32))
        return stacked[0] if len(stacked) == 1 else np.concatenate(stacked)


def _build(
    source: ScanSource,
    spec: str,
    geometry: SensorGeometry,
    past: int,
    future: int,
    folder: Path,
    prior: str = "",
    prior_poses: str = "source",
    movers: bool = False,
    aligned: bool = False,
) -> None:
    """Project every window of `source` (and render its prior and aligned past, keep its future
    mover pixels) into a new cache folder, renamed into place at the end."""
    with building(folder) as temporary:
        priors, motions, renders = [], [], []
        left_out = 0
        ranges = np.lib.format.open_memmap(
            temporary / "ranges.npy",
            mode="w+",
            dtype=np.float32,
            shape=(len(source), *geometry.shape),
        )
        written = np.zeros(len(source), dtype=bool)
        moving: list[npt.NDArray[np.bool_]] | None = [] if movers else None
        windows = []
        stream: Iterable[Scan] = source
        if prior_poses == "kiss_icp":  # the node's odometry, not the source's poses
            stream = (replace(scan, pose=None) for scan in source)
        odometry = StreamOdometry() if prior else None
        scans = evaluation_windows(stream, past, future, geometry, odometry=odometry)
        for window in tqdm(scans, desc=f"cache {spec}", unit="window", disable=None):
            if prior:
                try:
                    priors.append(prior_images(prior, window.past, future, geometry))
                    motions.append(step_motion(window.past))
                    if aligned:
                        renders.append(aligned_past(window.past, geometry)[:-1])
                except PriorError:  # the odometry failed inside this window
                    left_out += 1
                    continue
            images = np.concatenate([window.past.ranges, window.future_range])
            for index, image in zip(window.indices, images, strict=True):
                if not written[index]:
                    ranges[index], written[index] = image, True
            if moving is not None:
                if window.future_movers is None:
                    raise TrainingError(
                        f"{spec}: --mover-weight needs labels (moving classes), which this "
                        "source's scans lack (simulated drives and SemanticKITTI folders have them)"
                    )
                moving.append(window.future_movers)
            windows.append(window.indices)
        if not windows:
            raise TrainingError(
                f"{spec}: no {past} consecutive scans followed by {future} more ({len(source)} "
                "scans; a window never spans a reset"
                + (f"; {left_out} left out where the odometry failed)" if left_out else ")")
            )
        ranges.flush()
        del ranges
        np.save(temporary / "windows.npy", np.asarray(windows, dtype=np.int64))
        if prior:
            np.save(temporary / "priors.npy", np.stack(priors))
            np.save(temporary / "motions.npy", np.asarray(motions, dtype=np.float32))
        if moving is not None:
            np.save(temporary / "movers.npy", np.stack(moving))
        if aligned:
            np.save(temporary / "aligned.npy", np.stack(renders))
        meta = {
            "spec": spec,
            "name": str(source),
            "windows": len(windows),
            "scans": len(source),
            "left_out_odometry_failed": left_out,
        }
        (temporary / "source.json").write_text(json.dumps(meta, indent=2))


def cached_source(
    spec: str,
    geometry: SensorGeometry,
    past: int,
    future: int,
    cache: Path,
    prior: str = "",
    prior_poses: str = "source",
    movers: bool = False,
    aligned: bool = False,
) -> CachedSource:
    """The cache entry of `spec` (built first when missing), with each window's `prior` images
    (from `prior_poses`) when named, with `movers` its future mover pixels and with `aligned`
    (a prior's poses needed) its aligned past; SourceError on a bad spec, TrainingError when
    no window is left or `movers` finds no labels."""
    if aligned and not prior:
        raise TrainingError("the aligned past needs a prior's poses")
    with open_source(spec) as source:
        key = cache_key(
            spec, len(source), geometry, past, future, prior, prior_poses, movers, aligned
        )
        folder = cache / key
        if not (folder / "source.json").is_file():
            _build(
                source, spec, geometry, past, future, folder, prior, prior_poses, movers, aligned
            )
    meta = json.loads((folder / "source.json").read_text())
    ranges = np.load(folder / "ranges.npy", mmap_mode="r")
    windows = np.load(folder / "windows.npy")
    priors = np.load(folder / "priors.npy", mmap_mode="r") if prior else None
    motions = np.load(folder / "motions.npy") if prior else None
    moving = np.load(folder / "movers.npy", mmap_mode="r") if movers else None
    renders = np.load(folder / "aligned.npy", mmap_mode="r") if aligned else None
    return CachedSource(
        spec, meta["name"], folder, ranges, windows, priors, motions, moving, renders
    )


def moving_windows(source: CachedSource, min_step: float) -> npt.NDArray[np.int64]:
    """The numbers of the source's windows whose last step moved at least min_step metres (all
    of them for 0); TrainingError when min_step needs step motions the entry has not."""
    if not min_step:
        return np.arange(len(source.windows))
    if source.motions is None:
        raise TrainingError(f"{source.spec}: --min-step needs a prior's step motions")
    return np.flatnonzero(np.asarray(source.motions) >= min_step)


class WindowSet(Dataset[npt.NDArray[np.float32]]):
    """The windows of several cached sources, numbered one after the other; with min_step only
    those that moved at least that far in their last step (`moving_windows`)."""

    def __init__(
        self,
        sources: Sequence[CachedSource],
        motion: bool = False,
        min_step: float = 0.0,
        movers: bool = False,
    ) -> None:
        self.sources, self.motion, self.movers = tuple(sources), motion, movers
        self._numbers = [moving_windows(source, min_step) for source in self.sources]
        self._ends = np.cumsum([len(numbers) for numbers in self._numbers])

    def __len__(self) -> int:
        return int(self._ends[-1]) if len(self._ends) else 0

    def locate(self, index: int) -> tuple[CachedSource, int]:
        """The source of window `index` and its number there."""
        number = int(np.searchsorted(self._ends, index, side="right"))
        first = int(self._ends[number - 1]) if number else 0
        return self.sources[number], int(self._numbers[number][index - first])

    def __getitem__(self, index: int) -> npt.NDArray[np.float32]:
        source, number = self.locate(index)
        return source.window(number, self.motion, self.movers)


def augment(
    images: npt.NDArray[np.float32], rng: np.random.Generator, flip: bool, roll: bool
) -> npt.NDArray[np.float32]:
    """One window [P + F (+ F prior), H, W] turned as augment.Turn draws it, the same for every
    image."""
    return np.ascontiguousarray(Turn.draw(rng, images.shape[-1], flip, roll)(images))


def load_batch(
    windows: WindowSet, indices: Sequence[int], seed: int, epoch: int, flip: bool, roll: bool
) -> tuple[torch.Tensor, list[int]]:
    """Windows `indices` augmented as [B, P + F (+ F prior), H, W], and a seed for each one's
    sampled Chamfer loss: both depend only on (seed, epoch, window index), never on the process
    or batch."""
    images, seeds = [], []
    for index in indices:
        rng = sample_rng(seed, epoch, index)
        images.append(augment(windows[index], rng, flip, roll))
        seeds.append(int(rng.integers(2**62)))
    return torch.from_numpy(np.stack(images)), seeds


def split_movers(images: torch.Tensor, future: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Windows [B, ..., H, W] with their F mover images last (`CachedSource.window` with
    movers) -> (the windows without them, the mover pixels [B, F, H, W] bool)."""
    return images[:, :-future], images[:, -future:] > 0.5


def network_input(
    images: torch.Tensor, past: int, future: int, aligned: bool = False
) -> torch.Tensor:
    """The network's input [B, C, P, H, W] of windows [B, P + F (+ F prior (+ P aligned)
    (+ 1 motion)), H, W]: the past ranges, the prior's images, the aligned past (`aligned`) and
    the step motion when the windows have them."""
    if images.shape[1] == past + future:
        return images[:, None, :past]
    channels = [images[:, :past], images[:, past + future : past + 2 * future]]
    following = past + 2 * future
    if aligned:
        channels.append(images[:, following : following + past])
        following += past
    if images.shape[1] > following:
        channels.append(images[:, -1:].expand(-1, past, -1, -1))
    return torch.stack(channels, dim=1)
