"""Evaluation: every complete window of a source scored with the model and the baselines, per
future step (Chamfer distance on full and sampled clouds, L_R, L_M), written as tables and
pictures. `evaluate` scores, `write_report` writes."""

from __future__ import annotations

from pcpnet_ros.evaluation.errors import EvaluationError
from pcpnet_ros.evaluation.methods import METHODS
from pcpnet_ros.evaluation.report import markdown, timing, write_report
from pcpnet_ros.evaluation.runner import Evaluation, evaluate
from pcpnet_ros.evaluation.scoring import METRICS, EvaluationConfig

__all__ = [
    "METHODS",
    "METRICS",
    "Evaluation",
    "EvaluationConfig",
    "EvaluationError",
    "evaluate",
    "markdown",
    "timing",
    "write_report",
]
