"""The C heap of a process that runs the networks: freed blocks kept for reuse, and given back
to the operating system after an outlier.

A forward pass allocates and frees the same few 5-21 MB activations every window. glibc hands
blocks that large to mmap by default and unmaps them when freed, so every window page-faults
its activations in afresh (about 10,000 faults, a quarter of the network's time on 2 cores);
`keep_freed_memory` keeps them in the heap instead. glibc also keeps the heap pages of freed
blocks, so a process that decoded one 5-million-point cloud stays about 130 MB larger for the
rest of its life although nothing holds that memory; `release_freed_memory` returns them.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from collections.abc import Callable

__all__ = ["HEAP_BLOCK_LIMIT", "keep_freed_memory", "release_freed_memory"]

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
"""mallopt's parameter numbers (glibc's malloc.h)."""

HEAP_BLOCK_LIMIT = 32 * 1024 * 1024
"""Blocks up to this size come from the heap, not mmap: glibc's largest mmap threshold on 64-bit
systems, above the network's largest activation at the KITTI geometry (21 MB)."""

HEAP_KEPT = 512 * 1024 * 1024
"""Free memory the heap keeps at its top before giving it back on its own (a network's working
set; release_freed_memory still returns everything)."""


@functools.cache
def _libc_function(name: str) -> Callable[..., int] | None:
    """A glibc allocator function; None outside glibc (musl, macOS): nothing to do there."""
    library = ctypes.util.find_library("c")
    if library is None:
        return None
    function: Callable[..., int] | None = getattr(ctypes.CDLL(library), name, None)
    return function


@functools.cache
def keep_freed_memory() -> bool:
    """Serve blocks up to HEAP_BLOCK_LIMIT from the heap and keep up to HEAP_KEPT of freed memory
    there (glibc; once per process), so a forward pass reuses the pages of the last one instead
    of faulting them in; False where there is no mallopt."""
    mallopt = _libc_function("mallopt")
    if mallopt is None:
        return False
    return bool(
        mallopt(M_MMAP_THRESHOLD, HEAP_BLOCK_LIMIT) and mallopt(M_TRIM_THRESHOLD, HEAP_KEPT)
    )


def release_freed_memory() -> bool:
    """Return the C heap's free pages to the system (glibc); False where there is no malloc_trim."""
    trim = _libc_function("malloc_trim")
    if trim is None:
        return False
    trim(0)
    return True
