"""ScanWindow on lossy, jittery and repeating streams, and the per-reason log throttle."""

from __future__ import annotations

import numpy as np
import pytest

from pcpnet_ros.ros.log_throttle import ReasonThrottle
from pcpnet_ros.scan_period import estimate_period_ns
from pcpnet_ros.window import ResetReason, ScanWindow

PERIOD = 100_000_000
IMAGE = np.zeros((2, 4), np.float32)


def _feed(window: ScanWindow, stamps: list[int]) -> list[tuple[int, ...] | None]:
    """Push every stamp; for each, the stamps of the full window it completes (or None)."""
    completed = []
    kept: list[int] = []
    for stamp in stamps:
        arrival = window.push(stamp, "velo", IMAGE)
        if arrival.duplicate:
            completed.append(None)
            continue
        kept = [] if arrival.reset is not None else kept
        kept = [*kept[-(len(window) - 1) :], stamp] if len(window) > 1 else [stamp]
        full = window.window()
        completed.append(tuple(kept) if full is not None else None)
    return completed


@pytest.mark.parametrize("drop_every", [3, 4, 7])
def test_windows_hold_only_consecutive_scans_whatever_is_lost(drop_every):
    sent = [i * PERIOD for i in range(200) if i % drop_every != drop_every - 1]
    window = ScanWindow(5)
    for stamps in filter(None, _feed(window, sent)):
        assert np.all(np.diff(stamps) == PERIOD), stamps
    assert window.scan_period_ns == PERIOD


def test_when_every_other_scan_is_lost_only_the_configured_period_knows():
    """Every spacing is two periods: no estimate can tell (the README says to set scan_period)."""
    sent = [i * PERIOD for i in range(0, 100, 2)]
    assert ScanWindow(5).scan_period_ns is None
    estimated, configured = ScanWindow(5), ScanWindow(5, scan_period=0.1)
    assert any(_feed(estimated, sent))
    assert not any(_feed(configured, sent))


def test_lost_scans_are_counted_and_the_period_is_not_inflated():
    window = ScanWindow(5)
    stamps = [0, 1, 2, 4, 5, 8, 9, 10, 11, 12, 13]
    arrivals = [window.push(s * PERIOD, "velo", IMAGE) for s in stamps]
    assert [a.lost for a in arrivals] == [0, 0, 0, 1, 0, 2, 0, 0, 0, 0, 0]
    assert [a.reset for a in arrivals].count(ResetReason.SCANS_LOST) == 2
    assert window.scan_period_ns == PERIOD
    full = window.window()
    assert full is not None
    assert full.stamp_ns == 13 * PERIOD
    assert [full.future_stamp_ns(k) for k in (1, 5)] == [14 * PERIOD, 18 * PERIOD]


def test_a_gap_found_only_later_still_restarts_the_window():
    """The second scan came two periods late, before any spacing was known: once the period is
    known, the first scan leaves the window."""
    window = ScanWindow(5)
    for stamp in (0, 2, 3, 4, 5, 6):
        window.push(stamp * PERIOD, "velo", IMAGE)
    full = window.window()
    assert full is not None and full.number == 1
    assert full.ranges.shape == (5, 2, 4)


def test_jitter_does_not_reset_and_the_period_is_its_median():
    rng = np.random.default_rng(0)
    stamps = np.cumsum(PERIOD + rng.integers(-5_000_000, 5_000_000, 100))
    window = ScanWindow(5)
    arrivals = [window.push(int(s), "velo", IMAGE) for s in stamps]
    assert all(a.reset is None for a in arrivals)
    assert abs((window.scan_period_ns or 0) - PERIOD) < 2_000_000


def test_duplicates_pauses_loops_and_frames():
    window = ScanWindow(3)
    assert window.push(0, "a", IMAGE).reset is None
    assert window.push(0, "a", IMAGE).duplicate
    assert window.push(PERIOD, "a", IMAGE).reset is None
    assert window.push(100 * PERIOD, "a", IMAGE).reset is ResetReason.PAUSED
    assert window.push(PERIOD, "a", IMAGE).reset is ResetReason.STAMP_BACKWARDS
    assert window.push(2 * PERIOD, "b", IMAGE).reset is ResetReason.FRAME_CHANGED
    assert len(window) == 1


def test_a_configured_period_is_used_as_given():
    window = ScanWindow(2, scan_period=0.05)
    assert window.scan_period_ns == 50_000_000
    assert window.push(0, "a", IMAGE).reset is None
    assert window.push(PERIOD, "a", IMAGE).reset is ResetReason.SCANS_LOST


def test_period_estimate_from_spacings():
    assert estimate_period_ns([]) is None
    assert estimate_period_ns([2 * PERIOD, PERIOD, 3 * PERIOD, PERIOD]) == PERIOD


class _Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_throttle_keeps_reasons_apart_and_reports_what_it_folded():
    clock, lines = _Clock(), []
    throttle = ReasonThrottle(5.0, clock)
    throttle("malformed", lines.append, "bad layout")
    clock.now = 1.0
    throttle("empty", lines.append, "no points")  # another reason: logged at once
    throttle("malformed", lines.append, "bad layout again")  # folded
    throttle("malformed", lines.append, "bad layout once more")  # folded
    assert lines == ["bad layout", "no points"]
    clock.now = 4.0
    throttle.flush()  # the period has not passed yet
    assert len(lines) == 2
    clock.now = 5.5
    throttle.flush()
    assert lines[-1] == "bad layout once more [2 like this in the last 5.5 s]"
    throttle.flush()
    assert len(lines) == 3  # nothing folded any more
    clock.now = 11.0
    throttle("malformed", lines.append, "bad layout later")
    assert lines[-1] == "bad layout later"


def test_the_newest_scan_s_pose_is_corrected_or_the_scan_withdrawn_by_its_stamp():
    """A scan pushed on trust (its registration running): its pose corrected in the window, or
    the scan withdrawn as a rejected one, so no later window spans it; only the newest, named by
    its stamp."""
    window = ScanWindow(3, scan_period=0.1)
    guess, registered = np.eye(4), np.diag([1.0, 1.0, 1.0, 1.0])
    registered[0, 3] = 1.5
    for number in range(3):
        window.push(number * PERIOD, "velo", IMAGE, pose=guess)
    window.correct_newest_pose(2 * PERIOD, registered)
    full = window.window()
    assert full is not None and full.poses is not None
    np.testing.assert_array_equal(full.poses[-1], registered)
    np.testing.assert_array_equal(full.poses[-2], guess)
    with pytest.raises(ValueError, match="not stamped"):
        window.correct_newest_pose(PERIOD, registered)  # not the newest
    assert window.withdraw_newest(2 * PERIOD).reset is ResetReason.SCAN_REJECTED
    assert window.window() is None and len(window) == 0
    with pytest.raises(ValueError, match="not stamped"):
        window.withdraw_newest(2 * PERIOD)  # withdrawn already
    window.push(3 * PERIOD, "velo", IMAGE, pose=guess)  # the stream goes on after it
    assert len(window) == 1
