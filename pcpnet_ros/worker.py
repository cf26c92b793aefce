"""A latest-only worker: one thread handles the newest item put, older waiting ones are skipped.

A producer that must never wait (a subscription callback) puts items into a single-slot mailbox;
an item still waiting when the next arrives is replaced and counted, so a slow handler always
gets the newest. `stop` sets a cancel flag the handler can check between its steps and joins the
thread without a time limit: a handler inside a long native call (a network's forward pass) is
waited for, never left running into the interpreter's exit, where a C++ thread still running
aborts the process ("terminate called without an active exception"). No ROS here.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Generic, TypeVar

__all__ = ["LatestWorker"]

T = TypeVar("T")


class LatestWorker(Generic[T]):
    """Runs `handle` on the newest item put, in a thread of its own, until stopped; an exception
    from `handle` goes to `on_error` and the worker goes on with the next item."""

    def __init__(
        self,
        handle: Callable[[T], None],
        on_error: Callable[[Exception], None],
        name: str = "latest-worker",
    ) -> None:
        self._handle = handle
        self._on_error = on_error
        self._condition = threading.Condition()
        self._item: T | None = None
        self._waiting = False
        self._replaced = 0
        self._cancelled = threading.Event()
        # not a daemon: whatever happens, the interpreter's exit waits for the handler
        self._thread = threading.Thread(target=self._run, name=name)

    @property
    def replaced(self) -> int:
        """Items replaced by a newer one before the handler took them."""
        with self._condition:
            return self._replaced

    @property
    def cancelled(self) -> bool:
        """True once `stop` was called: a handler checks it between steps and returns early."""
        return self._cancelled.is_set()

    def start(self) -> None:
        """Start the thread."""
        self._thread.start()

    def put(self, item: T) -> None:
        """Hand `item` to the worker, replacing (and counting) one it has not taken yet."""
        with self._condition:
            if self._waiting:
                self._replaced += 1
            self._item, self._waiting = item, True
            self._condition.notify()

    def _take(self) -> T | None:
        with self._condition:
            while not self._waiting and not self._cancelled.is_set():
                self._condition.wait()
            if self._cancelled.is_set():
                return None
            item, self._item, self._waiting = self._item, None, False
            return item

    def _run(self) -> None:
        while True:
            item = self._take()
            if item is None:
                return
            try:
                self._handle(item)
            except Exception as error:  # a failed item must not end the worker
                if not self.cancelled:
                    self._on_error(error)

    def stop(self) -> None:
        """Cancel, wake the thread and wait for it: a running handler finishes (or returns at
        its next check of `cancelled`) before this returns."""
        with self._condition:
            self._cancelled.set()
            self._condition.notify_all()
        if self._thread.is_alive():
            self._thread.join()
