"""A latest-only worker: one thread handles the newest item put, older waiting ones are skipped.

A producer that must never wait (a subscription callback) puts items into a mailbox of
`capacity` slots (1: latest-only); the oldest item still waiting when a full mailbox takes the
next is dropped and counted, so a slow handler gets the newest (or, with more slots, every item
in order, as long as it catches up within `capacity`). `stop` sets a cancel flag the handler can
check between its steps and joins the thread without a time limit: a handler inside a long
native call (a network's forward pass) is waited for, never left running into the
interpreter's exit, where a C++ thread still running aborts the process ("terminate called
without an active exception"). No ROS here.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

__all__ = ["LatestWorker"]

T = TypeVar("T")


class LatestWorker(Generic[T]):
    """Runs `handle` on the items put, oldest first, in a thread of its own, until stopped,
    keeping at most `capacity` waiting (an item dropped counts `weight(item)`, default 1: an
    item standing for several); an exception from `handle` goes to `on_error` and the
    worker goes on with the next item. `nice` > 0 lowers the thread's scheduling priority by as
    much (Linux), and with it that of the threads it starts (a network's OpenMP team), so that
    on a busy CPU the other threads of the process come first."""

    def __init__(
        self,
        handle: Callable[[T], None],
        on_error: Callable[[Exception], None],
        name: str = "latest-worker",
        capacity: int = 1,
        nice: int = 0,
        weight: Callable[[T], int] | None = None,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._handle = handle
        self._on_error = on_error
        self._nice = nice
        self._weight = weight
        self._condition = threading.Condition()
        self._items: deque[T] = deque(maxlen=capacity)
        self._replaced = 0
        self._handling = False
        self._cancelled = threading.Event()
        # not a daemon: whatever happens, the interpreter's exit waits for the handler
        self._thread = threading.Thread(target=self._run, name=name)

    @property
    def replaced(self) -> int:
        """Items dropped for a newer one before the handler took them (each counted by its
        weight)."""
        with self._condition:
            return self._replaced

    @property
    def waiting(self) -> int:
        """Items put and not yet taken by the handler."""
        with self._condition:
            return len(self._items)

    def any_waiting(self, test: Callable[[T], bool]) -> bool:
        """Whether an item put and not yet taken passes `test`."""
        with self._condition:
            return any(test(item) for item in self._items)

    @property
    def pending(self) -> int:
        """Items put and not yet handled: those waiting and the one being handled."""
        with self._condition:
            return len(self._items) + self._handling

    @property
    def cancelled(self) -> bool:
        """True once `stop` was called: a handler checks it between steps and returns early."""
        return self._cancelled.is_set()

    def start(self) -> None:
        """Start the thread."""
        self._thread.start()

    def put(self, item: T, merge: Callable[[T, T], T | None] | None = None) -> None:
        """Hand `item` to the worker, dropping (and counting) the oldest waiting one when
        `capacity` items wait already; with `merge`, into the newest waiting item instead when
        merge(newest, item) gives one."""
        with self._condition:
            if merge is not None and self._items:
                merged = merge(self._items[-1], item)
                if merged is not None:
                    self._items[-1] = merged
                    self._condition.notify()
                    return
            if len(self._items) == self._items.maxlen:
                oldest = self._items[0]
                self._replaced += 1 if self._weight is None else self._weight(oldest)
            self._items.append(item)
            self._condition.notify()

    def _take(self) -> T | None:
        with self._condition:
            while not self._items and not self._cancelled.is_set():
                self._condition.wait()
            if self._cancelled.is_set():
                return None
            self._handling = True
            return self._items.popleft()

    def _run(self) -> None:
        if self._nice:
            _lower_priority(self._nice)
        while True:
            item = self._take()
            if item is None:
                return
            try:
                self._handle(item)
            except Exception as error:  # a failed item must not end the worker
                if not self.cancelled:
                    self._on_error(error)
            finally:
                with self._condition:
                    self._handling = False

    def stop(self) -> None:
        """Cancel, wake the thread and wait for it: a running handler finishes (or returns at
        its next check of `cancelled`) before this returns."""
        with self._condition:
            self._cancelled.set()
            self._condition.notify_all()
        if self._thread.is_alive():
            self._thread.join()


def _lower_priority(nice: int) -> None:
    """Add `nice` to the calling thread's nice value (Linux: per thread; threads it creates
    inherit it); nothing where the system has no per-thread priority."""
    if not hasattr(os, "setpriority"):
        return
    thread = threading.get_native_id()
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, thread, os.getpriority(os.PRIO_PROCESS, thread) + nice)
