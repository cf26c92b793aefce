"""Scoring every complete window of a source, in this process or in `workers` spawned ones.

Windows are read and projected here, in source order (with one KISS-ICP over the stream when a
method needs ego-motion the source does not give), and scored where there is a free worker;
results come back in window order and each computation is deterministic, so any number of
workers gives the same scores (workers take this process's torch thread count, which the last
bits of torch's loss reductions depend on: a node started before in the process may have set
it). At most two windows per worker are in flight (a window
holds ten scans), so memory stays flat on long sequences. Where the source labels its scans,
each window's true future images come with their mover pixels (`future_movers`).
"""

from __future__ import annotations

import itertools
import multiprocessing
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import torch
from tqdm import tqdm

from pcpnet_ros.evaluation.errors import EvaluationError
from pcpnet_ros.evaluation.methods import Method, needs_poses
from pcpnet_ros.evaluation.scoring import EvaluationConfig, Scorer, WindowImages, WindowScores
from pcpnet_ros.evaluation.semantics import Semantics
from pcpnet_ros.evaluation.windows import EvaluationWindow, evaluation_windows
from pcpnet_ros.model.runtime import ModelMetadata
from pcpnet_ros.odometry import StreamOdometry
from pcpnet_ros.sources import ScanSource

__all__ = ["Evaluation", "evaluate"]

IN_FLIGHT_PER_WORKER = 2
"""Windows handed to each worker ahead of time."""


@dataclass(frozen=True)
class Evaluation:
    """The scores of every evaluated window (in order) of `source` (`scans` long) with
    `config`, the images of window number `picture`, and how long it took with `workers`."""

    source: str
    scans: int
    config: EvaluationConfig
    metadata: ModelMetadata
    windows: list[WindowScores]
    picture: int
    images: WindowImages
    workers: int
    wall_seconds: float


_scorer: Scorer | None = None
"""A worker process's scorer, built once by _start_worker."""


def _start_worker(config: EvaluationConfig, threads: int) -> None:
    global _scorer  # noqa: PLW0603 (one scorer per worker process, loaded once)
    torch.set_num_threads(threads)
    _scorer = Scorer(config)


def _score_in_worker(number: int, window: EvaluationWindow, keep_images: bool) -> WindowScores:
    assert _scorer is not None  # _start_worker ran first
    return _scorer(number, window, keep_images)


def _scored(
    windows: Iterator[EvaluationWindow],
    config: EvaluationConfig,
    workers: int,
    picture: int,
    extra: Mapping[str, Method] | None,
) -> Iterator[WindowScores]:
    """Scores of `windows` in order, with images for window number `picture`."""
    if workers == 1:
        scorer = Scorer(config, extra)
        for number, window in enumerate(windows):
            yield scorer(number, window, number == picture)
        return
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(
        workers,
        mp_context=context,
        initializer=_start_worker,
        initargs=(config, torch.get_num_threads()),
    )
    pending: deque[Future[WindowScores]] = deque()
    try:
        for number, window in enumerate(windows):
            pending.append(pool.submit(_score_in_worker, number, window, number == picture))
            if len(pending) >= IN_FLIGHT_PER_WORKER * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    except BrokenProcessPool as error:
        raise EvaluationError(
            f"an evaluation worker failed (loading {config.model_path}?); its traceback is "
            f"above ({error})"
        ) from None
    finally:
        pool.shutdown(cancel_futures=True)


def evaluate(
    source: ScanSource,
    config: EvaluationConfig,
    *,
    workers: int = 1,
    picture: int = 0,
    max_windows: int | None = None,
    extra: Mapping[str, Method] | None = None,
    only: Callable[[EvaluationWindow], bool] | None = None,
) -> Evaluation:
    """Score the first `max_windows` (default all) complete windows of `source` (see
    windows.evaluation_windows), or those of them `only` keeps, with the `extra` methods and
    every method of `config`, keeping the images of window number `picture`. Raises
    EvaluationError naming the argument or source at fault."""
    if workers < 1:
        raise EvaluationError(f"--workers {workers}: need at least 1")
    if extra and workers > 1:
        raise EvaluationError("methods recorded in this process are scored with one worker")
    if max_windows is not None and max_windows < 1:
        raise EvaluationError(f"--max-windows {max_windows}: need at least 1")
    if picture < 0 or (max_windows is not None and picture >= max_windows):
        raise EvaluationError(f"--window {picture}: not among the windows evaluated")
    metadata = config.metadata
    past, future = metadata.past_steps, metadata.future_steps
    if workers > 1 and config.semantic_model_path is not None:  # its faults, here on one line
        Semantics(config.semantic_model_path, config.label_model_path, metadata.geometry)
    labelling = config.label_model_path is not None
    odometry = StreamOdometry() if needs_poses(config.methods, metadata) else None
    scans = evaluation_windows(
        source, past, future, metadata.geometry, channels=labelling, odometry=odometry
    )
    windows = filter(only, scans)
    bound = max(0, len(source) - past - future + 1)
    start = time.perf_counter()
    with tqdm(
        total=bound if max_windows is None else min(bound, max_windows),
        unit="window",
        desc="evaluate",
        disable=None,
    ) as bar:
        scored = []
        chosen = itertools.islice(windows, max_windows)
        for scores in _scored(chosen, config, workers, picture, extra):
            scored.append(scores)
            bar.update()
    wall = time.perf_counter() - start
    if not scored:
        raise EvaluationError(
            f"{source}: no {past} consecutive scans followed by {future} more ({len(source)} "
            "scans; a window never spans a reset: a frame change, a gap or a jump back in time)"
        )
    images = scored[picture].images if picture < len(scored) else None
    if images is None:
        raise EvaluationError(f"--window {picture}: windows 0 to {len(scored) - 1} evaluated")
    return Evaluation(
        str(source), len(source), config, metadata, scored, picture, images, workers, wall
    )
