"""The run's CSV log (one row per step, validation columns filled where it validated) and the
picture of its curves: training loss and validation Chamfer distance against samples seen,
the baselines as horizontal lines. CsvLog, series and save_figure serve train_semantic too."""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.figure import Figure

from pcpnet_ros.training.validation import METRICS, Scores

__all__ = ["TRAIN_COLUMNS", "CsvLog", "TrainingLog", "plot_curves", "save_figure", "series"]

TRAIN_COLUMNS = (
    "step",
    "epoch",
    "samples",
    "loss",
    "range_loss",
    "mask_loss",
    "chamfer_loss",
    "semantic_loss",
    "lr",
    "seconds",
)


def _validation_columns(future_steps: int) -> list[str]:
    means = [f"val_{name}" for name in METRICS]
    steps = [f"val_{name}_{step}" for name in METRICS for step in range(1, future_steps + 1)]
    return means + steps


def _cell(value: float | int | None) -> str:
    return "" if value is None else f"{value:.6g}" if isinstance(value, float) else str(value)


class CsvLog:
    """A CSV file with fixed columns, one row per step, each row synced to disk; on resume, rows
    after the checkpoint's step are dropped (their steps are trained again)."""

    def __init__(self, path: Path, columns: Sequence[str], keep_until: int | None) -> None:
        self.path = path
        self.columns = list(columns)
        rows: list[dict[str, str]] = []
        if keep_until is not None and path.is_file():
            with path.open(newline="") as stream:
                rows = [row for row in csv.DictReader(stream) if int(row["step"]) <= keep_until]
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", newline="") as stream:
            writer = csv.DictWriter(stream, self.columns)
            writer.writeheader()
            writer.writerows(rows)

    def append(self, values: dict[str, float | int | None]) -> None:
        """Append one row (missing columns empty)."""
        row = {name: _cell(values.get(name)) for name in self.columns}
        with self.path.open("a", newline="") as stream:
            csv.DictWriter(stream, self.columns).writerow(row)
            stream.flush()
            os.fsync(stream.fileno())


class TrainingLog(CsvLog):
    """training.csv of a PCPNet run: the step's losses and the validation's scores."""

    def __init__(self, path: Path, future_steps: int, keep_until: int | None) -> None:
        super().__init__(path, [*TRAIN_COLUMNS, *_validation_columns(future_steps)], keep_until)

    def write(self, values: dict[str, float | int | None], scores: Scores | None) -> None:
        """Append one step's row, with its validation scores if it validated."""
        row = {name: values.get(name) for name in TRAIN_COLUMNS}
        if scores is not None:
            for name in METRICS:
                row[f"val_{name}"] = scores.mean(name)
                for step, value in enumerate(scores.steps[name], start=1):
                    row[f"val_{name}_{step}"] = value
        self.append(row)


def series(rows: list[dict[str, str]], name: str) -> tuple[list[float], list[float]]:
    """(samples, values) of the rows where column `name` is filled."""
    pairs = [(float(row["samples"]), float(row[name])) for row in rows if row.get(name)]
    return [x for x, _ in pairs], [y for _, y in pairs]


def plot_curves(log: Path, out: Path, baselines: dict[str, Scores]) -> None:
    """Draw training loss and validation Chamfer distance of the CSV `log` into `out` (PNG)."""
    with log.open(newline="") as stream:
        rows = list(csv.DictReader(stream))
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    left.plot(*series(rows, "loss"), label="L = L_R + L_M + alpha_S L_S + alpha_C L_C")
    left.set(xlabel="samples seen", ylabel="training loss", title="training loss")
    left.legend()
    samples, chamfer = series(rows, "val_chamfer")
    right.plot(samples, chamfer, marker="o", label="PCPNet")
    for (name, scores), style in zip(baselines.items(), ("--", ":"), strict=False):
        value = scores.mean("chamfer")
        if value is not None:
            right.axhline(value, linestyle=style, color="grey", label=f"{name} {value:.3g}")
    right.set(xlabel="samples seen", ylabel="Chamfer distance (m^2)", title="validation")
    right.legend()
    save_figure(figure, out)


def save_figure(figure: Figure, out: Path) -> None:
    """Write `figure` to the PNG `out` atomically and close it."""
    temporary = out.with_name(f".{out.name}.tmp-{os.getpid()}.png")
    figure.savefig(temporary, dpi=90)
    plt.close(figure)
    temporary.replace(out)
