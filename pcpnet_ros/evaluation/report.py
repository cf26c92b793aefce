"""An evaluation written out: metrics.json (every window, method and step, plus the summary),
metrics.csv (one row per window, method and step), metrics.md (the summary shaped like the
paper's Table I: one column per method, one row per metric and step, then the mean; with a
semantic model a second table like its Table III, with the ground truth's column; where the
source has labels a table of the mover metrics) and the pictures of `plots`."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from pcpnet_ros.baselines import NEIGHBOURS
from pcpnet_ros.evaluation import plots
from pcpnet_ros.evaluation.methods import BASELINE_MASK_LOGIT, POSED, STRONGEST_BASELINE
from pcpnet_ros.evaluation.movers import MOVER_METRICS, MOVER_RADIUS, RANGE_TOLERANCE
from pcpnet_ros.evaluation.runner import Evaluation
from pcpnet_ros.evaluation.scoring import CARRIED, METRICS, WindowScores
from pcpnet_ros.evaluation.semantics import (
    LABELS_FROM_MODEL,
    LABELS_FROM_SOURCE,
    SEMANTIC_METRICS,
    Values,
)
from pcpnet_ros.labels import LEARNING_MAP_INV

__all__ = [
    "GROUND_TRUTH",
    "LABELS",
    "markdown",
    "reported_metrics",
    "summary",
    "timing",
    "to_json",
    "truth_summary",
    "write_report",
]

GROUND_TRUTH = "ground_truth"
"""The true range images' semantic scores: their name in metrics.json and metrics.csv."""

LABELS = {
    "model": "PCPNet",
    CARRIED: "PCPNet (carried labels)",
    "node": "Node (live)",
    "repeat_last": "Repeat last",
    "constant_velocity": "Constant velocity",
    "rigid_world": "Rigid world",
    "moving_world": "Moving world",
    GROUND_TRUTH: "Ground truth",
}
"""Column titles of the methods and of the ground truth."""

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
    "semantic_loss": "L_S",
    "semantic_similarity": "Semantic similarity",
    "mover_range_median": "Mover range error, median (m)",
    "mover_range_within": f"Mover pixels within {RANGE_TOLERANCE:g} m",
    "mover_chamfer": f"Mover Chamfer distance, R = {MOVER_RADIUS:g} m (m²)",
}

HIGHER_IS_BETTER = frozenset({"semantic_similarity", "mover_range_within"})
"""Metrics whose best value in a row (bold) is the highest; for the others it is the lowest."""

PAPER = (
    "Paper (trained PCPNet, KITTI 08-10): full clouds 0.252 0.302 0.363 0.436 0.514, mean 0.373; "
    "65,536 points mean 0.422; L_R 0.7865 and L_M 0.2932 (validation)."
)

SEMANTIC_NOTE = (
    "L_S: mean |p_method - p_true| over the classes and all pixels, p being the semantic "
    "network's softmax on a method's range images (PCPNet's range before masking, a baseline's "
    "image) and on the true ones, both set to -1 where the true scan is empty (those pixels "
    "count as 0); the ground truth's is 0 by definition. Semantic similarity: C / mean over all "
    "pixels of -log max(p(label), 1e-8), C = {classes} classes, empty pixels labelled 0 "
    "(unlabeled) as in the reference; higher is better, the ground truth's is the upper bound. "
    "A five-channel network gets x, y, z re-projected from the range and the newest past "
    "scan's remission, for the true images as for a prediction; the bold value of a row is the "
    "best method's."
)

NO_LABELS_NOTE = (
    "Semantic similarity: skipped (–), the source has no labels and no --label-model labelled "
    "its true future scans (e.g. the real RangeNet++: export_model --rangenet "
    "../shared/models/rangenet_squeezeseg_semantickitti --out FILE)."
)

CARRIED_NOTE = (
    "PCPNet (carried labels): the semantic network runs once per window, on the newest past "
    "scan (its own x, y, z and remission), and each pixel of PCPNet's range before masking "
    "takes the probabilities of the newest scan's pixel its point comes from (moved back by the "
    "last step's ego-motion, repeated; the same pixel without poses)."
)

SEMANTIC_PAPER = (
    "Paper (KITTI): L_S 0.0423 (PCPNet, validation); semantic similarity PCPNet 2.876, "
    "PCPNet-Semantic 2.913, ground truth 3.877."
)

RIGID_WORLD_NOTE = (
    "Rigid world (a learned model is worth shipping only where it beats it and the moving "
    "world): the newest two past scans moved into the newest scan's frame by their poses, "
    "seen from the sensor after the last step's motion repeats k times (nearest point wins); a "
    "pixel left empty where the newest scan had a point takes the nearest range of the "
    f"{2 * NEIGHBOURS[0] + 1} x {2 * NEIGHBOURS[1] + 1} pixels around it, else the newest scan's "
    "range there (what moves with the car stays where it was)."
)
MOVING_WORLD_NOTE = (
    "Moving world, the strongest hand-made predictor where things move: the rigid world of the "
    "newest two scans' pixels with the moving objects found without labels (objects another "
    "scan's beams passed through, each given a translation-only ICP step) moved on by their "
    "last step, their older copies dropped."
)

MOVERS_NOTE = (
    "Mover pixels: those of the true future range image whose point has a moving class "
    "(SemanticKITTI's moving-car, moving-person, ...). Range error: |predicted - true range| on "
    "them; its median over the pixels the method keeps (per window, then the mean over windows), "
    f"and the share of all of them kept with an error of at most {RANGE_TOLERANCE:g} m (a "
    "dropped pixel is a miss). Mover Chamfer distance: the true movers' points P against the "
    f"predicted points within R = {MOVER_RADIUS:g} m of them, Q: the mean over P of the squared "
    "distance to the nearest of Q (at most R²) plus the mean over Q of that to the nearest true "
    "point (any: the road beside a mover costs nothing where predicted right); nothing predicted "
    f"near the movers costs 2R² = {2 * MOVER_RADIUS**2:g} m². A step whose "
    "true scan has no mover pixel is left out of that step's mean ((k/N): defined in k of N "
    "windows). PCPNet, TCNet and ATPPNet report no metric on moving objects."
)

NO_MOVERS_NOTE = (
    "Moving objects: not scored, the source has no labels (simulated drives, KITTI labels/ and a "
    "bag's label field have them)."
)

Summary = dict[str, dict[str, dict[str, Any]]]


def _summarise(values: list[Values], metrics: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """metric -> {"steps", "mean", "windows"} of one column's values in every window, for the
    `metrics` it has."""
    result = {}
    for metric in (metric for metric in metrics if metric in values[0]):
        columns = zip(*(window[metric] for window in values), strict=True)
        defined = [[v for v in column if v is not None] for column in columns]
        steps = [float(np.mean(column)) if column else None for column in defined]
        known = [v for v in steps if v is not None]
        result[metric] = {
            "steps": steps,
            "mean": float(np.mean(known)) if len(known) == len(steps) else None,
            "windows": [len(column) for column in defined],
        }
    return result


def _labelled(evaluation: Evaluation) -> bool:
    """Whether any window's future scans had labels, so the mover metrics were scored."""
    return any(window.movers is not None for window in evaluation.windows)


def reported_metrics(evaluation: Evaluation) -> tuple[str, ...]:
    """The per-step metrics reported: the config's, then MOVER_METRICS where the source had
    labels (the others' values are None)."""
    return evaluation.config.metrics + (MOVER_METRICS if _labelled(evaluation) else ())


def summary(evaluation: Evaluation) -> Summary:
    """method -> metric -> {"steps": F means over the windows where the step is defined (None
    where it is in none), "mean": the mean of those F (None unless all are defined), "windows":
    F counts of windows where defined}, for the metrics the method has (CARRIED: the semantic
    ones; with carried labels alone, the model: the others)."""
    windows, names = evaluation.windows, reported_metrics(evaluation)
    return {
        method: _summarise([w.methods[method].values for w in windows], names)
        for method in windows[0].methods
    }


def _truth(window: WindowScores) -> Values:
    assert window.truth is not None  # the evaluation had a semantic model
    return window.truth


def truth_summary(evaluation: Evaluation) -> dict[str, dict[str, Any]] | None:
    """The true range images' semantic metrics, summarised as a method's are; None without a
    semantic model."""
    if evaluation.config.semantic_model_path is None:
        return None
    return _summarise([_truth(window) for window in evaluation.windows], SEMANTIC_METRICS)


def _path(path: Path | None) -> str | None:
    return None if path is None else str(path)


def to_json(evaluation: Evaluation) -> dict[str, Any]:
    """metrics.json's content: what was evaluated, the summary (and the ground truth's semantic
    one) and every window's scores (in window order; timings are left out, so that any number
    of workers gives the same file)."""
    config, metadata = evaluation.config, evaluation.metadata
    names = reported_metrics(evaluation)
    return {
        "source": evaluation.source,
        "scans": evaluation.scans,
        "model": str(config.model_path),
        "model_trained": metadata.weights.get("trained"),
        "past_steps": metadata.past_steps,
        "future_steps": metadata.future_steps,
        "sampled_points": config.samples,
        "seed": config.seed,
        "semantic_model": _path(config.semantic_model_path),
        "label_model": _path(config.label_model_path),
        "labelling": config.labelling,
        "mover_radius": MOVER_RADIUS if _labelled(evaluation) else None,
        "methods": list(evaluation.windows[0].methods),
        "summary": summary(evaluation),
        GROUND_TRUTH: truth_summary(evaluation),
        "windows": [
            {
                "window": window.number,
                "scans": list(window.indices),
                "stamp_ns": window.stamp_ns,
                "posed": window.posed,
                "odometry": window.odometry,
                "labels": window.labels,
                "mover_pixels": None if window.movers is None else list(window.movers),
                "methods": {
                    name: {
                        **{m: list(s.values[m]) for m in names if m in s.values},
                        "points": list(s.points),
                    }
                    for name, s in window.methods.items()
                },
                GROUND_TRUTH: None
                if window.truth is None
                else {m: list(values) for m, values in window.truth.items()},
            }
            for window in evaluation.windows
        ],
    }


def _cell(value: float | None, count: int, windows: int, best: bool) -> str:
    if value is None:
        return "–"
    text = f"**{value:.4f}**" if best else f"{value:.4f}"
    return text if count == windows else f"{text} ({count}/{windows})"


def _table(
    columns: dict[str, dict[str, dict[str, Any]]],
    metrics: tuple[str, ...],
    evaluation: Evaluation,
    ranked: list[str],
) -> list[str]:
    """Markdown rows: one column per entry of `columns`, one row per metric and step, then the
    mean; the best value of a row among the `ranked` columns (two or more known) in bold."""
    windows, steps = len(evaluation.windows), evaluation.metadata.future_steps
    lines = [
        "| Metric | Step | " + " | ".join(LABELS[name] for name in columns) + " |",
        "|:--|:-:|" + "--:|" * len(columns),
    ]
    for metric in metrics:
        title = METRIC_TITLES[metric].format(samples=evaluation.config.samples)
        pick = max if metric in HIGHER_IS_BETTER else min
        for row in [*range(steps), "mean"]:
            cells = {}
            for name, table in columns.items():
                entry = table[metric]
                if row == "mean":
                    cells[name] = (entry["mean"], min(entry["windows"]))
                else:
                    cells[name] = (entry["steps"][row], entry["windows"][row])
            known = [cells[name][0] for name in ranked if cells[name][0] is not None]
            best = pick(known) if len(known) > 1 else None
            label = "mean" if row == "mean" else str(row + 1)
            texts = [
                _cell(value, count, windows, name in ranked and value == best)
                for name, (value, count) in cells.items()
            ]
            lines.append(f"| {title if row == 0 else ''} | {label} | " + " | ".join(texts) + " |")
    return lines


def _having(table: Summary, metrics: tuple[str, ...]) -> list[str]:
    """The methods of the summary `table` that have `metrics` (CARRIED has only the semantic
    ones), in order."""
    return [name for name, entry in table.items() if set(metrics) <= set(entry)]


def _semantics(evaluation: Evaluation, table: Summary) -> list[str]:
    """The semantic table (methods and the ground truth) with its notes."""
    config, windows = evaluation.config, evaluation.windows
    truth = truth_summary(evaluation)
    assert config.semantic_model_path is not None and truth is not None
    sources = [window.labels for window in windows]
    label_model = config.label_model_path
    origins = {
        LABELS_FROM_SOURCE: "the source's own",
        LABELS_FROM_MODEL: f"label model {label_model.name if label_model else ''}'s",
        None: "none",
    }
    origin = [f"{text} in {sources.count(key)}" for key, text in origins.items() if key in sources]
    columns = {name: table[name] for name in _having(table, SEMANTIC_METRICS)}
    return [
        "",
        "## Semantics (the paper's Table III)",
        "",
        f"Semantic model {config.semantic_model_path.name}; target labels of the {len(windows)} "
        f"windows: {', '.join(origin)}.",
        "",
        *_table({**columns, GROUND_TRUTH: truth}, SEMANTIC_METRICS, evaluation, list(columns)),
        "",
        SEMANTIC_NOTE.format(classes=len(LEARNING_MAP_INV)),
        *([NO_LABELS_NOTE] if sources.count(None) else []),
        *([CARRIED_NOTE] if CARRIED in table else []),
        SEMANTIC_PAPER,
    ]


def _movers(evaluation: Evaluation, table: Summary) -> list[str]:
    """The mover table with its notes, or the note that the source has no labels."""
    if not _labelled(evaluation):
        return ["", NO_MOVERS_NOTE]
    windows = evaluation.windows
    seen = sum(window.movers is not None and any(window.movers) for window in windows)
    columns = _having(table, MOVER_METRICS)
    return [
        "",
        "## Moving objects",
        "",
        f"Windows whose true future scans have mover pixels: {seen} of {len(windows)}.",
        "",
        *_table({name: table[name] for name in columns}, MOVER_METRICS, evaluation, columns),
        "",
        MOVERS_NOTE,
    ]


def _ego_motion(evaluation: Evaluation) -> str:
    """Where the posed baselines' ego-motion came from, counted over the windows."""
    windows = evaluation.windows
    posed = sum(window.posed for window in windows)
    stream = sum(window.odometry for window in windows)
    return (
        "Constant velocity: the newest scan moved by the last past step's motion, repeated. "
        f"Ego-motion: the source's poses in {posed} windows, one KISS-ICP over the stream (each "
        f"scan registered once) in {stream}, KISS-ICP over the window's past scans in "
        f"{len(windows) - posed - stream}."
    )


def markdown(evaluation: Evaluation) -> str:
    """metrics.md's content: the summary table (the best value of a row in bold) and notes, then
    the semantic table when there is one."""
    table = summary(evaluation)
    methods = list(table)
    geometric = _having(table, METRICS)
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
        *_table({name: table[name] for name in geometric}, METRICS, evaluation, geometric),
    ]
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
        *([_ego_motion(evaluation)] if POSED & set(methods) else []),
        *([RIGID_WORLD_NOTE] if STRONGEST_BASELINE in methods else []),
        *([MOVING_WORLD_NOTE] if "moving_world" in methods else []),
        *([NODE_NOTE] if "node" in methods else []),
        PAPER,
    ]
    lines += _movers(evaluation, table)
    if evaluation.config.semantic_model_path is not None:
        lines += _semantics(evaluation, table)
    return "\n".join([*lines, ""])


def timing(evaluation: Evaluation) -> str:
    """One line: mean seconds per window of each method (predicting + scoring) and overall;
    with a semantic model a second: the labelling within scoring (CARRIED's predicting is the
    model's, so its scoring stands alone)."""
    windows = evaluation.windows
    count = len(windows)
    parts = []
    for method in windows[0].methods:
        predict = np.mean([w.methods[method].predict_seconds for w in windows])
        score = np.mean([w.methods[method].score_seconds for w in windows])
        parts.append(
            f"{method} {score:.3f} s"
            if method == CARRIED
            else f"{method} {predict:.3f} + {score:.3f} s"
        )
    wall = evaluation.wall_seconds / count
    line = (
        f"time per window (predict + score, mean of {count}): {', '.join(parts)}; "
        f"{wall:.2f} s wall with {evaluation.workers} worker(s)"
    )
    labels = []
    for method in windows[0].methods:
        seconds = [w.methods[method].label_seconds for w in windows]
        known = [value for value in seconds if value is not None]
        if len(known) == count:
            labels.append(f"{method} {np.mean(known):.3f} s")
    if not labels:
        return line
    return f"{line}\nlabelling per window (within scoring, mean of {count}): {', '.join(labels)}"


def _write_csv(evaluation: Evaluation, path: Path) -> None:
    """One row per window, method and step; with a semantic model also the ground truth's rows
    (only its semantic metrics, no points)."""
    names = reported_metrics(evaluation)
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["window", "first_scan", "last_scan", "method", "step", *names, "points"])
        for window in evaluation.windows:
            rows: list[tuple[str, Values, list[int | str]]] = [
                (name, scores.values, list(scores.points))
                for name, scores in window.methods.items()
            ]
            if window.truth is not None:
                steps = evaluation.metadata.future_steps
                rows.append((GROUND_TRUTH, window.truth, [""] * steps))
            for name, values, points in rows:
                for step, count in enumerate(points):
                    cells = [values[m][step] if m in values else None for m in names]
                    writer.writerow(
                        [
                            window.number,
                            window.indices[0],
                            window.indices[-1],
                            name,
                            step + 1,
                            *("" if value is None else repr(value) for value in cells),
                            count,
                        ]
                    )


def write_report(evaluation: Evaluation, folder: Path) -> list[Path]:
    """Write the tables and pictures into `folder` (created); returns the files written."""
    folder.mkdir(parents=True, exist_ok=True)
    written = [folder / "metrics.json", folder / "metrics.csv", folder / "metrics.md"]
    written[0].write_text(json.dumps(to_json(evaluation), indent=1) + "\n")
    _write_csv(evaluation, written[1])
    written[2].write_text(markdown(evaluation))
    table = summary(evaluation)
    geometric = {name: table[name] for name in _having(table, METRICS)}
    written.append(plots.chamfer_per_step(geometric, folder / "chamfer_per_step.png"))
    prefix = f"window_{evaluation.picture}"
    written.append(plots.birds_eye(evaluation.images, folder / f"{prefix}_birds_eye.png"))
    written.append(plots.range_images(evaluation.images, folder / f"{prefix}_range_images.png"))
    movers = evaluation.images.movers
    if movers is not None and movers.any():
        written.append(plots.movers(evaluation.images, folder / f"{prefix}_movers.png"))
    return written
