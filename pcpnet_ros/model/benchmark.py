"""Model timings: the eager reference-style forward, the exported fp32 file, reduced precision.

All three run on the same input in one process, interleaved; each is reported as the median (and
spread) of several runs after warm-up, and the exported outputs are compared with the eager one.
Where the runtime refuses the reduced precision (the device lacks it, or the export measured it
outside the limits on this model), the report gives the refusal instead of its timing.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from pcpnet_ros.model.errors import ModelError
from pcpnet_ros.model.export import export_model
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.model.runtime import ModelRuntime, verdict_refusal
from pcpnet_ros.model_file import check_device
from pcpnet_ros.precision import unavailable_reason

__all__ = [
    "ModelBenchmark",
    "Timing",
    "benchmark_model",
    "calibrate_batch_norm",
    "time_interleaved",
]


@dataclass(frozen=True)
class Timing:
    """Wall-clock seconds of repeated runs of one thing."""

    label: str
    seconds: tuple[float, ...]

    @property
    def median(self) -> float:
        return statistics.median(self.seconds)

    def line(self) -> str:
        """'label  median s  (min - max, n runs)'."""
        low, high = min(self.seconds), max(self.seconds)
        return (
            f"{self.label:<34} {self.median:8.3f} s  (min {low:.3f}, max {high:.3f}, "
            f"{len(self.seconds)} runs)"
        )


def _synchronize() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def time_interleaved(
    calls: dict[str, tuple[Callable[[], Any], int]], warmup: int = 2
) -> dict[str, Timing]:
    """Time each {label: (call, repeats)} after `warmup` untimed runs, round-robin: on a shared
    machine, load from other processes then slows all of them alike and the ratios hold."""
    for call, _ in calls.values():
        for _ in range(warmup):
            call()
    seconds: dict[str, list[float]] = {label: [] for label in calls}
    for round_index in range(max(repeats for _, repeats in calls.values())):
        for label, (call, repeats) in calls.items():
            if round_index < repeats:
                _synchronize()
                start = time.perf_counter()
                call()
                _synchronize()
                seconds[label].append(time.perf_counter() - start)
    return {label: Timing(label, tuple(values)) for label, values in seconds.items()}


def calibrate_batch_norm(model: PCPNet, past_range: torch.Tensor) -> None:
    """Set every batch norm's statistics to those of `past_range` (then eval mode).

    Random weights with PyTorch's default statistics give nearly constant outputs (a few mm of
    spread), on which any precision looks exact; calibrated, activations are normalised as in
    a trained network and the outputs vary over metres: a harder test of reduced precision.
    """
    for module in model.modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm):
            module.reset_running_stats()
            module.momentum = None  # cumulative average: one batch gives its exact statistics
    model.train()
    for module in model.modules():
        if isinstance(module, nn.Dropout):
            module.eval()
    with torch.no_grad():
        model(past_range)
    model.eval()


@dataclass(frozen=True)
class ModelBenchmark:
    """Timings and output differences of one benchmark run."""

    description: str
    eager: Timing
    exported: Timing
    reduced: Timing | None
    exported_max_abs_range: float
    exported_max_abs_mask_logits: float
    reduced_median_abs_range: float | None
    reduced_max_abs_range: float | None
    reduced_mask_agreement: float | None
    reduced_refusal: str | None = None
    """Why the reduced precision asked for was not run (then `reduced` is None)."""

    def lines(self) -> list[str]:
        """Human-readable report."""
        lines = [self.description, self.eager.line(), self.exported.line()]
        if self.reduced is not None:
            lines.append(self.reduced.line())
        if self.reduced_refusal is not None:
            lines.append(f"reduced precision not run: {self.reduced_refusal}")
        lines.append(
            f"speed-up exported fp32 vs eager: {self.eager.median / self.exported.median:.2f}x"
        )
        if self.reduced is not None:
            lines.append(
                f"speed-up {self.reduced.label.split()[1]} vs eager: "
                f"{self.eager.median / self.reduced.median:.2f}x, vs exported fp32: "
                f"{self.exported.median / self.reduced.median:.2f}x"
            )
        lines.append(
            f"exported fp32 vs eager, max abs: range {self.exported_max_abs_range:.2e} m, mask "
            f"logits {self.exported_max_abs_mask_logits:.2e}"
        )
        if self.reduced is not None:
            lines.append(
                f"reduced precision vs exported fp32: median |range diff| "
                f"{self.reduced_median_abs_range:.4f} m (max {self.reduced_max_abs_range:.3f} m), "
                f"mask agreement {100 * (self.reduced_mask_agreement or 0):.2f} %"
            )
        return lines

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form (seconds lists, medians, differences)."""
        timings = [t for t in (self.eager, self.exported, self.reduced) if t is not None]
        return {
            "description": self.description,
            "timings": {t.label: {"median": t.median, "seconds": list(t.seconds)} for t in timings},
            "exported_max_abs_range": self.exported_max_abs_range,
            "exported_max_abs_mask_logits": self.exported_max_abs_mask_logits,
            "reduced_median_abs_range": self.reduced_median_abs_range,
            "reduced_max_abs_range": self.reduced_max_abs_range,
            "reduced_mask_agreement": self.reduced_mask_agreement,
            "reduced_refusal": self.reduced_refusal,
        }


def benchmark_model(
    model: PCPNet,
    past_range: torch.Tensor,
    weights: dict[str, Any],
    repeats: int = 7,
    eager_repeats: int = 3,
    device: str = "cpu",
    precision: str | None = "bf16",
) -> ModelBenchmark:
    """Time the eager module, its exported file in fp32 and in `precision` (None: skip) on
    `past_range` [B, 1, P, H, W]; the exported file goes through a temporary directory. A
    precision the runtime refuses is reported as `reduced_refusal`, not timed."""
    model = model.eval()
    runtime_device = check_device(device, ModelError)
    inputs = past_range.to(device)
    eager_label, exported_label = "eager (reference-style) fp32", "exported fp32"
    reduced_label = f"exported {precision}"
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "model.pt"
        exported = export_model(
            model, weights, path, check_input=past_range.cpu(), log=lambda _: None
        )
        refusal = None
        if precision is not None:
            refusal = unavailable_reason(precision, runtime_device) or verdict_refusal(
                exported.metadata, precision
            )
        eager_model = model.to(device)
        runtime = ModelRuntime(path, device=device)
        with torch.inference_mode():
            calls = {
                eager_label: (lambda: eager_model(inputs), eager_repeats),
                exported_label: (lambda: runtime.forward(inputs), repeats),
            }
            reduced_output = None
            if precision is not None and refusal is None:
                fast = ModelRuntime(path, device=device, precision=precision)
                calls[reduced_label] = (lambda: fast.forward(inputs), repeats)
                reduced_output = fast.forward(inputs)
            timings = time_interleaved(calls, warmup=1)
            reference = eager_model(inputs)
        fp32 = runtime.forward(inputs)
    batch, _, steps, height, width = past_range.shape
    description = (
        f"PCPNet {list(model.config.channels)}, batch {batch}, {steps} x {height} x {width}, "
        f"{device}, {torch.get_num_threads()} threads, torch {torch.__version__}"
    )
    differences: dict[str, float | None] = {
        "median": None,
        "max": None,
        "agreement": None,
    }
    if reduced_output is not None:
        difference = (reduced_output[0] - fp32[0]).abs().flatten()
        differences = {
            "median": float(difference.median()),
            "max": float(difference.max()),
            "agreement": float(((reduced_output[1] >= 0) == (fp32[1] >= 0)).float().mean()),
        }
    return ModelBenchmark(
        description=description,
        eager=timings[eager_label],
        exported=timings[exported_label],
        reduced=timings.get(reduced_label),
        exported_max_abs_range=float((fp32[0] - reference[0]).abs().max()),
        exported_max_abs_mask_logits=float((fp32[1] - reference[1]).abs().max()),
        reduced_median_abs_range=differences["median"],
        reduced_max_abs_range=differences["max"],
        reduced_mask_agreement=differences["agreement"],
        reduced_refusal=refusal,
    )
