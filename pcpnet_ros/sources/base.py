"""The interface every scan source implements: sized, indexable, iterable, yielding Scan."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from types import TracebackType

import numpy as np
import numpy.typing as npt

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.scan import Scan

__all__ = ["ScanSource", "SourceError", "relative_poses", "stamps_ns"]


class SourceError(PcpnetError, ValueError):
    """A scan source that cannot be opened or read; the message names the path or spec."""


class ScanSource(ABC):
    """A finite sequence of scans in time order, read on access (nothing is decoded up front).

    Each Scan has stamp_ns, frame_id, points [N, >=3] float32, optional labels [N] uint32 and an
    optional LiDAR pose [4, 4] float64 in the frame of the first scan (the first with a pose,
    where a bag's odometry starts late). A source that holds files open releases them on `close`
    (or at the end of a `with` block).
    """

    @abstractmethod
    def __len__(self) -> int:
        """Number of scans."""

    @abstractmethod
    def _read(self, index: int) -> Scan:
        """Scan `index`, with 0 <= index < len(self)."""

    def scan(self, index: int) -> Scan:
        """Scan `index` (negative counts from the end); IndexError outside the source."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"scan {index} out of range for {len(self)} scans of {self}")
        return self._read(index % len(self))

    def __getitem__(self, index: int) -> Scan:
        return self.scan(index)

    def __iter__(self) -> Iterator[Scan]:
        return (self._read(i) for i in range(len(self)))

    def close(self) -> None:  # noqa: B027 (deliberately a no-op by default, not abstract)
        """Release open files; a no-op for sources that hold none."""

    def __enter__(self) -> ScanSource:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


def stamps_ns(seconds: npt.ArrayLike) -> npt.NDArray[np.int64]:
    """Float seconds as integer nanoseconds, rounded to the nearest."""
    return np.rint(np.asarray(seconds, dtype=np.float64) * 1e9).astype(np.int64)


def relative_poses(poses: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Poses [N, 4, 4] re-expressed in the frame of the first: inv(P0) @ Pi (P0 becomes I)."""
    relative: npt.NDArray[np.float64] = np.linalg.inv(poses[0]) @ poses
    relative[0] = np.eye(4)
    return relative
