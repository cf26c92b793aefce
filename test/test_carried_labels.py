"""Carried labels (pcpnet_ros.semantics.carry): the real RangeNet++ labels the newest real scan
once and its labels are carried to the predicted pixels; the same Labelling as the predicted
mode's, the newest scan's own labels where the prediction is that scan, labels that follow a
known motion, one network call per window, and evaluate's comparison of the two modes."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import torch

from pcpnet_ros.baselines import repeat_last
from pcpnet_ros.cli.evaluate import main
from pcpnet_ros.evaluation.scoring import CARRIED
from pcpnet_ros.evaluation.semantics import SEMANTIC_METRICS
from pcpnet_ros.model.runtime import ModelRuntime
from pcpnet_ros.odometry import kiss_icp_poses
from pcpnet_ros.predictor import LABELLINGS, Prediction, Predictor
from pcpnet_ros.range_image import KITTI_HDL64, project, scan_channels
from pcpnet_ros.semantics.carry import carry_window, source_pixels, step_motions
from pcpnet_ros.semantics.labelling import Labeller, Labelling, open_labeller
from pcpnet_ros.sources.kitti import KittiSequence
from pcpnet_ros.window import ScanWindow, Window, project_scan

from tool_output import tool_stdout

PAST = FUTURE = 5
H, W = KITTI_HDL64.shape


@pytest.fixture(scope="module")
def window(kitti_sample_sequence: KittiSequence) -> Window:
    """The real sample's first window (scans 0-4, pixel points and remission), its poses from
    KISS-ICP."""
    scans = ScanWindow(PAST)
    points = []
    for index in range(PAST):
        scan = kitti_sample_sequence[index]
        points.append(scan.points)
        scans.push_scan(project_scan(scan, KITTI_HDL64))
    window = scans.window()
    assert window is not None and window.xyz is not None and window.remission is not None
    return dataclasses.replace(window, poses=kiss_icp_poses(points))


@pytest.fixture(scope="module")
def labeller(five_channel_model: Path) -> Labeller:
    """The real pretrained five-channel SqueezeSeg."""
    return open_labeller(five_channel_model, KITTI_HDL64)


@pytest.fixture(scope="module")
def newest(labeller: Labeller, window: Window) -> Labelling:
    """The newest scan labelled once."""
    assert window.xyz is not None
    return labeller.label_scan(window.ranges[-1], window.xyz[-1], window.remission)


class RepeatLast:
    """A RangeModel predicting the newest past scan for every step, every pixel kept."""

    def predict(
        self,
        past_range: npt.NDArray[np.float32],
        prior: npt.NDArray[np.float32] | None = None,
        motion: float | None = None,
        aligned: npt.NDArray[np.float32] | None = None,
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        assert prior is None and motion is None and aligned is None  # not conditioned
        ranges = repeat_last(past_range, FUTURE)
        return ranges, np.full_like(ranges, 10.0)


class CountingModel:
    """A semantic model counting its calls."""

    def __init__(self, model: Any) -> None:
        self.model = model
        self.metadata = model.metadata
        self.calls = 0

    def __call__(self, channels: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        result: torch.Tensor = self.model(channels)
        return result


def _check_labelling(semantics: Labelling, prediction: Prediction, labeller: Labeller) -> None:
    """The Labelling's shapes, dtypes, memory and semantics, as Labeller.label gives them."""
    steps = len(semantics.steps)
    kept = prediction.range[list(semantics.steps)] > 0
    assert semantics.probabilities.shape == (steps, 20, H, W)
    assert semantics.probabilities.dtype == np.float32
    assert all(
        semantics.probabilities[k].transpose(1, 2, 0).flags.c_contiguous for k in range(steps)
    )
    np.testing.assert_allclose(semantics.probabilities.sum(axis=1), 1.0, atol=1e-4)
    for name in ("classes", "ids"):
        assert getattr(semantics, name).shape == (steps, H, W)
        assert getattr(semantics, name).dtype == np.uint16
    assert semantics.confidence.dtype == np.float32
    most_likely = semantics.probabilities.argmax(axis=1)
    assert np.array_equal(semantics.classes[kept], most_likely[kept])
    assert not semantics.classes[~kept].any() and not semantics.confidence[~kept].any()
    assert np.array_equal(semantics.ids, labeller.class_ids[semantics.classes])
    best = np.take_along_axis(semantics.probabilities, most_likely[:, None], axis=1)[:, 0]
    np.testing.assert_allclose(semantics.confidence[kept], best[kept])
    assert semantics.seconds >= semantics.network_seconds > 0


def test_both_labellings_give_the_same_steps_shapes_and_classes(
    conditioned_model: Path, labeller: Labeller, window: Window
) -> None:
    runtime = ModelRuntime(conditioned_model)
    metadata = runtime.metadata
    predictors = {
        mode: Predictor(
            runtime, metadata.geometry, metadata.mask_threshold, labeller, FUTURE, labelling=mode
        )
        for mode in LABELLINGS
    }
    prediction = predictors["predicted"].predict_window(window, label_steps=[])
    assert prediction.semantics is None
    labelled = {
        mode: predictor.label_window(prediction, window, [3, 0])
        for mode, predictor in predictors.items()
    }
    for result in labelled.values():
        assert result.semantics is not None and result.semantics.steps == (0, 3)
        assert np.array_equal(result.range, prediction.range)
        _check_labelling(result.semantics, prediction, labeller)
    predicted, carried = (labelled[mode].semantics for mode in LABELLINGS)
    assert predicted is not None and carried is not None
    kept = prediction.range[[0, 3]] > 0
    assert np.mean(predicted.classes[kept] == carried.classes[kept]) > 0.5  # the same scene
    assert predictors["carried"].label_window(prediction, window, []) is prediction
    with pytest.raises(ValueError, match="labelling must be one of predicted, carried"):
        Predictor(runtime, metadata.geometry, 0.5, labeller, labelling="labelled")


@pytest.mark.parametrize("motion", ["none", "standing"])
def test_a_prediction_that_is_the_newest_scan_carries_its_labels(
    labeller: Labeller, window: Window, newest: Labelling, motion: str
) -> None:
    """Repeat-last without ego-motion (no poses, or a car standing still): every kept pixel
    takes the label and probabilities of the same pixel of the newest scan."""
    poses = None if motion == "none" else np.repeat(np.eye(4)[None], PAST, axis=0)
    still = dataclasses.replace(window, poses=poses)
    predictor = Predictor(RepeatLast(), KITTI_HDL64, 0.5, labeller, labelling="carried")
    prediction = predictor.label_window(predictor.predict_window(still), still)
    semantics = prediction.semantics
    assert semantics is not None and semantics.steps == tuple(range(FUTURE))
    _check_labelling(semantics, prediction, labeller)
    kept = window.ranges[-1] > 0
    for step in range(FUTURE):
        assert np.array_equal(semantics.classes[step], newest.classes[0])
        assert np.array_equal(semantics.ids[step], newest.ids[0])
        assert np.array_equal(semantics.confidence[step], newest.confidence[0])
        assert np.array_equal(
            semantics.probabilities[step][:, kept], newest.probabilities[0][:, kept]
        )


def test_the_newest_scan_is_labelled_as_lidar_bonnetal_projects_it(
    labeller: Labeller, window: Window, newest: Labelling, kitti_sample_sequence: KittiSequence
) -> None:
    scan = kitti_sample_sequence[PAST - 1]
    projected = project_scan(scan, KITTI_HDL64)
    channels = scan_channels(projected.projection, projected.remission)
    assert window.xyz is not None
    inputs = labeller.scan_inputs(window.ranges[-1], window.xyz[-1], window.remission)
    assert np.array_equal(inputs[0], channels)
    assert newest.steps == (0,) and newest.probabilities.shape == (1, 20, H, W)
    direct = labeller.model(torch.from_numpy(channels[None])).numpy()
    np.testing.assert_allclose(newest.probabilities, direct, atol=1e-6)


def _moved(points: npt.NDArray[np.float32], transform: npt.NDArray[np.float64]) -> Any:
    """`points` [N, 3] seen from a sensor at `transform` (4x4) in their frame."""
    inverse = np.linalg.inv(transform)
    return (points.astype(np.float64) @ inverse[:3, :3].T + inverse[:3, 3]).astype(np.float32)


def test_carried_labels_follow_a_known_motion(
    labeller: Labeller, window: Window, newest: Labelling
) -> None:
    """The sensor moves 1.5 m forward and turns 2 degrees a step: the future range images are
    the newest scan seen from there, and each of their pixels takes the label of the newest
    scan's pixel whose point it shows."""
    assert window.xyz is not None
    step = np.eye(4)
    angle = np.radians(2.0)
    step[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    step[0, 3] = 1.5
    poses = np.stack([np.linalg.matrix_power(step, k) for k in range(PAST)])
    moving = dataclasses.replace(window, poses=poses)
    valid = window.ranges[-1] > 0
    points, pixels = window.xyz[-1][valid], np.flatnonzero(valid)
    futures = [project(_moved(points, np.linalg.matrix_power(step, k + 1))) for k in range(FUTURE)]
    ranges = np.stack([future.range for future in futures])
    carried = carry_window(labeller, moving, ranges)
    identity = carry_window(labeller, dataclasses.replace(window, poses=None), ranges)
    sources = source_pixels(ranges, window.ranges[-1], KITTI_HDL64, step_motions(step, range(5)))
    for k, future in enumerate(futures):
        kept = future.index.reshape(-1) >= 0
        expected = pixels[future.index.reshape(-1)[kept]]  # the newest pixel of each point
        found = sources[k].numpy()[kept]
        rows, columns = np.divmod(found, W)
        true_rows, true_columns = np.divmod(expected, W)
        apart = np.abs(columns - true_columns)
        near = (np.abs(rows - true_rows) <= 1) & (np.minimum(apart, W - apart) <= 1)
        assert np.mean(found == expected) > 0.8 and np.mean(near) > 0.94  # 0.82 and 0.95 at t+5
        labels = newest.classes[0].reshape(-1)[expected]
        agree = np.mean(carried.classes[k].reshape(-1)[kept] == labels)
        assert agree > 0.97  # 0.98 at t+5
        assert agree > np.mean(identity.classes[k].reshape(-1)[kept] == labels) + 0.2


def test_carried_labelling_makes_one_network_call_per_window(
    labeller: Labeller, window: Window
) -> None:
    counting = CountingModel(labeller.model)
    wrapped = Labeller(counting, KITTI_HDL64)  # type: ignore[arg-type]
    calls = {}
    for mode in LABELLINGS:
        predictor = Predictor(RepeatLast(), KITTI_HDL64, 0.5, wrapped, labelling=mode)
        prediction = predictor.predict_window(window, label_steps=[])
        before = counting.calls
        labelled = predictor.label_window(prediction, window)
        calls[mode] = counting.calls - before
        assert labelled.semantics is not None and len(labelled.semantics.steps) == FUTURE
        assert labelled.semantics.network_seconds > 0
    assert calls == {"predicted": FUTURE, "carried": 1}


def test_evaluate_reports_both_labellings_side_by_side(
    placeholder_model: Path, range_semantic_model: Path, tmp_path: Path
) -> None:
    out = tmp_path / "both"
    stdout = tool_stdout(main,
        "sim:seed=1,scans=10", "--out", str(out), "--model", str(placeholder_model),
        "--methods", "model,repeat_last", "--semantic-model", str(range_semantic_model),
        "--labelling", "both",
    )  # fmt: skip
    document = json.loads((out / "metrics.json").read_text())
    assert document["labelling"] == "both"
    assert document["methods"] == ["model", CARRIED, "repeat_last"]
    (window,) = document["windows"]
    carried, model = window["methods"][CARRIED], window["methods"]["model"]
    assert set(carried) == {*SEMANTIC_METRICS, "points"}
    assert carried["points"] == model["points"]
    for metric in SEMANTIC_METRICS:
        assert len(carried[metric]) == FUTURE and all(v > 0 for v in carried[metric])
        assert carried[metric] != model[metric]
    assert "chamfer" not in document["summary"][CARRIED]
    table = (out / "metrics.md").read_text()
    assert "| Metric | Step | PCPNet | Repeat last |\n" in table  # Table I: no carried column
    assert (
        "| Metric | Step | PCPNet | PCPNet (carried labels) | Repeat last | Ground truth |" in table
    )
    assert "PCPNet (carried labels): the semantic network runs once per window" in table
    (line,) = [line for line in stdout.splitlines() if line.startswith("labelling per window")]
    assert "model_carried " in line and "repeat_last " in line


def test_evaluate_with_carried_labels_alone(
    placeholder_model: Path,
    range_semantic_model: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "carried"
    tool_stdout(main,
        "sim:seed=1,scans=10", "--out", str(out), "--model", str(placeholder_model),
        "--methods", "model", "--semantic-model", str(range_semantic_model),
        "--labelling", "carried",
    )  # fmt: skip
    (window,) = json.loads((out / "metrics.json").read_text())["windows"]
    assert set(window["methods"]) == {"model", CARRIED}
    assert not set(SEMANTIC_METRICS) & set(window["methods"]["model"])
    table = (out / "metrics.md").read_text()
    assert "| Metric | Step | PCPNet (carried labels) | Ground truth |" in table
    status = main(
        ["sim:seed=1,scans=10", "--out", str(tmp_path), "--model", str(placeholder_model),
         "--labelling", "carried"]
    )  # fmt: skip
    assert status == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("evaluate: error: --labelling carried") and "--semantic-model" in line
