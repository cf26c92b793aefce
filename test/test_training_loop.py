"""The shared training loop (training/loop.py) driven by a stub Task: a two-weight linear fit of
six samples, no network, no data files. It checks what the loop promises every task: the step
count and order (each epoch every sample once, a new order each epoch), the learning-rate decay
per epoch, the validation and checkpoint cadence, best.ckpt at the lowest headline, the log,
the export at the end, and exact resumption (random states included) with its refusals."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar

import pytest
import torch
from torch import nn

from pcpnet_ros.training.distributed import Processes
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.loop import BEST_CHECKPOINT, CHECKPOINT, LOOP_COLUMNS, run
from pcpnet_ros.training.options import option
from pcpnet_ros.training.run_control import RunControl

SAMPLES = 6
"""Six samples, two a step: three steps an epoch."""


@dataclass(frozen=True, kw_only=True)
class StubConfig(RunControl):
    """The run control and one option of the stub's own, which a resumed run must share."""

    epochs: int = 2
    lr: float = 0.1
    noise: float = field(default=0.01, metadata=option(exact=True))


@dataclass
class Samples:
    """The stub's training set: `count` samples of one source."""

    count: int
    sources: tuple[str, ...] = ("stub",)

    def __len__(self) -> int:
        return self.count


class StubTask:
    """Fits y = 2 x - 1 with noise drawn from torch's global generator (so resuming must
    restore the random states to repeat a run); records what the loop asks of it."""

    tool, key, unit, log_name, curves_name = "stub", "stub_training", "samples", "s.csv", "s.png"
    summary = ""
    per_step = 2
    columns: ClassVar[tuple[str, ...]] = (*LOOP_COLUMNS, "loss", "val")

    def __init__(self, config: StubConfig, samples: int = SAMPLES) -> None:
        self.config = config
        self.samples = samples
        self.stored_config = config.to_dict()
        self.steps: list[tuple[int, list[int]]] = []
        self.validations = 0
        self.exports: list[Path] = []
        self.restored: dict[str, Any] | None = None

    @property
    def validating(self) -> bool:
        return bool(self.config.val)

    def load(self, processes: Processes) -> Samples:  # noqa: ARG002 (the Task's signature)
        return Samples(self.samples)

    def build(self, processes: Processes) -> tuple[nn.Module, torch.optim.Optimizer]:  # noqa: ARG002
        self.model = nn.Linear(1, 1)
        return self.model, torch.optim.SGD(self.model.parameters(), lr=self.config.lr)

    def step(
        self, net: nn.Module, optimizer: torch.optim.Optimizer, indices: list[int], epoch: int
    ) -> torch.Tensor:
        self.steps.append((epoch, list(indices)))
        x = torch.tensor(indices, dtype=torch.float32)[:, None]
        y = 2 * x - 1 + self.config.noise * torch.randn(len(indices), 1)
        optimizer.zero_grad()
        loss = (net(x) - y).square().mean()
        loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()
        return loss.detach()[None]

    def validate(self) -> float:
        self.validations += 1
        with torch.no_grad():
            return float(self.model.weight - 2) ** 2 + float(self.model.bias + 1) ** 2

    def headline(self, scores: float) -> float | None:
        return scores

    def cells(self, losses: torch.Tensor | None, scores: float | None) -> dict[str, Any]:
        return {"loss": None if losses is None else float(losses[0]), "val": scores}

    def state(self) -> tuple[dict[str, Any], dict[str, Any]]:
        weights = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        return {"weights": weights}, {"stub_steps": len(self.steps)}

    def restore(self, content: dict[str, Any]) -> None:
        self.restored = content
        self.model.load_state_dict(content["weights"])

    def plot(self, log: Path, out: Path) -> None:  # noqa: ARG002 (the Task's signature)
        out.write_bytes(b"")

    def export(self, out: Path) -> Path:
        self.exports.append(out)
        return out / "stub.pt"


def quiet(_: str) -> None:
    """A log that drops every line."""


def rows(folder: Path) -> list[dict[str, str]]:
    with (folder / "s.csv").open(newline="") as stream:
        return list(csv.DictReader(stream))


def test_steps_epochs_decay_validation_and_checkpoints(tmp_path: Path) -> None:
    config = StubConfig(
        train=("a",), val=("b",), out=tmp_path, gamma=0.5, checkpoint_every=4, val_every=2
    )
    task = StubTask(config)
    end = run(task, quiet)
    assert end.position.step == 6 and end.position.samples == 12
    epochs = [epoch for epoch, _ in task.steps]
    assert epochs == [0, 0, 0, 1, 1, 1]
    for epoch in (0, 1):  # every sample once an epoch, in a new order each epoch
        taken = [i for e, chosen in task.steps if e == epoch for i in chosen]
        assert sorted(taken) == list(range(SAMPLES))
    assert [i for _, c in task.steps[:3] for i in c] != [i for _, c in task.steps[3:] for i in c]
    log = rows(tmp_path)
    assert [int(row["step"]) for row in log] == list(range(7))
    assert [float(row["lr"]) for row in log[1:]] == [0.1] * 3 + [0.05] * 3  # decay per epoch
    validated = [int(row["step"]) for row in log if row["val"]]
    assert validated == [0, 2, 4, 6]  # the start, then every 2 steps and the last
    assert task.validations == len(validated)
    last = torch.load(tmp_path / CHECKPOINT, weights_only=True)
    assert (last["global_step"], last["epoch"]) == (6, 2)
    assert last["stub_training"]["stub_steps"] == 6
    assert last["stub_training"]["config"]["noise"] == 0.01
    best_step = min(log[1:], key=lambda row: float(row["val"]) if row["val"] else 1e9)["step"]
    best = torch.load(tmp_path / BEST_CHECKPOINT, weights_only=True)
    assert best["global_step"] == int(best_step)
    assert task.exports == [tmp_path] and end.exported == tmp_path / "stub.pt"


def test_checkpoint_cadence(tmp_path: Path) -> None:
    """last.ckpt at the end (max_steps) and every checkpoint_every steps: a run stopped in its
    seventh step leaves step 4's; it validated at each epoch's end (no val_every)."""
    config = StubConfig(train=("a",), out=tmp_path, checkpoint_every=4, max_steps=3)
    run(StubTask(config), quiet)
    assert torch.load(tmp_path / CHECKPOINT, weights_only=True)["global_step"] == 3
    assert not (tmp_path / BEST_CHECKPOINT).exists()  # no validation: no best
    longer = replace(config, out=tmp_path / "longer", max_steps=5)
    run(StubTask(longer), quiet)
    assert torch.load(longer.out / CHECKPOINT, weights_only=True)["global_step"] == 5
    again = replace(longer, out=tmp_path / "again", val=("b",), max_steps=None, epochs=3)
    task = StubTask(again)

    class StopError(Exception):
        pass

    step = task.step

    def stopping(*args: Any) -> torch.Tensor:
        if len(task.steps) == 6:
            raise StopError
        return step(*args)

    task.step = stopping  # type: ignore[method-assign]
    with pytest.raises(StopError):
        run(task, quiet)
    assert torch.load(again.out / CHECKPOINT, weights_only=True)["global_step"] == 4
    assert [int(row["step"]) for row in rows(again.out) if row["val"]] == [0, 3, 6]


def test_resumed_run_repeats_the_uninterrupted_one(tmp_path: Path) -> None:
    base = StubConfig(train=("a",), out=tmp_path / "whole", gamma=0.5, checkpoint_every=2)
    whole_task = StubTask(base)
    whole = run(whole_task, quiet)
    first = replace(base, out=tmp_path / "parts", max_steps=2)
    run(StubTask(first), quiet)
    resumed_task = StubTask(replace(first, max_steps=None, resume=first.out / CHECKPOINT))
    resumed = run(resumed_task, quiet)
    assert resumed_task.restored is not None  # the task's own entries came back to it
    assert resumed_task.steps == whole_task.steps[2:]  # the same samples, in the same order
    assert resumed.position.step == whole.position.step == 6
    a = torch.load(whole.checkpoint, weights_only=True)
    b = torch.load(resumed.checkpoint, weights_only=True)
    for key, value in a["weights"].items():
        assert torch.equal(value, b["weights"][key]), key  # noise included: random states
    assert a["lr_schedulers"] == b["lr_schedulers"]
    columns = ("step", "samples", "lr", "loss")
    assert [[r[c] for c in columns] for r in rows(whole.log.parent)] == [
        [r[c] for c in columns] for r in rows(resumed.log.parent)
    ]


def test_resume_refuses_another_exact_option_and_fewer_samples_than_a_step(
    tmp_path: Path,
) -> None:
    first = StubConfig(train=("a",), out=tmp_path, max_steps=1)
    run(StubTask(first), quiet)
    other = replace(first, max_steps=2, noise=0.5, lr=0.2, resume=tmp_path / CHECKPOINT)
    with pytest.raises(TrainingError, match="trained with other lr, noise; "):
        run(StubTask(other), quiet)
    longer = replace(first, max_steps=2, resume=tmp_path / CHECKPOINT)  # not exact: allowed
    assert run(StubTask(longer), quiet).position.step == 2
    with pytest.raises(TrainingError, match="1 training samples are fewer than one step's"):
        run(StubTask(replace(first, out=tmp_path / "few"), samples=1), quiet)
