"""Warnings throttled per cause: every cause is heard, none floods the log.

rclpy's own throttle is per call site, so one rejection hides every other one that follows within
the period. Here each key has its own period; the node keys on the cause (a rejection's reason
plus the fault's kind, e.g. `rejected_malformed:no_z`), so one malformed kind never hides
another. Repeats inside the period are folded into a count that the next line of that key (or
`flush`, called from a timer) reports.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["ReasonThrottle"]

Log = Callable[[str], object]


@dataclass
class _Reason:
    last_logged: float
    folded: int = 0
    last_message: str = ""
    log: Log | None = None


class ReasonThrottle:
    """Logs each reason at most once per `period_s`, with the count of repeats folded since."""

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.period_s = period_s
        self._clock = clock
        self._reasons: dict[str, _Reason] = {}
        self._lock = threading.Lock()

    def __call__(self, reason: str, log: Log, message: str) -> None:
        """Log `message` through `log` now, or fold it if `reason` was logged within the period."""
        now = self._clock()
        with self._lock:
            state = self._reasons.get(reason)
            if state is not None and now - state.last_logged < self.period_s:
                state.folded += 1
                state.last_message, state.log = message, log
                return
            folded = state.folded if state is not None else 0
            self._reasons[reason] = _Reason(last_logged=now)
        if folded and state is not None:
            message += f" [{folded} more like this in the {now - state.last_logged:.1f} s before]"
        log(message)

    def flush(self) -> None:
        """Report the repeats folded for reasons whose period has passed without a new line."""
        now = self._clock()
        due: list[tuple[Log, str]] = []
        with self._lock:
            for state in self._reasons.values():
                if (
                    state.folded
                    and state.log is not None
                    and now - state.last_logged >= self.period_s
                ):
                    seconds = now - state.last_logged
                    summary = f" [{state.folded} like this in the last {seconds:.1f} s]"
                    due.append((state.log, state.last_message + summary))
                    state.folded, state.last_logged = 0, now
        for log, line in due:
            log(line)
