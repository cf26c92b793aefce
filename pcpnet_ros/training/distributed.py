"""Data-parallel training: one process per device under torchrun (or any initialised process
group), DistributedDataParallel, batch norm synchronised across processes, rank 0 in charge.

torch's SyncBatchNorm runs on GPUs only, so on the CPU (gloo) `GlooSyncBatchNorm` takes its
place: the batch statistics are summed across processes by differentiable all-reduces, so every
process normalises with the statistics of the whole global batch, as one process would.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.modules.batchnorm import _BatchNorm
from torch.nn.parallel import DistributedDataParallel

__all__ = ["GlooSyncBatchNorm", "Processes", "convert_batch_norm", "data_parallel", "start"]

TIMEOUT = datetime.timedelta(hours=2)
"""How long processes wait for each other (rank 0 builds caches and validates alone)."""


@dataclass(frozen=True)
class Processes:
    """This process's place among `world` training processes, and its device."""

    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        """True for the process that writes checkpoints, logs and the model file."""
        return self.rank == 0

    def barrier(self) -> None:
        """Wait for every process (a no-op alone)."""
        if self.world > 1:
            dist.barrier()

    def mean(self, values: torch.Tensor) -> torch.Tensor:
        """Mean of `values` over the processes (no gradient)."""
        if self.world == 1:
            return values
        total = values.detach().to(self.device, copy=True)  # NCCL reduces CUDA tensors only
        dist.all_reduce(total)
        return total.to(values.device) / self.world

    def gather(self, value: Any) -> list[Any]:
        """Every process's `value`, in rank order."""
        if self.world == 1:
            return [value]
        values: list[Any] = [None] * self.world
        dist.all_gather_object(values, value)
        return values


def start(device: str) -> Processes:
    """This process's Processes: the initialised process group's, else torchrun's (WORLD_SIZE >
    1 in the environment: NCCL on CUDA, gloo on the CPU), else one process on `device`."""
    cuda = device.startswith("cuda")
    if not dist.is_initialized() and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        dist.init_process_group("nccl" if cuda else "gloo", timeout=TIMEOUT)
    if not dist.is_initialized():
        return Processes(0, 1, torch.device(device))
    if cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        return Processes(dist.get_rank(), dist.get_world_size(), torch.device("cuda"))
    return Processes(dist.get_rank(), dist.get_world_size(), torch.device(device))


class _AllReduce(torch.autograd.Function):
    """Sum over processes whose gradient is the sum of the processes' gradients."""

    @staticmethod
    def forward(ctx: Any, tensor: torch.Tensor) -> torch.Tensor:  # noqa: ARG004 (autograd API)
        total = tensor.clone()
        dist.all_reduce(total)
        return total

    @staticmethod
    def backward(ctx: Any, gradient: torch.Tensor) -> torch.Tensor:  # noqa: ARG004 (autograd API)
        total = gradient.clone()
        dist.all_reduce(total)
        return total


def _all_reduce(tensor: torch.Tensor) -> torch.Tensor:
    total: torch.Tensor = _AllReduce.apply(tensor)  # type: ignore[no-untyped-call]
    return total


class GlooSyncBatchNorm(_BatchNorm):
    """Batch norm whose training statistics are those of the batches of all processes."""

    def _check_input_dim(self, input: torch.Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2-D input, got {input.dim()}-D")

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        """Normalise with the global batch's mean and variance while training."""
        if not self.training:
            return super().forward(input)
        assert self.running_mean is not None and self.running_var is not None
        assert self.num_batches_tracked is not None
        axes = [0, *range(2, input.dim())]
        shape = [1, -1] + [1] * (input.dim() - 2)
        count = torch.tensor([input.numel() / input.shape[1]], dtype=input.dtype)
        local = torch.cat([input.sum(axes), count.to(input.device)])
        sums = _all_reduce(local)
        total = sums[-1]
        mean = sums[:-1] / total
        centred = input - mean.view(shape)
        squares = centred.square().sum(axes)
        variance = _all_reduce(squares) / total
        with torch.no_grad():
            self.num_batches_tracked.add_(1)
            momentum = (
                1.0 / float(self.num_batches_tracked) if self.momentum is None else self.momentum
            )
            self.running_mean.lerp_(mean.detach(), momentum)
            self.running_var.lerp_(variance.detach() * total / (total - 1), momentum)
        output = centred * torch.rsqrt(variance + self.eps).view(shape)
        if self.affine:
            output = output * self.weight.view(shape) + self.bias.view(shape)
        return output


def convert_batch_norm(module: nn.Module, cuda: bool) -> nn.Module:
    """`module` with every batch norm synchronised across processes (same state_dict keys)."""
    if cuda:
        synced: nn.Module = nn.SyncBatchNorm.convert_sync_batchnorm(module)  # type: ignore[no-untyped-call]
        return synced
    if isinstance(module, _BatchNorm):
        synced = GlooSyncBatchNorm(
            module.num_features,
            module.eps,
            module.momentum,
            module.affine,
            module.track_running_stats,
        )
        synced.load_state_dict(module.state_dict())
        return synced.to(module.weight.device if module.affine else "cpu")
    for name, child in module.named_children():
        module.add_module(name, convert_batch_norm(child, cuda))
    return module


def data_parallel(model: nn.Module, processes: Processes) -> nn.Module:
    """`model` as DistributedDataParallel with synchronised batch norm, or as it is alone; the
    batch norms are new modules, so create the optimiser after this."""
    if processes.world == 1:
        return model
    cuda = processes.device.type == "cuda"
    synced = convert_batch_norm(model, cuda)
    device_ids = [torch.cuda.current_device()] if cuda else None
    return DistributedDataParallel(synced, device_ids=device_ids)
