"""The scan period of a stream, estimated from its stamps: neither lost scans nor bursts move it.

`ScanWindow` (pcpnet_ros.pipeline) asks it for the period against which it finds gaps; the node
reports a doubted spacing. Stamps and spacings are integer nanoseconds.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

__all__ = [
    "AGREEMENT",
    "PAUSE_PERIODS",
    "RIVAL_SPACINGS",
    "SETTLING_SPACINGS",
    "SPACING_HISTORY",
    "TOO_SOON_FRACTION",
    "PeriodTracker",
    "estimate_period_ns",
]

PAUSE_PERIODS = 10
"""A gap longer than this many scan periods is a pause (or a jump), not lost scans."""

SPACING_HISTORY = 50
"""How many recent stamp spacings the scan period is estimated from."""

SETTLING_SPACINGS = 5
"""Spacings estimated freely before the period counts as established; from then on only
spacings near it refine it, and another period must prove itself (see PeriodTracker)."""

RIVAL_SPACINGS = 3
"""Consecutive agreeing spacings away from the established period that make it a rival."""

TOO_SOON_FRACTION = 0.5
"""A spacing below this fraction of the period cannot be the next scan of the same sensor."""

AGREEMENT = 0.1
"""Relative tolerance within which spacings agree with each other or with a period's multiple."""


def estimate_period_ns(spacings: Sequence[int]) -> int | None:
    """The sensor's scan period from recent stamp spacings (ns), robust to lost scans: spacings
    cluster at multiples of the period, so take the median of those within 1.5x of a low
    percentile (a lost scan doubles a spacing; it can never shrink one)."""
    if not spacings:
        return None
    ordered = sorted(spacings)
    floor = ordered[len(ordered) // 10]
    single = [s for s in ordered if s * 2 <= floor * 3]
    return int(np.median(single)) if single else floor


def _agree(a: float, b: float) -> bool:
    return abs(a - b) <= AGREEMENT * max(a, b)


class PeriodTracker:
    """The scan period estimated from stamp spacings, which neither lost scans nor bursts move.

    The first SETTLING_SPACINGS spacings are estimated freely (estimate_period_ns); then the period
    is established and only spacings near it refine it. RIVAL_SPACINGS agreeing spacings in a row
    away from it make a rival, which replaces it only where lost scans cannot explain it: shorter,
    not near a multiple, beyond PAUSE_PERIODS, or a period the stream had before. A rival near a
    small multiple (every other scan lost, or the sensor slowed: stamps cannot tell which) is only
    reported, as `doubted_ns`, while it lasts.
    """

    def __init__(self) -> None:
        self._spacings: deque[int] = deque(maxlen=SPACING_HISTORY)
        self._run: deque[int] = deque(maxlen=SPACING_HISTORY)
        self._previous: deque[int] = deque(maxlen=4)
        self._established = False
        self.doubted_ns: int | None = None
        """A sustained spacing near a multiple of the period, kept from replacing it."""

    @property
    def period_ns(self) -> int | None:
        """The current estimate (None before any spacing)."""
        return estimate_period_ns(self._spacings)

    @property
    def established(self) -> bool:
        """True once the period no longer follows every spacing."""
        return self._established

    def add(self, spacing_ns: int, gap_factor: float) -> bool:
        """Take one spacing (a spacing above `gap_factor` periods is a gap); True when a rival
        period has just replaced the established one."""
        period = self.period_ns
        if not self._established or period is None:
            self._spacings.append(spacing_ns)
            self._established = len(self._spacings) >= SETTLING_SPACINGS
            return False
        if TOO_SOON_FRACTION * period <= spacing_ns <= gap_factor * period:
            self._spacings.append(spacing_ns)
            self._run.clear()
            self.doubted_ns = None
            return False
        if self._run and not _agree(spacing_ns, float(np.median(self._run))):
            self._run.clear()
        self._run.append(spacing_ns)
        if len(self._run) < RIVAL_SPACINGS:
            return False
        rival = int(np.median(self._run))
        if self._lost_scans_explain(rival, period):
            self.doubted_ns = rival
            return False
        self._previous.append(period)
        self._spacings.clear()
        self._spacings.extend(self._run)
        self._run.clear()
        self.doubted_ns = None
        return True

    def _lost_scans_explain(self, rival: int, period: int) -> bool:
        if any(_agree(rival, before) for before in self._previous):
            return False
        multiple = rival / period
        return 2 <= round(multiple) <= PAUSE_PERIODS and abs(multiple - round(multiple)) <= 0.1
