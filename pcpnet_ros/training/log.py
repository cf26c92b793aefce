"""A run's CSV log (one row per step, validation columns filled where it validated) and the
picture of its curves against samples seen: the training loss beside what the task draws of
its validation (pcpnet/validation.py, rangenet/validation.py)."""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.axes import Axes
from matplotlib.figure import Figure

__all__ = ["CsvLog", "loss_figure", "save_figure", "series"]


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


def series(rows: list[dict[str, str]], name: str) -> tuple[list[float], list[float]]:
    """(samples, values) of the rows where column `name` is filled."""
    pairs = [(float(row["samples"]), float(row[name])) for row in rows if row.get(name)]
    return [x for x, _ in pairs], [y for _, y in pairs]


def loss_figure(log: Path, label: str) -> tuple[list[dict[str, str]], Figure, Axes]:
    """The rows of the CSV `log` and a figure of two panels against samples seen: the training
    loss (`label`) drawn on the left, the right one (returned) left for the validation."""
    with log.open(newline="") as stream:
        rows = list(csv.DictReader(stream))
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    left.plot(*series(rows, "loss"), label=label)
    left.set(xlabel="samples seen", ylabel="training loss", title="training loss")
    left.legend()
    return rows, figure, right


def save_figure(figure: Figure, out: Path) -> None:
    """Write `figure` to the PNG `out` atomically and close it."""
    temporary = out.with_name(f".{out.name}.tmp-{os.getpid()}.png")
    figure.savefig(temporary, dpi=90)
    plt.close(figure)
    temporary.replace(out)
