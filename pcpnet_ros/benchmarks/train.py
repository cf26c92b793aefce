"""Training-step timings: the eager reference-style PCPNet against FastTrainingPCPNet.

A step is forward, an L1 range + BCE mask loss, backward and an Adam step, on one input
window (the real scans of an npz, or a synthetic sample_input) repeated to the batch size.
Eager and fast steps of one batch size run interleaved in one process (load from other jobs
slows both alike); eager steps under bf16 autocast run in a child process, because oneDNN's
bf16 conv3d backward crashes the process on this CPU and torch (SIGSEGV at the
full-resolution layers). Peak memory is the growth of the
process's resident set during one step, after malloc_trim returned freed heap memory and
/proc/self/clear_refs reset the peak: everything the step touches (activations, gradients,
autograd and oneDNN buffers), to a page.
"""

from __future__ import annotations

import copy
import ctypes
import functools
import json
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import torch.nn.functional as F  # noqa: N812

from pcpnet_ros.model.benchmark import time_interleaved
from pcpnet_ros.model.config import PRESETS, PCPNetConfig
from pcpnet_ros.model.export import sample_input
from pcpnet_ros.model.fast_training import fast_training_module
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.precision import CPU_PRECISIONS
from pcpnet_ros.range_image import SensorGeometry

__all__ = ["StepResult", "peak_step_memory", "train_step", "train_timings"]

PRECISIONS = CPU_PRECISIONS
"""fp32, or the forward under CPU bf16 autocast (the loss and the optimizer stay fp32): the
precisions a CPU runs (fp16 needs CUDA)."""


def train_step(
    model: PCPNet, optimizer: torch.optim.Optimizer, past_range: torch.Tensor, precision: str
) -> float:
    """One forward, L1 + BCE loss against the last input scan, backward and optimizer step."""
    optimizer.zero_grad(set_to_none=True)
    with torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16"):
        predicted, mask_logits = model(past_range)
    target = past_range[:, 0]
    valid = target > 0
    loss = F.l1_loss(predicted.float() * valid, target * valid) + (
        F.binary_cross_entropy_with_logits(mask_logits.float(), valid.float())
    )
    loss.backward()  # type: ignore[no-untyped-call]
    optimizer.step()
    return float(loss.detach())


def _status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def peak_step_memory(call: Callable[[], object]) -> int | None:
    """Bytes by which the resident set peaks above its size before `call`, after glibc gave its
    freed memory back (None: no /proc or glibc)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        Path("/proc/self/clear_refs").write_text("5")  # resets the peak RSS to the current RSS
        before = _status_kib("VmRSS")
        call()
        return 1024 * max(_status_kib("VmHWM") - before, 0)
    except (OSError, AttributeError):
        return None


@dataclass(frozen=True)
class StepResult:
    """Median seconds per training step (and peak memory) of one variant at one batch size."""

    config: str
    variant: str
    precision: str
    batch: int
    seconds: float
    runs: int
    peak_bytes: int | None

    @property
    def samples_per_second(self) -> float:
        return self.batch / self.seconds


def _inputs(past_range: torch.Tensor, batch: int) -> torch.Tensor:
    return past_range.expand(batch, *past_range.shape[1:]).contiguous()


def _measure(
    config_name: str,
    config: PCPNetConfig,
    variants: Sequence[tuple[str, str]],
    batches: Sequence[int],
    past_range: torch.Tensor,
    repeats: int,
) -> list[StepResult]:
    """Interleaved step timings of the (variant, precision) pairs, "eager" or "fast"."""
    torch.manual_seed(0)
    reference = PCPNet(config).train()
    results = []
    for batch in batches:
        inputs = _inputs(past_range, batch)
        calls: dict[str, tuple[Callable[[], object], int]] = {}
        for variant, precision in variants:
            module = copy.deepcopy(reference)
            model = fast_training_module(module) if variant == "fast" else module
            optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
            step = functools.partial(train_step, model, optimizer, inputs, precision)
            calls[f"{variant} {precision}"] = (step, repeats)
        timings = time_interleaved(calls, warmup=1)
        for (variant, precision), (label, (call, _)) in zip(variants, calls.items(), strict=True):
            timing = timings[label]
            results.append(
                StepResult(
                    config_name,
                    variant,
                    precision,
                    batch,
                    timing.median,
                    len(timing.seconds),
                    peak_step_memory(call),
                )
            )
    return results


def _child_results(
    config_name: str,
    config: PCPNetConfig,
    batches: Sequence[int],
    repeats: int,
    past_range: torch.Tensor,
) -> list[StepResult]:
    """Eager bf16 autocast steps in a child process; a crash is reported with runs = 0."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "past_range.pt"
        torch.save(past_range, path)
        command = [sys.executable, "-m", "pcpnet_ros.benchmarks.train", config_name]
        command += [json.dumps(config.to_dict()), ",".join(map(str, batches)), str(repeats)]
        command += [str(torch.get_num_threads()), str(path)]
        done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        return [
            StepResult(config_name, "eager", "bf16", b, float(done.returncode), 0, None)
            for b in batches
        ]
    return [StepResult(**row) for row in json.loads(done.stdout.splitlines()[-1])]


def _row(result: StepResult, best: float) -> str:
    name = f"{result.config:<8} {result.variant:<6} {result.precision:<5} {result.batch:>5}"
    if result.runs == 0:
        return f"{name}  crashed (exit status {result.seconds:.0f}; -11 is SIGSEGV)"
    speed_up = f"{result.samples_per_second / best:6.2f}x"
    memory = "     n/a"
    if result.peak_bytes is not None:
        memory = f"{result.peak_bytes / result.batch / 2**20:8.0f}"
    return (
        f"{name}  {result.seconds:8.3f}  {result.samples_per_second:9.3f}  {speed_up}  "
        f"{memory}  ({result.runs} runs)"
    )


def train_timings(
    configs: Sequence[str] = ("small", "default"),
    batches: Sequence[int] = (1, 2, 4),
    precisions: Sequence[str] = PRECISIONS,
    repeats: int = 3,
    threads: int = 2,
    past_range: torch.Tensor | None = None,
    geometry: SensorGeometry | None = None,
) -> list[str]:
    """Report lines: per config, batch and precision, eager and fast s/step, samples/s, speed-up
    over eager fp32 at its best batch size (always measured) and peak MB per sample.
    `past_range` [1, 1, P, H, W] defaults to a random sample_input of each config; `geometry`
    (default the presets' own) sizes the networks, and must be past_range's."""
    unknown = sorted(set(precisions) - set(PRECISIONS))
    if unknown:
        raise ValueError(f"unknown precisions {unknown}; known: {list(PRECISIONS)}")
    torch.set_num_threads(threads)
    lines = [
        f"training step (forward, backward, Adam), {threads} threads, torch {torch.__version__}; "
        "eager and fast interleaved, eager bf16 in a child process; memory: peak RSS growth "
        "during one step",
        f"{'config':<8} {'module':<6} {'prec':<5} {'batch':>5}  {'s/step':>8}  {'samples/s':>9}"
        f"  {'vs eager':>7}  {'MB/samp':>8}",
    ]
    for name in configs:
        config = PRESETS[name] if geometry is None else replace(PRESETS[name], geometry=geometry)
        inputs = sample_input(config) if past_range is None else past_range
        variants = [("eager", "fp32")] + [("fast", p) for p in precisions]
        results = _measure(name, config, variants, batches, inputs, repeats)
        if "bf16" in precisions:
            results += _child_results(name, config, batches, repeats, inputs)
        eager = [r for r in results if r.variant == "eager" and r.precision == "fp32"]
        best = max(r.samples_per_second for r in eager)
        results.sort(key=lambda r: (r.variant, PRECISIONS.index(r.precision), r.batch))
        lines += [_row(result, best) for result in results]
    lines.append("vs eager: samples/s over those of eager fp32 at its best batch size")
    return lines


def _child_main(arguments: Sequence[str]) -> None:
    """Eager bf16 timings of one config (the rows as JSON on the last stdout line)."""
    name, config, batches, repeats, threads, path = arguments
    torch.set_num_threads(int(threads))
    past_range = torch.load(path)
    sizes = [int(b) for b in batches.split(",")]
    network = PCPNetConfig.from_dict(json.loads(config))
    results = _measure(name, network, [("eager", "bf16")], sizes, past_range, int(repeats))
    print(json.dumps([r.__dict__ for r in results]))


if __name__ == "__main__":
    _child_main(sys.argv[1:])
