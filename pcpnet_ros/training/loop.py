"""The one training loop of train and train_semantic, driven by a Task (what is trained, how a
step, a validation and an export go, what a checkpoint holds beyond the loop's own entries).

The loop owns the processes (distributed.start: rank 0 builds the caches first, validates and
writes), the window order (DistributedSampler seeded by seed + epoch, through StepOrder), the
exponential learning-rate decay per epoch, the validation and checkpoint cadence, the CSV log
and its curves, the progress bar and exact resumption: a checkpoint holds the optimiser,
scheduler, position and every process's random states (python, numpy, torch) after a step, so
a run resumed from it repeats the uninterrupted one bit for bit (same threads and processes).
"""

from __future__ import annotations

import contextlib
import math
import random
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
import torch
from torch import nn
from torch.utils.data.distributed import DistributedSampler
from tqdm import tqdm

from pcpnet_ros.training.distributed import Processes, start
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.log import CsvLog
from pcpnet_ros.training.run_control import RunControl
from pcpnet_ros.training.state import (
    Position,
    random_state,
    read_training_checkpoint,
    restore_random_state,
    save_atomically,
)

__all__ = [
    "BEST_CHECKPOINT",
    "CHECKPOINT",
    "LOOP_COLUMNS",
    "Finished",
    "StepOrder",
    "Task",
    "TrainingSet",
    "deterministic",
    "run",
    "seed_everything",
]

CHECKPOINT = "last.ckpt"
"""The checkpoint's name in the output folder."""

BEST_CHECKPOINT = "best.ckpt"
"""The checkpoint of the step whose validation headline was lowest, in the output folder: to
export or fine-tune from (resume from last.ckpt)."""

LOOP_COLUMNS = ("step", "epoch", "samples", "lr", "seconds")
"""The CSV columns the loop fills; a task adds its losses and validation scores."""

ScoresT = TypeVar("ScoresT")
ExportT = TypeVar("ExportT")
ExportT_co = TypeVar("ExportT_co", covariant=True)


class TrainingSet(Protocol):
    """The samples a run trains on (windows, scans), numbered over its sources."""

    @property
    def sources(self) -> Sequence[object]: ...

    def __len__(self) -> int: ...


class Task(Protocol[ScoresT, ExportT_co]):
    """What one kind of training brings to the loop. Called in this order: load, build, then
    restore on resume; step each step, validate on the main process at the cadence, state at
    each checkpoint, plot after a validation, export at the end."""

    tool: str
    """The command's name: log lines, progress bar, resume refusals."""
    key: str
    """Checkpoint entry of the run's config, position and random states."""
    unit: str
    """What a sample is called (windows, scans)."""
    log_name: str
    curves_name: str

    @property
    def config(self) -> RunControl: ...

    @property
    def per_step(self) -> int:
        """Samples per process and optimiser step."""
        ...

    @property
    def summary(self) -> str:
        """What is trained, for the start line ("" or ending in ", ")."""
        ...

    @property
    def stored_config(self) -> dict[str, Any]:
        """The config as the checkpoint stores it."""
        ...

    @property
    def columns(self) -> Sequence[str]:
        """The CSV log's columns (LOOP_COLUMNS among them)."""
        ...

    @property
    def validating(self) -> bool:
        """Whether this process validates (the main one, given validation sources)."""
        ...

    def load(self, processes: Processes) -> TrainingSet:
        """The training set (caches built; the main process first) and, on the main process,
        the validation."""
        ...

    def build(self, processes: Processes) -> tuple[nn.Module, torch.optim.Optimizer]:
        """The network (the loop seeded torch first) as the module a step runs (data-parallel
        across processes) and its optimiser."""
        ...

    def step(
        self, net: nn.Module, optimizer: torch.optim.Optimizer, indices: list[int], epoch: int
    ) -> torch.Tensor:
        """One optimiser step on samples `indices`: this process's loss values, total first."""
        ...

    def validate(self) -> ScoresT:
        """The network's validation scores (main process only)."""
        ...

    def headline(self, scores: ScoresT) -> float | None:
        """The one figure of a validation that picks the best checkpoint: lower is better
        (None: undefined, never best)."""
        ...

    def cells(self, losses: torch.Tensor | None, scores: ScoresT | None) -> dict[str, Any]:
        """The CSV cells of a step's losses (mean over processes) and validation scores."""
        ...

    def state(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """The task's checkpoint entries: at the top (weights, layout) and under `key`."""
        ...

    def restore(self, content: dict[str, Any]) -> None:
        """Load a checkpoint's weights and task states; TrainingError if they cannot continue
        this run."""
        ...

    def plot(self, log: Path, out: Path) -> None:
        """Draw the CSV `log` as curves into `out` (PNG)."""
        ...

    def export(self, out: Path) -> ExportT_co:
        """Write the trained network's files into the output folder `out`."""
        ...


@dataclass(frozen=True)
class Finished(Generic[ScoresT, ExportT]):
    """Where a run ended and what it wrote; `scores` are the last validation's, `exported` the
    export's (None without one, and on processes other than the main one)."""

    checkpoint: Path
    log: Path
    curves: Path
    position: Position
    scores: ScoresT | None
    exported: ExportT | None


class StepOrder:
    """Which dataset indices optimiser step `step` takes: the sampler's order of the step's epoch
    (drawn once per epoch), `per_step` indices at a time. Depends only on the step, so a resumed
    run takes the same windows as an uninterrupted one."""

    def __init__(self, sampler: DistributedSampler[int], steps_per_epoch: int, per_step: int):
        self.sampler, self.steps_per_epoch, self.per_step = sampler, steps_per_epoch, per_step
        self._epoch = -1
        self._order: list[int] = []

    def __call__(self, step: int) -> tuple[int, int, list[int]]:
        """(epoch, step within the epoch, the indices) of `step`."""
        epoch, index = divmod(step, self.steps_per_epoch)
        if epoch != self._epoch:
            self.sampler.set_epoch(epoch)
            self._order, self._epoch = list(self.sampler), epoch
        return epoch, index, self._order[index * self.per_step : (index + 1) * self.per_step]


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


@contextlib.contextmanager
def _threads(count: int | None) -> Iterator[None]:
    """`count` torch threads inside (the current count if None), the caller's after."""
    before = torch.get_num_threads()
    torch.set_num_threads(count or before)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def seed_everything(seed: int, rank: int) -> None:
    """Seed python, numpy and torch for process `rank` of a run seeded `seed`."""
    random.seed(seed + rank)
    np.random.seed(seed + rank)  # noqa: NPY002 (the legacy global state, for third-party code)
    torch.manual_seed(seed + 1 + rank)


def _silent(_: str) -> None:
    """The log of processes other than the main one."""


def run(
    task: Task[ScoresT, ExportT], log: Callable[[str], None] = print
) -> Finished[ScoresT, ExportT]:
    """Run `task` (continuing config.resume) in every process of a torchrun or initialised
    process group, rank 0 writing. Raises TrainingError (or a source's error) on a bad input."""
    config = task.config
    processes = start(config.device)
    with _threads(config.threads), deterministic():
        return _run(task, processes, log if processes.main else _silent)


def _run(
    task: Task[ScoresT, ExportT], processes: Processes, log: Callable[[str], None]
) -> Finished[ScoresT, ExportT]:
    config = task.config
    out, log_file, curves = config.out, config.out / task.log_name, config.out / task.curves_name
    if not processes.main:
        processes.barrier()  # rank 0 builds the caches (and scores baselines) first
    samples = task.load(processes)
    if processes.main:
        processes.barrier()
    sampler: DistributedSampler[int] = DistributedSampler(
        samples,  # type: ignore[arg-type]  # a sampler needs only the length
        processes.world,
        processes.rank,
        shuffle=True,
        seed=config.seed,
        drop_last=True,
    )
    per_step = task.per_step
    steps_per_epoch = len(sampler) // per_step
    if steps_per_epoch == 0:
        raise TrainingError(
            f"{len(samples)} training {task.unit} are fewer than one step's batch ({per_step} x "
            f"{processes.world} processes)"
        )
    total = config.epochs * steps_per_epoch
    total = total if config.max_steps is None else min(total, config.max_steps)

    torch.manual_seed(config.seed)
    net, optimizer = task.build(processes)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, config.gamma)
    position, best = Position(), math.inf  # best: the lowest validation headline so far
    if config.resume is not None:
        position, best = _resume(task, config.resume, processes, optimizer, scheduler)
    else:
        seed_everything(config.seed, processes.rank)
    log(
        f"[{task.tool}] {len(samples)} {task.unit} from {len(samples.sources)} source(s), "
        f"{steps_per_epoch} steps of {per_step * processes.world} {task.unit} per epoch, steps "
        f"{position.step} -> {total}, {task.summary}{processes.world} process(es) on "
        f"{processes.device}"
    )
    kept = position.step if config.resume else None
    csv_log = CsvLog(log_file, task.columns, kept) if processes.main else None
    scores = None
    if csv_log is not None and task.validating and position.step == 0:
        scores = task.validate()
        csv_log.append({"step": 0, "epoch": 0, "samples": 0, **task.cells(None, scores)})
    processes.barrier()
    started = time.perf_counter() - position.seconds
    step_order = StepOrder(sampler, steps_per_epoch, per_step)
    bar = tqdm(
        total=total,
        initial=position.step,
        unit="step",
        desc=task.tool,
        disable=None if processes.main else True,
    )
    while position.step < total:
        epoch, index, chosen = step_order(position.step)
        lr = optimizer.param_groups[0]["lr"]
        losses = processes.mean(task.step(net, optimizer, chosen, epoch))
        epoch_end = index == steps_per_epoch - 1
        if epoch_end:
            scheduler.step()
        position = Position(
            position.step + 1,
            position.samples + per_step * processes.world,
            time.perf_counter() - started,
        )
        step, last = position.step, position.step == total
        validating = task.validating and (
            last or (step % config.val_every == 0 if config.val_every else epoch_end)
        )
        scores = task.validate() if validating else None
        processes.barrier()
        row = {
            "step": step,
            "epoch": epoch,
            "samples": position.samples,
            "lr": lr,
            "seconds": position.seconds,
            **task.cells(losses, scores),
        }
        if csv_log is not None:
            csv_log.append(row)
        headline = None if scores is None else task.headline(scores)
        improved = False
        if headline is not None and headline < best:
            best, improved = headline, True
        periodic = last or step % config.checkpoint_every == 0
        names = [CHECKPOINT] * periodic + [BEST_CHECKPOINT] * improved
        if names:
            states = processes.gather(random_state())
            if processes.main:
                epochs_done = step // steps_per_epoch
                for name in names:
                    _checkpoint(
                        task, optimizer, scheduler, position, epochs_done, states, best, name
                    )
        if processes.main and scores is not None:
            task.plot(log_file, curves)
        bar.set_postfix(loss=f"{float(losses[0]):.4f}", lr=f"{lr:.2e}")
        bar.update()
    bar.close()
    exported = None
    if processes.main:
        if not curves.is_file():
            task.plot(log_file, curves)
        if config.export:
            exported = task.export(out)
    processes.barrier()
    return Finished(out / CHECKPOINT, log_file, curves, position, scores, exported)


def _checkpoint(
    task: Task[Any, Any],
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    position: Position,
    epoch: int,
    random_states: list[dict[str, Any]],
    best: float,
    name: str = CHECKPOINT,
) -> None:
    """The run's checkpoint `name`, atomically: Lightning's epoch, global_step,
    optimizer_states and lr_schedulers, the task's entries, and under task.key what resuming
    needs (the best headline so far among it)."""
    entries, run_entries = task.state()
    content = {
        "epoch": epoch,
        "global_step": position.step,
        **entries,
        "optimizer_states": [optimizer.state_dict()],
        "lr_schedulers": [scheduler.state_dict()],
        task.key: {
            "config": task.stored_config,
            "position": asdict(position),
            "best": best,
            **run_entries,
            "random_states": random_states,
        },
    }
    save_atomically(content, task.config.out / name)


def _resume(
    task: Task[Any, Any],
    path: Path,
    processes: Processes,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
) -> tuple[Position, float]:
    """Load checkpoint `path` into the run; its position and best validation headline;
    TrainingError if it cannot continue it exactly."""
    content = read_training_checkpoint(path, task.key, task.tool)
    stored, config = content[task.key], task.config
    mine = task.stored_config
    # a field added after the checkpoint was written stands at its default there
    defaults = {f.name: f.default for f in fields(config) if f.default is not MISSING}
    different = [
        name
        for name in config.exact_fields()
        if stored["config"].get(name, defaults.get(name)) != mine[name]
    ]
    if different:
        raise TrainingError(
            f"--resume {path}: it was trained with other {', '.join(different)}; "
            "resume with the options it was started with"
        )
    states = stored["random_states"]
    if len(states) != processes.world:
        raise TrainingError(
            f"--resume {path}: it was trained by {len(states)} process(es), not "
            f"{processes.world}: resume with as many"
        )
    task.restore(content)
    optimizer.load_state_dict(content["optimizer_states"][0])
    scheduler.load_state_dict(content["lr_schedulers"][0])
    restore_random_state(states[processes.rank])
    return Position(**stored["position"]), float(stored.get("best", math.inf))
