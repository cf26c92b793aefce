"""The training loop: Adam with exponential decay per epoch, gradient accumulation, seeded
augmentation, periodic validation, checkpoints and the CSV log, then the TorchScript export.

Determinism: the window order of an epoch is DistributedSampler's (seeded by seed + epoch), a
window's augmentation and Chamfer sampling depend only on (seed, epoch, window index), and the
random states, optimiser, scheduler and scaler are checkpointed after a step, so a run resumed
from a checkpoint repeats the uninterrupted one bit for bit (same threads and processes).
"""

from __future__ import annotations

import contextlib
import random
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data.distributed import DistributedSampler
from tqdm import tqdm

from pcpnet_ros.model.checkpoint import read_checkpoint
from pcpnet_ros.model.export import export_model
from pcpnet_ros.model.fast_training import fast_training_module
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.precision import DTYPES
from pcpnet_ros.training.config import TrainingConfig
from pcpnet_ros.training.data import StepOrder, WindowSet, cached_source, load_batch
from pcpnet_ros.training.distributed import Processes, data_parallel, start
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.log import TrainingLog, plot_curves
from pcpnet_ros.training.loss import SemanticTerm, load_semantic_term, training_loss
from pcpnet_ros.training.state import (
    Position,
    random_state,
    read_training_checkpoint,
    restore_random_state,
    write_checkpoint,
)
from pcpnet_ros.training.validation import Scores, Validation

__all__ = ["CHECKPOINT", "CURVES", "LOG", "MODEL_FILE", "TrainingResult", "train"]

CHECKPOINT, MODEL_FILE, LOG, CURVES = "last.ckpt", "model.pt", "training.csv", "curves.png"
"""File names in the output folder."""

@dataclass(frozen=True)
class TrainingResult:
    """What a run wrote and where it ended; `scores` are the last validation's, if any."""

    checkpoint: Path
    model_file: Path | None
    log: Path
    curves: Path
    position: Position
    scores: Scores | None
    baselines: dict[str, Scores]


@contextlib.contextmanager
def deterministic() -> Iterator[None]:
    """torch.use_deterministic_algorithms (warning only) inside, the caller's setting after."""
    enabled = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(enabled, warn_only=warn_only)


def _step(
    net: nn.Module,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    batches: list[tuple[torch.Tensor, list[int]]],
    config: TrainingConfig,
    device: torch.device,
    semantic: SemanticTerm | None,
) -> torch.Tensor:
    """One optimiser step over accumulated micro-batches; (L, L_R, L_M, L_C, L_S) averaged over
    them (L_C, L_S NaN when not computed)."""
    model = config.model
    past = model.past_steps
    optimizer.zero_grad(set_to_none=True)
    totals = torch.zeros(5)
    dtype = DTYPES[config.precision]
    for number, (batch, seeds) in enumerate(batches):
        images = batch.to(device)
        accumulating = number < len(batches) - 1 and isinstance(net, DistributedDataParallel)
        with net.no_sync() if accumulating else contextlib.nullcontext():  # type: ignore[operator]
            with torch.autocast(device.type, dtype, enabled=dtype != torch.float32):
                ranges, logits = net(images[:, None, :past])
            terms = training_loss(
                ranges,
                logits,
                images[:, past:],
                config.chamfer_weight,
                model.geometry,
                model.mask_threshold,
                config.chamfer_points,
                seeds,
                semantic,
            )
            scaler.scale(terms.total / len(batches)).backward()  # type: ignore[no-untyped-call]
        missing = torch.tensor(float("nan"))
        chamfer = missing if terms.chamfer is None else terms.chamfer
        l_s = missing if terms.semantic is None else terms.semantic
        values = torch.stack([terms.total, terms.range, terms.mask, chamfer, l_s]).detach().cpu()
        totals += values / len(batches)
    scaler.step(optimizer)
    scaler.update()
    return totals


def seed_everything(seed: int, rank: int) -> None:
    """Seed python, numpy and torch for process `rank` of a run seeded `seed`."""
    random.seed(seed + rank)
    np.random.seed(seed + rank)  # noqa: NPY002 (the legacy global state, for third-party code)
    torch.manual_seed(seed + 1 + rank)


def train(config: TrainingConfig, log: Callable[[str], None] = print) -> TrainingResult:
    """Run `config` (continuing config.resume); in every process of a torchrun or initialised
    process group, rank 0 writing. Raises TrainingError (or a source's error) on a bad input."""
    if config.init is not None:
        config = replace(config, model=read_checkpoint(config.init).config)
    processes = start(config.device)
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads or threads)
    try:
        with deterministic():
            return _train(config, processes, log if processes.main else lambda _: None)
    finally:
        torch.set_num_threads(threads)


def _train(
    config: TrainingConfig, processes: Processes, log: Callable[[str], None]
) -> TrainingResult:
    model_config, out = config.model, config.out
    geometry, past, future = (
        model_config.geometry,
        model_config.past_steps,
        model_config.future_steps,
    )
    semantic = None
    stored_config = config.to_dict()
    if config.semantic_model is not None and config.semantic_weight is not None:
        semantic = load_semantic_term(
            config.semantic_model, config.semantic_weight, geometry, processes.device
        )
        stored_config["semantic_model_sha256"] = semantic.sha256
    if not processes.main:
        processes.barrier()  # rank 0 builds the caches and scores the baselines first
    sources = [cached_source(spec, geometry, past, future, config.cache) for spec in config.train]
    validation = None
    if config.val and processes.main:
        val_sources = [cached_source(s, geometry, past, future, config.cache) for s in config.val]
        validation = Validation(val_sources, config.val_windows, model_config, config.batch_size)
    if processes.main:
        processes.barrier()
    windows = WindowSet(sources)
    sampler: DistributedSampler[int] = DistributedSampler(
        windows, processes.world, processes.rank, shuffle=True, seed=config.seed, drop_last=True
    )
    micro, per_step = config.batch_size, config.batch_size * config.accumulate
    steps_per_epoch = len(sampler) // per_step
    if steps_per_epoch == 0:
        raise TrainingError(
            f"{len(windows)} training windows are fewer than one step's batch ({per_step} x "
            f"{processes.world} processes)"
        )
    total = config.epochs * steps_per_epoch
    total = total if config.max_steps is None else min(total, config.max_steps)

    torch.manual_seed(config.seed)
    model = PCPNet(model_config)
    if config.init is not None:
        model.load_state_dict(read_checkpoint(config.init, model_config).state_dict)
    model.to(processes.device)
    # the fast forward shares model's modules, so the synchronised batch norms reach both
    fast = fast_training_module(model) if processes.device.type == "cpu" else model
    net = data_parallel(fast, processes)  # new batch norms: before the optimiser takes them
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, config.gamma)
    scaler = torch.amp.GradScaler(processes.device.type, enabled=config.precision == "fp16")
    position = Position()
    if config.resume is not None:
        position = _resume(config, processes, model, optimizer, scheduler, scaler, semantic)
    else:
        seed_everything(config.seed, processes.rank)
    log(
        f"[train] {len(windows)} windows from {len(sources)} source(s), {steps_per_epoch} steps "
        f"of {per_step * processes.world} windows per epoch, steps {position.step} -> {total}, "
        f"{processes.world} process(es) on {processes.device}"
    )
    kept = position.step if config.resume else None
    training_log = TrainingLog(out / LOG, future, kept) if processes.main else None
    scores = None
    if validation is not None and training_log is not None and position.step == 0:
        scores = validation(model, processes.device, DTYPES[config.precision])
        training_log.write({"step": 0, "epoch": 0, "samples": 0}, scores)
    processes.barrier()
    started = time.perf_counter() - position.seconds
    step_order = StepOrder(sampler, steps_per_epoch, per_step)
    bar = tqdm(
        total=total,
        initial=position.step,
        unit="step",
        desc="train",
        disable=None if processes.main else True,
    )
    while position.step < total:
        epoch, index, chosen = step_order(position.step)
        batches = [
            load_batch(
                windows, chosen[first : first + micro], config.seed, epoch, config.flip, config.roll
            )
            for first in range(0, per_step, micro)
        ]
        lr = optimizer.param_groups[0]["lr"]
        losses = processes.mean(
            _step(net, optimizer, scaler, batches, config, processes.device, semantic)
        )
        epoch_end = index == steps_per_epoch - 1
        if epoch_end:
            scheduler.step()
        position = Position(
            position.step + 1,
            position.samples + per_step * processes.world,
            time.perf_counter() - started,
        )
        step, last = position.step, position.step == total
        validating = validation is not None and (
            last or (step % config.val_every == 0 if config.val_every else epoch_end)
        )
        scores = (
            validation(model, processes.device, DTYPES[config.precision])
            if (validation is not None and validating)
            else None
        )
        processes.barrier()
        loss, l_r, l_m, l_c, l_s = (float(value) for value in losses)
        row = {
            "step": step,
            "epoch": epoch,
            "samples": position.samples,
            "loss": loss,
            "range_loss": l_r,
            "mask_loss": l_m,
            "chamfer_loss": None if np.isnan(l_c) else l_c,
            "semantic_loss": None if np.isnan(l_s) else l_s,
            "lr": lr,
            "seconds": position.seconds,
        }
        if training_log is not None:
            training_log.write(row, scores)
        if last or step % config.checkpoint_every == 0:
            states = processes.gather(random_state())
            if processes.main:
                write_checkpoint(
                    out / CHECKPOINT,
                    stored_config,
                    model,
                    optimizer,
                    scheduler,
                    scaler,
                    position,
                    step // steps_per_epoch,
                    states,
                )
        if processes.main and scores is not None:
            plot_curves(out / LOG, out / CURVES, validation.baselines if validation else {})
        bar.set_postfix(loss=f"{loss:.4f}", lr=f"{lr:.2e}")
        bar.update()
    bar.close()
    model_file = None
    if processes.main:
        if not (out / CURVES).is_file():
            plot_curves(out / LOG, out / CURVES, validation.baselines if validation else {})
        if config.export:
            model_file = _export(model, out / CHECKPOINT, out / MODEL_FILE)
    processes.barrier()
    baselines = validation.baselines if validation else {}
    return TrainingResult(
        out / CHECKPOINT, model_file, out / LOG, out / CURVES, position, scores, baselines
    )


def _resume(
    config: TrainingConfig,
    processes: Processes,
    model: PCPNet,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    scaler: torch.amp.GradScaler,
    semantic: SemanticTerm | None,
) -> Position:
    """Load a checkpoint's weights and states into the run; TrainingError if it differs (the
    semantic network compared by the sha256 of its file)."""
    assert config.resume is not None
    content = read_training_checkpoint(config.resume)
    stored = content["pcpnet_ros_training"]
    different = config.mismatches(stored["config"])
    if different:
        raise TrainingError(
            f"--resume {config.resume}: it was trained with other {', '.join(different)}; "
            "resume with the options it was started with"
        )
    digest = None if semantic is None else semantic.sha256
    if stored["config"].get("semantic_model_sha256") != digest:
        raise TrainingError(
            f"--resume {config.resume}: it was trained with another --semantic-model file; "
            "resume with the one it was started with"
        )
    states = stored["random_states"]
    if len(states) != processes.world:
        raise TrainingError(
            f"--resume {config.resume}: it was trained by {len(states)} process(es), not "
            f"{processes.world}: resume with as many"
        )
    model.load_state_dict(content["state_dict"])
    optimizer.load_state_dict(content["optimizer_states"][0])
    scheduler.load_state_dict(content["lr_schedulers"][0])
    scaler.load_state_dict(stored["scaler"])
    restore_random_state(states[processes.rank])
    return Position(**stored["position"])


def _export(model: PCPNet, checkpoint: Path, out: Path) -> Path:
    """The TorchScript model file of the trained weights, with the checkpoint's provenance."""
    eval_model = PCPNet(model.config)
    eval_model.load_state_dict({key: value.cpu() for key, value in model.state_dict().items()})
    provenance = read_checkpoint(checkpoint, model.config).provenance()
    return export_model(eval_model.eval(), provenance, out, log=lambda _: None).path
