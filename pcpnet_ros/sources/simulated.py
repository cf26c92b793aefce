"""A drive simulated in memory, scan by scan on access (nothing is written), via pcpnet_ros.sim."""

from __future__ import annotations

import numpy as np

from pcpnet_ros.scan import Scan
from pcpnet_ros.sim.simulator import SequenceSimulator, SimulationConfig
from pcpnet_ros.sources.base import ScanSource, SourceError, stamps_ns

__all__ = ["SimulatedSource"]


class SimulatedSource(ScanSource):
    """Drive `sequence` of the simulated dataset `seed`: `scans` scans at 10 Hz from 0 s with
    SemanticKITTI labels and LiDAR poses relative to the first scan; the same seed, sequence and
    config give the same scans as `simulate` writes."""

    def __init__(
        self,
        seed: int = 0,
        scans: int = 60,
        sequence: int = 0,
        config: SimulationConfig | None = None,
        frame_id: str = "velodyne",
    ) -> None:
        self.seed, self.sequence, self.frame_id = seed, sequence, frame_id
        self.simulator = SequenceSimulator(config or SimulationConfig(), seed, sequence, scans)
        self._origin = np.linalg.inv(self.simulator.pose(0))

    @classmethod
    def from_spec(cls, spec: str) -> SimulatedSource:
        """The drive of `sim` or `sim:key=value,...` with keys seed, scans, sequence (whole
        numbers, scans at least 1; defaults as in the constructor)."""
        name, _, options = spec.partition(":")
        values = {"seed": 0, "scans": 60, "sequence": 0}
        for option in filter(None, options.split(",")):
            key, equals, value = option.partition("=")
            if name != "sim" or key not in values or not equals or not value.isdigit():
                raise SourceError(
                    f"{spec!r}: bad simulated drive option {option!r} (expected "
                    f"sim:KEY=N,... with KEY in {sorted(values)})"
                )
            values[key] = int(value)
        if name != "sim" or values["scans"] < 1:
            raise SourceError(
                f"{spec!r}: a simulated drive is sim:seed=S,scans=M,sequence=K, M >= 1"
            )
        return cls(values["seed"], values["scans"], values["sequence"])

    def __len__(self) -> int:
        return len(self.simulator)

    def __str__(self) -> str:
        return f"simulated drive (seed {self.seed}, sequence {self.sequence}, {len(self)} scans)"

    def _read(self, index: int) -> Scan:
        scan = self.simulator.scan(index)
        pose = np.eye(4) if index == 0 else self._origin @ scan.pose
        stamp = int(stamps_ns(scan.stamp))
        return Scan(stamp, self.frame_id, scan.points, scan.labels, pose)
