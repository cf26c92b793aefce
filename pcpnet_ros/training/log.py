"""A run's CSV log (one row per step, validation columns filled where it validated) and the
pictures of its curves against samples seen: train's training loss and validation Chamfer
distance (the baselines as horizontal lines), train_semantic's loss and validation mean IoU."""

from __future__ import annotations

import csv
import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.figure import Figure

from pcpnet_ros.training.validation import Scores

__all__ = ["CsvLog", "plot_curves", "plot_semantic_curves", "save_figure", "series"]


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
    for (name, scores), style in zip(baselines.items(), ("--", ":", "-."), strict=False):
        value = scores.mean("chamfer")
        if value is not None:
            right.axhline(value, linestyle=style, color="grey", label=f"{name} {value:.3g}")
    right.set(xlabel="samples seen", ylabel="Chamfer distance (m^2)", title="validation")
    right.legend()
    save_figure(figure, out)


def plot_semantic_curves(log: Path, out: Path) -> None:
    """Training loss and validation mean IoU of the CSV `log` against samples seen, as PNG."""
    with log.open(newline="") as stream:
        rows = list(csv.DictReader(stream))
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    left.plot(*series(rows, "loss"), label="weighted cross-entropy")
    left.set(xlabel="samples seen", ylabel="training loss", title="training loss")
    left.legend()
    right.plot(*series(rows, "val_miou"), marker="o", label="RangeNet++")
    right.set(xlabel="samples seen", ylabel="mean IoU", title="validation")
    right.legend()
    save_figure(figure, out)


def save_figure(figure: Figure, out: Path) -> None:
    """Write `figure` to the PNG `out` atomically and close it."""
    temporary = out.with_name(f".{out.name}.tmp-{os.getpid()}.png")
    figure.savefig(temporary, dpi=90)
    plt.close(figure)
    temporary.replace(out)
