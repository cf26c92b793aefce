"""A drive simulated in memory, scan by scan on access (nothing is written), via pcpnet_ros.sim."""

from __future__ import annotations

import numpy as np

from pcpnet_ros.scan import Scan
from pcpnet_ros.sim.scenes import KNOBS, SCENES, SceneChoice
from pcpnet_ros.sim.simulator import SequenceSimulator, SimulationConfig, drive_config
from pcpnet_ros.sources.base import ScanSource, SourceError, stamps_ns

__all__ = ["SimulatedSource"]

_WHOLE = ("seed", "scans", "sequence")
"""Spec keys with whole-number values."""
_USAGE = (
    "sim:seed=S,scans=M,sequence=K[,scene=NAME|vary=1][,KNOB=X...] with NAME in "
    f"{'/'.join(SCENES)} and KNOB in {'/'.join(knob.name for knob in KNOBS)}"
)


class SimulatedSource(ScanSource):
    """Drive `sequence` of the simulated dataset `seed`: `scans` scans at 10 Hz from 0 s with
    SemanticKITTI labels and LiDAR poses relative to the first scan, in the scene `scenes` gives
    it; the same seed, sequence, config and scenes give the same scans as `simulate` writes."""

    def __init__(
        self,
        seed: int = 0,
        scans: int = 60,
        sequence: int = 0,
        config: SimulationConfig | None = None,
        frame_id: str = "velodyne",
        scenes: SceneChoice | None = None,
    ) -> None:
        self.seed, self.sequence, self.frame_id = seed, sequence, frame_id
        self.scenes = scenes or SceneChoice()
        drive = drive_config(config or SimulationConfig(), self.scenes, seed, sequence)
        self.simulator = SequenceSimulator(drive, seed, sequence, scans)
        self._origin = np.linalg.inv(self.simulator.pose(0))

    @classmethod
    def from_spec(cls, spec: str) -> SimulatedSource:
        """The drive of `sim` or `sim:key=value,...`: seed, scans, sequence (whole numbers, scans
        at least 1; defaults as in the constructor), scene=NAME (a preset) or vary=0/1 (knobs
        drawn per drive), and any scene knob as KNOB=X overriding them; each key at most once."""
        name, _, options = spec.partition(":")
        if name != "sim":
            raise SourceError(f"{spec!r}: a simulated drive is {_USAGE}")
        whole = {"seed": 0, "scans": 60, "sequence": 0}
        preset, vary = "sample", False
        knobs: dict[str, float] = {}
        seen: set[str] = set()
        for option in filter(None, options.split(",")):
            key, equals, value = option.partition("=")
            problem = _bad_option(key, equals, value, seen)
            if problem:
                raise SourceError(f"{spec!r}: bad simulated drive option {option!r}: {problem}")
            seen.add(key)
            if key in whole:
                whole[key] = int(value)
            elif key == "scene":
                preset = value
            elif key == "vary":
                vary = value == "1"
            else:
                knobs[key] = float(value)
        if vary and "scene" in seen:
            raise SourceError(f"{spec!r}: bad simulated drive: scene and vary=1 exclude each other")
        if whole["scans"] < 1:
            raise SourceError(f"{spec!r}: a simulated drive needs scans >= 1 ({_USAGE})")
        try:
            scenes = SceneChoice.create(preset, vary, knobs)
        except ValueError as error:
            raise SourceError(f"{spec!r}: bad simulated drive: {error}") from None
        return cls(whole["seed"], whole["scans"], whole["sequence"], scenes=scenes)

    def __len__(self) -> int:
        return len(self.simulator)

    def __str__(self) -> str:
        return f"simulated drive (seed {self.seed}, sequence {self.sequence}, {len(self)} scans)"

    def _read(self, index: int) -> Scan:
        scan = self.simulator.scan(index)
        pose = np.eye(4) if index == 0 else self._origin @ scan.pose
        stamp = int(stamps_ns(scan.stamp))
        return Scan(stamp, self.frame_id, scan.points, scan.labels, pose)


def _bad_option(key: str, equals: str, value: str, seen: set[str]) -> str:
    """What is wrong with the spec option `key=value` (empty when nothing is)."""
    knobs = {knob.name for knob in KNOBS}
    if key not in {*_WHOLE, "scene", "vary", *knobs} or not equals:
        return f"expected {_USAGE}"
    if key in seen:
        return f"{key} given twice"
    if key in _WHOLE and not value.isdigit():
        return f"{key} must be a whole number >= 0"
    if key == "scene" and value not in SCENES:
        return f"unknown scene (choose from {', '.join(SCENES)})"
    if key == "vary" and value not in {"0", "1"}:
        return "vary must be 0 or 1"
    if key in knobs:
        try:
            float(value)
        except ValueError:
            return f"{key} must be a number"
    return ""
