"""Evaluation: every complete window of a source scored with the model and the baselines, per
future step (Chamfer distance on full and sampled clouds, L_R, L_M; with a semantic model L_S and
semantic similarity, also of the true images; on a labelled source the mover metrics of
`movers`), written as tables and pictures. `evaluate` scores, `write_report` writes."""

from __future__ import annotations

from pcpnet_ros.evaluation.errors import EvaluationError
from pcpnet_ros.evaluation.methods import METHODS
from pcpnet_ros.evaluation.report import markdown, timing, write_report
from pcpnet_ros.evaluation.runner import Evaluation, evaluate
from pcpnet_ros.evaluation.scoring import METRICS, EvaluationConfig
from pcpnet_ros.evaluation.semantics import SEMANTIC_METRICS

__all__ = [
    "METHODS",
    "METRICS",
    "SEMANTIC_METRICS",
    "Evaluation",
    "EvaluationConfig",
    "EvaluationError",
    "evaluate",
    "markdown",
    "timing",
    "write_report",
]
