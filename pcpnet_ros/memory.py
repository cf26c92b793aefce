"""Giving freed memory back to the operating system after an outlier.

glibc keeps the heap pages of freed blocks for reuse, so a process that decoded one
5-million-point cloud stays about 130 MB larger for the rest of its life although nothing holds
that memory. `malloc_trim` returns those pages.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from collections.abc import Callable

__all__ = ["release_freed_memory"]


@functools.cache
def _malloc_trim() -> Callable[[int], int] | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    trim: Callable[[int], int] | None = getattr(ctypes.CDLL(name), "malloc_trim", None)
    return trim  # absent outside glibc (musl, macOS): nothing to do there


def release_freed_memory() -> bool:
    """Return the C heap's free pages to the system (glibc); False where there is no malloc_trim."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
