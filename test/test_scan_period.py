"""The estimated scan period once established: lost scans, bursts, rejected scans and real rate
changes (ScanWindow with scan_period 0)."""

from __future__ import annotations

import numpy as np

from pcpnet_ros.scan_period import RIVAL_SPACINGS, PeriodTracker
from pcpnet_ros.window import ResetReason, ScanWindow

PERIOD = 100_000_000
IMAGE = np.zeros((2, 4), np.float32)
PAST = 5


def _push_all(window: ScanWindow, stamps: list[int]) -> list[tuple[int, object, int, bool]]:
    """(stamp, reset reason, lost, full window after it) for each pushed stamp."""
    out = []
    for stamp in stamps:
        arrival = window.push(stamp, "velo", IMAGE)
        out.append((stamp, arrival.reset, arrival.lost, window.window() is not None))
    return out


def _steady(start: int, count: int, period: int = PERIOD) -> list[int]:
    return [start + i * period for i in range(count)]


def test_every_other_scan_lost_after_a_steady_start_keeps_the_period_and_says_so():
    window = ScanWindow(PAST)
    steady = _steady(0, 100)
    lossy = _steady(steady[-1] + 2 * PERIOD, 200, 2 * PERIOD)
    _push_all(window, steady)
    assert window.doubted_period_ns is None
    results = _push_all(window, lossy)
    assert window.scan_period_ns == PERIOD  # never flips to two periods
    assert all(reset is ResetReason.SCANS_LOST and lost == 1 for _, reset, lost, _ in results)
    assert not any(full for *_, full in results)  # no window of every-other scans
    assert window.doubted_period_ns == 2 * PERIOD
    back = _push_all(window, _steady(lossy[-1] + PERIOD, 10))
    assert back[PAST - 1][3] and window.doubted_period_ns is None


def test_a_burst_of_close_stamps_is_left_quickly_and_counts_no_lost_scans():
    """A 2 s burst 5 ms apart, then 10 Hz again: predicting again within a few scans."""
    window = ScanWindow(PAST)
    burst_period = 5_000_000
    steady = _steady(0, 50)
    burst = _steady(steady[-1] + burst_period, 400, burst_period)
    after = _steady(burst[-1] + PERIOD, 50)
    _push_all(window, steady)
    during = _push_all(window, burst)
    assert during[0][1] is ResetReason.TOO_SOON  # the first close scan cannot be the next scan
    assert window.scan_period_ns == burst_period  # the burst's own period, proven by its length
    results = _push_all(window, after)
    assert sum(lost for _, _, lost, _ in results) == 0
    assert window.scan_period_ns == PERIOD
    first_full = next(i for i, (*_, full) in enumerate(results) if full)
    assert first_full <= RIVAL_SPACINGS + PAST
    assert all(full for *_, full in results[first_full:])
    resets = [reset for _, reset, _, _ in results if reset is not None]
    assert ResetReason.SCANS_LOST not in resets
    assert resets[-1] is ResetReason.PERIOD_CHANGED


def test_a_rejected_scan_breaks_the_window_but_is_not_lost():
    window = ScanWindow(PAST)
    stamps = _steady(0, 30)
    results = []
    for index, stamp in enumerate(stamps):
        if index == 12:
            arrival = window.skip(stamp, "velo")
            assert arrival.reset is ResetReason.SCAN_REJECTED and arrival.lost == 0
            assert window.window() is None and len(window) == 0
            continue
        arrival = window.push(stamp, "velo", IMAGE)
        results.append((stamp, arrival, window.window()))
    assert sum(arrival.lost for _, arrival, _ in results) == 0
    assert all(arrival.reset is None for _, arrival, _ in results)
    windows = [w for *_, w in results if w is not None]
    rejected = stamps[12]
    for full in windows:  # no window spans the rejected scan
        first = full.stamp_ns - (PAST - 1) * PERIOD
        assert not first <= rejected <= full.stamp_ns
    assert windows[-1].stamp_ns == stamps[-1]
    assert len(windows) == 30 - PAST + 1 - PAST  # the rejected scan costs P windows, no more


def test_a_rejected_scan_after_a_real_gap_still_counts_the_lost_ones():
    window = ScanWindow(PAST)
    _push_all(window, _steady(0, 20))
    arrival = window.skip(22 * PERIOD, "velo")  # scans 20 and 21 were lost, 22 rejected
    assert arrival.reset is ResetReason.SCANS_LOST and arrival.lost == 2
    assert window.push(23 * PERIOD, "velo", IMAGE).reset is None


def test_a_real_rate_change_is_followed():
    """Spacings lost scans cannot explain: shorter, or 1.7 periods."""
    for new_period in (40_000_000, 170_000_000):
        window = ScanWindow(PAST)
        _push_all(window, _steady(0, 50))
        results = _push_all(window, _steady(50 * PERIOD, 30, new_period))
        assert window.scan_period_ns == new_period
        assert [r for _, r, _, _ in results].count(ResetReason.PERIOD_CHANGED) == 1
        assert results[-1][3]


def test_the_tracker_refines_the_period_with_jitter_and_keeps_a_doubted_multiple_apart():
    tracker = PeriodTracker()
    rng = np.random.default_rng(1)
    for spacing in PERIOD + rng.integers(-3_000_000, 3_000_000, 40):
        assert not tracker.add(int(spacing), 1.5)
    assert tracker.established and abs((tracker.period_ns or 0) - PERIOD) < 1_000_000
    for _ in range(RIVAL_SPACINGS):
        assert not tracker.add(3 * PERIOD, 1.5)
    assert tracker.doubted_ns == 3 * PERIOD and abs((tracker.period_ns or 0) - PERIOD) < 1e6
    assert not tracker.add(PERIOD, 1.5)
    assert tracker.doubted_ns is None


def test_a_configured_period_ignores_the_estimate():
    window = ScanWindow(PAST, scan_period=0.1)
    _push_all(window, _steady(0, 20))
    results = _push_all(window, _steady(20 * PERIOD, 20, 5_000_000))
    assert all(reset is None for _, reset, _, _ in results)  # as given: no rate checks
    assert window.scan_period_ns == PERIOD and window.doubted_period_ns is None
