"""An evaluation written out: metrics.json (every window, method and step, plus the summary),
metrics.csv (one row per window, method and step), metrics.md (the summary shaped like the
paper's Table I: one column per method, one row per metric and step, then the mean) and the
pictures of `plots`."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from pcpnet_ros.evaluation import plots
from pcpnet_ros.evaluation.methods import BASELINE_MASK_LOGIT
from pcpnet_ros.evaluation.runner import Evaluation
from pcpnet_ros.evaluation.scoring import METRICS

__all__ = ["LABELS", "markdown", "summary", "timing", "to_json", "write_report"]

LABELS = {
    "model": "PCPNet",
    "node": "Node (live)",
    "repeat_last": "Repeat last",
    "constant_velocity": "Constant velocity",
}
"""Column titles of the methods."""

NODE_NOTE = (
    "Node (live): what the running predictor published; it publishes masked ranges, not logits, "
    "so its L_R and L_M are a baseline's (certain mask), and only its Chamfer distances compare "
    "with PCPNet's offline values (equal when the node runs the same file)."
)

METRIC_TITLES = {
    "chamfer": "Chamfer distance, full clouds (m²)",
    "chamfer_sampled": "Chamfer distance, {samples:,} points (m²)",
    "range_loss": "L_R (m)",
    "mask_loss": "L_M",
}

PAPER = (
    "Paper (trained PCPNet, KITTI 08-10): full clouds 0.252 0.302 0.363 0.436 0.514, mean 0.373; "
    "65,536 points mean 0.422; L_R 0.7865 and L_M 0.2932 (validation)."
)

Summary = dict[str, dict[str, dict[str, Any]]]


def summary(evaluation: Evaluation) -> Summary:
    """method -> metric -> {"steps": F means over the windows where the step is defined (None
    where it is in none), "mean": the mean of those F (None unless all are defined), "windows":
    F counts of windows where defined}."""
    result: Summary = {}
    for method in evaluation.windows[0].methods:
        result[method] = {}
        for metric in METRICS:
            columns = zip(
                *(w.methods[method].values[metric] for w in evaluation.windows), strict=True
            )
            defined = [[v for v in column if v is not None] for column in columns]
            steps = [float(np.mean(values)) if values else None for values in defined]
            known = [v for v in steps if v is not None]
            result[method][metric] = {
                "steps": steps,
                "mean": float(np.mean(known)) if len(known) == len(steps) else None,
                "windows": [len(values) for values in defined],
            }
    return result


def to_json(evaluation: Evaluation) -> dict[str, Any]:
    """metrics.json's content: what was evaluated, the summary and every window's scores (in
    window order; timings are left out, so that any number of workers gives the same file)."""
    config, metadata = evaluation.config, evaluation.metadata
    return {
        "source": evaluation.source,
        "scans": evaluation.scans,
        "model": str(config.model_path),
        "model_trained": metadata.weights.get("trained"),
        "past_steps": metadata.past_steps,
        "future_steps": metadata.future_steps,
        "sampled_points": config.samples,
        "seed": config.seed,
        "methods": list(evaluation.windows[0].methods),
        "summary": summary(evaluation),
        "windows": [
            {
                "window": window.number,
                "scans": list(window.indices),
                "stamp_ns": window.stamp_ns,
                "posed": window.posed,
                "methods": {
                    name: {**{m: list(s.values[m]) for m in METRICS}, "points": list(s.points)}
                    for name, s in window.methods.items()
                },
            }
            for window in evaluation.windows
        ],
    }


def _cell(value: float | None, count: int, windows: int, best: bool) -> str:
    if value is None:
        return "–"
    text = f"**{value:.4f}**" if best else f"{value:.4f}"
    return text if count == windows else f"{text} ({count}/{windows})"


def markdown(evaluation: Evaluation) -> str:
    """metrics.md's content: the summary table (the lowest value of a row in bold) and notes."""
    table = summary(evaluation)
    methods = list(table)
    windows = len(evaluation.windows)
    metadata = evaluation.metadata
    steps = metadata.future_steps
    trained = metadata.weights.get("trained")
    model = evaluation.config.model_path.name + (" (UNTRAINED weights)" if trained is False else "")
    lines = [
        f"# Evaluation of {evaluation.source}",
        "",
        f"Windows: {windows} of {metadata.past_steps} past -> {steps} future scans; model {model}.",
        "",
        "| Metric | Step | " + " | ".join(LABELS[m] for m in methods) + " |",
        "|:--|:-:|" + "--:|" * len(methods),
    ]
    for metric in METRICS:
        title = METRIC_TITLES[metric].format(samples=evaluation.config.samples)
        for row in [*range(steps), "mean"]:
            cells = []
            for method in methods:
                entry = table[method][metric]
                if row == "mean":
                    cells.append((entry["mean"], min(entry["windows"])))
                else:
                    cells.append((entry["steps"][row], entry["windows"][row]))
            known = [value for value, _ in cells if value is not None]
            lowest = min(known) if len(known) > 1 else None
            label = "mean" if row == "mean" else str(row + 1)
            texts = [_cell(v, n, windows, v == lowest) for v, n in cells]
            lines.append(f"| {title if row == 0 else ''} | {label} | " + " | ".join(texts) + " |")
    posed = sum(window.posed for window in evaluation.windows)
    lines += [
        "",
        "Ground truth: the re-projected pixels of each true scan's range image, as for a "
        "prediction. –: undefined (an empty predicted cloud, or fewer points than sampled); "
        "(k/N): defined in k of N windows only.",
        "L_R: |predicted - true range| where the true scan has a point, averaged over all "
        "pixels (the model's range before masking; a baseline's image, -1 where empty). "
        f"L_M: binary cross-entropy of the mask; a baseline's mask is its non-empty pixels, "
        f"with logit ±{BASELINE_MASK_LOGIT:g}, so its L_M is {BASELINE_MASK_LOGIT:g} x the "
        "fraction of pixels whose validity it gets wrong.",
        f"Constant velocity: the last past step's motion repeated, from the source's poses in "
        f"{posed} windows and from KISS-ICP over the past scans in {windows - posed}.",
        *([NODE_NOTE] if "node" in methods else []),
        PAPER,
        "",
    ]
    return "\n".join(lines)


def timing(evaluation: Evaluation) -> str:
    """One line: mean seconds per window of each method (predicting + scoring) and overall."""
    windows = evaluation.windows
    parts = []
    for method in windows[0].methods:
        predict = np.mean([w.methods[method].predict_seconds for w in windows])
        score = np.mean([w.methods[method].score_seconds for w in windows])
        parts.append(f"{method} {predict:.3f} + {score:.3f} s")
    wall = evaluation.wall_seconds / len(windows)
    return (
        f"time per window (predict + score, mean of {len(windows)}): {', '.join(parts)}; "
        f"{wall:.2f} s wall with {evaluation.workers} worker(s)"
    )


def _write_csv(evaluation: Evaluation, path: Path) -> None:
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["window", "first_scan", "last_scan", "method", "step", *METRICS, "points"])
        for window in evaluation.windows:
            for name, scores in window.methods.items():
                for step, points in enumerate(scores.points):
                    values = [scores.values[metric][step] for metric in METRICS]
                    writer.writerow(
                        [
                            window.number,
                            window.indices[0],
                            window.indices[-1],
                            name,
                            step + 1,
                            *("" if value is None else repr(value) for value in values),
                            points,
                        ]
                    )


def write_report(evaluation: Evaluation, folder: Path) -> list[Path]:
    """Write the tables and pictures into `folder` (created); returns the files written."""
    folder.mkdir(parents=True, exist_ok=True)
    written = [folder / "metrics.json", folder / "metrics.csv", folder / "metrics.md"]
    written[0].write_text(json.dumps(to_json(evaluation), indent=1) + "\n")
    _write_csv(evaluation, written[1])
    written[2].write_text(markdown(evaluation))
    written.append(plots.chamfer_per_step(summary(evaluation), folder / "chamfer_per_step.png"))
    prefix = f"window_{evaluation.picture}"
    written.append(plots.birds_eye(evaluation.images, folder / f"{prefix}_birds_eye.png"))
    written.append(plots.range_images(evaluation.images, folder / f"{prefix}_range_images.png"))
    return written
