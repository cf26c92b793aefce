"""The core's worker: newest item wins (or, with more slots, every item in order), dropped ones
are counted, stop waits for a handler in progress and an exception does not end the worker."""

from __future__ import annotations

import threading

from pcpnet_ros.ros.client import wait_for
from pcpnet_ros.worker import LatestWorker


def test_a_busy_handler_gets_the_newest_item_and_the_replaced_ones_are_counted():
    release, busy, second = threading.Event(), threading.Event(), threading.Event()
    handled: list[int] = []

    def handle(item: int) -> None:
        handled.append(item)
        if item == 0:
            busy.set()
            release.wait()
        else:
            second.set()

    worker: LatestWorker[int] = LatestWorker(handle, print)
    worker.start()
    worker.put(0)
    assert busy.wait(30)
    for item in range(1, 5):  # the handler is busy with 0: each replaces the one before
        worker.put(item)
    assert worker.replaced == 3
    release.set()
    assert second.wait(30)
    worker.stop()
    assert handled == [0, 4]


def test_stop_waits_for_the_handler_and_errors_go_to_on_error():
    errors: list[Exception] = []
    failed, started, finish = threading.Event(), threading.Event(), threading.Event()
    finished: list[bool] = []

    def handle(item: str) -> None:
        started.set()
        finish.wait()
        finished.append(worker.cancelled)  # the handler sees the cancel flag

    def on_error(error: Exception) -> None:
        errors.append(error)
        failed.set()

    def fail(item: str) -> None:
        raise ValueError(f"bad {item}")

    worker: LatestWorker[str] = LatestWorker(
        lambda item: fail(item) if item == "item" else handle(item), on_error
    )
    worker.start()
    worker.put("item")
    assert failed.wait(30)
    worker.put("long")  # the worker goes on after the error
    assert started.wait(30)
    stopper = threading.Thread(target=worker.stop)
    stopper.start()
    assert wait_for(lambda: worker.cancelled, 30)
    assert not finished and stopper.is_alive()  # stop waits while the handler runs
    finish.set()
    stopper.join(30)
    assert not stopper.is_alive()
    assert finished == [True]
    assert [str(error) for error in errors] == ["bad item"]


def test_with_more_slots_a_busy_handler_gets_every_item_in_order_up_to_the_capacity():
    """`pending` counts the items waiting and the one being handled, until it returns."""
    release, busy, done = threading.Event(), threading.Event(), threading.Event()
    handled: list[int] = []

    def handle(item: int) -> None:
        handled.append(item)
        if item == 0:
            busy.set()
            release.wait()
        if item == 5:
            done.set()

    worker: LatestWorker[int] = LatestWorker(handle, print, capacity=3)
    worker.start()
    worker.put(0)
    assert busy.wait(30)
    for item in range(1, 6):  # 1 and 2 are dropped for 4 and 5: three wait at most
        worker.put(item)
    assert worker.replaced == 2
    assert worker.pending == 4 and worker.waiting == 3  # the item being handled counts
    release.set()
    assert done.wait(30)
    assert wait_for(lambda: worker.pending == 0, 30)  # pending until the handler returns
    worker.stop()
    assert handled == [0, 3, 4, 5]


class _Blocking:
    """A handler that holds item (0,) until released and signals when it handles (9,)."""

    def __init__(self) -> None:
        self.release, self.busy, self.done = threading.Event(), threading.Event(), threading.Event()
        self.handled: list[tuple[int, ...]] = []

    def handle(self, item: tuple[int, ...]) -> None:
        self.handled.append(item)
        if item == (0,):
            self.busy.set()
            self.release.wait()
        if item == (9,):
            self.done.set()


def _merge_negatives(waiting: tuple[int, ...], item: tuple[int, ...]) -> tuple[int, ...] | None:
    """Negative items (refusals, say) merge into a waiting negative one."""
    return waiting + item if waiting[0] < 0 and item[0] < 0 else None


def test_merged_items_share_a_place_and_push_nothing_out():
    """Negative items (refusals, say) merge into a waiting negative one; the positive ones behind
    a busy handler all survive a flood of them."""
    handler = _Blocking()
    handle, handled, merge = handler.handle, handler.handled, _merge_negatives
    busy, release, done = handler.busy, handler.release, handler.done

    worker: LatestWorker[tuple[int, ...]] = LatestWorker(handle, print, capacity=3)
    worker.start()
    worker.put((0,), merge)
    assert busy.wait(30)
    worker.put((1,), merge)
    for refusal in range(-1, -101, -1):
        worker.put((refusal,), merge)
    worker.put((9,), merge)
    assert worker.replaced == 0 and worker.waiting == 3
    release.set()
    assert done.wait(30)
    worker.stop()
    assert handled == [(0,), (1,), tuple(range(-1, -101, -1)), (9,)]


def test_a_dropped_item_counts_its_weight():
    """An item standing for several (refusals merged into one place) counts as many when a newer
    one pushes it out, so a count of dropped clouds stays a count of clouds."""
    handler = _Blocking()
    handle, handled, merge = handler.handle, handler.handled, _merge_negatives
    busy, release, done = handler.busy, handler.release, handler.done

    worker: LatestWorker[tuple[int, ...]] = LatestWorker(handle, print, weight=len)
    worker.start()
    worker.put((0,), merge)
    assert busy.wait(30)
    for refusal in range(-1, -6, -1):
        worker.put((refusal,), merge)  # five refusals, one place
    worker.put((8,), merge)  # pushes the five out
    worker.put((9,), merge)  # pushes the 8 out
    assert worker.replaced == 6
    release.set()
    assert done.wait(30)
    worker.stop()
    assert handled == [(0,), (9,)]
