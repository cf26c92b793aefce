"""The precisions networks run and train in: one table of names and torch dtypes, and whether a
device can run each (the node, training, the model runtime, export and benchmarks all ask here).
"""

from __future__ import annotations

import torch

__all__ = [
    "CPU_PRECISIONS",
    "CUDA_ONLY",
    "DTYPES",
    "PRECISIONS",
    "REDUCED_PRECISIONS",
    "cpu_bf16_supported",
    "has_onednn",
    "unavailable_reason",
]

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}
"""Precision name -> the dtype a network (body) computes in."""

PRECISIONS = tuple(DTYPES)
"""The precision names, fp32 first."""

REDUCED_PRECISIONS = PRECISIONS[1:]
"""The precisions other than fp32."""

CUDA_ONLY = ("fp16",)
"""The precisions only CUDA devices run."""

CPU_PRECISIONS = tuple(name for name in PRECISIONS if name not in CUDA_ONLY)
"""The precisions a CPU can run at all; bf16 only where cpu_bf16_supported."""


def has_onednn() -> bool:
    """Whether this torch build has oneDNN (the fast CPU convolutions, and CPU bf16)."""
    return bool(torch.backends.mkldnn.is_available())  # type: ignore[no-untyped-call]


def cpu_bf16_supported() -> bool:
    """Whether oneDNN runs bf16 convolutions on this CPU (it needs AVX-512; fast only with
    AVX-512 BF16 or AMX; not on AVX2-only CPUs such as AMD Zen 3)."""
    return has_onednn() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def unavailable_reason(precision: str, device: torch.device) -> str | None:
    """Why `precision` cannot run on `device` (one that exists here), as a sentence with the
    alternative; None where it can (or where the name is not a precision at all)."""
    if device.type == "cpu" and precision in CUDA_ONLY:
        return f"precision {precision!r} needs a CUDA device; use 'bf16' on CPU"
    if precision == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        return f"precision 'bf16' is not supported by {device}; use 'fp16'"
    if precision == "bf16" and device.type == "cpu" and not cpu_bf16_supported():
        return "precision 'bf16' needs a CPU with AVX-512 (BF16/AMX for speed)"
    return None
