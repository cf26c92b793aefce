"""evaluate's semantic metrics (the paper's Table III): L_S and semantic similarity per step for
every method and for the true range images (the upper bound), against the source's labels (a
simulated drive) or a label model's (the real KITTI sample, which has none), and skipped with a
note when there are no labels. RangeNet++ files are exported from ../shared: the random
range-only fixture and the real pretrained five-channel weights."""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from pcpnet_ros.cli.evaluate import main
from pcpnet_ros.evaluation.errors import EvaluationError
from pcpnet_ros.evaluation.semantics import (
    LABELS_FROM_MODEL,
    LABELS_FROM_SOURCE,
    SEMANTIC_METRICS,
    Semantics,
    WindowTruth,
)
from pcpnet_ros.evaluation.windows import evaluation_windows
from pcpnet_ros.labels import CAR, LEARNING_MAP, ROAD, label_image
from pcpnet_ros.range_image import KITTI_HDL64, OUSTER_OS1_64
from pcpnet_ros.semantics.errors import SemanticModelError
from pcpnet_ros.semantics.labelling import open_labeller
from pcpnet_ros.semantics.runtime import require_semantic_kitti_classes
from pcpnet_ros.sources import open_source
from pcpnet_ros.sources.kitti import KittiSequence

from projection_edges import edge_points
from tool_output import tool_stdout

FUTURE = 5


def metrics(folder: Path) -> dict[str, Any]:
    return json.loads((folder / "metrics.json").read_text())


def test_l_s_and_similarity_of_a_tiny_example():
    """One step, two classes, two pixels, the second empty in the truth."""
    truth = WindowTruth(
        range=torch.tensor([[[5.0, -1.0]]]),
        probabilities=torch.tensor([[[[0.8, 0.5]], [[0.2, 0.5]]]]),
        targets=torch.tensor([[[1, 0]]]),
        labels_from=LABELS_FROM_SOURCE,
    )
    predicted = torch.tensor([[[[0.6, 0.1]], [[0.4, 0.9]]]])
    scores = truth.score(predicted)
    # L_S: (|0.6 - 0.8| + |0.4 - 0.2| + 0 + 0) / 4 values; the empty pixel counts as 0
    assert scores["semantic_loss"] == pytest.approx((0.1,))
    # similarity: C / mean(-log p(label)) = 2 / ((-log 0.4 - log 0.1) / 2)
    assert scores["semantic_similarity"] == pytest.approx((4 / math.log(25),))
    upper = truth.score(truth.probabilities)
    assert upper["semantic_loss"] == (0.0,)
    assert upper["semantic_similarity"] == pytest.approx((4 / math.log(10),))
    unlabelled = WindowTruth(truth.range, truth.probabilities, None, None).score(predicted)
    assert unlabelled["semantic_similarity"] == (None,)


def test_label_image_is_the_winners_labels_through_learning_map():
    index = np.array([[0, -1], [2, 1]], dtype=np.int32)
    labels = np.array([ROAD | (7 << 16), CAR, 999], dtype=np.uint32)  # instance bits, unknown id
    image = label_image(index, labels)
    assert image.dtype == np.uint8
    assert image.tolist() == [[LEARNING_MAP[ROAD], 0], [0, LEARNING_MAP[CAR]]]


def test_simulated_windows_carry_their_future_labels():
    with open_source("sim:seed=1,scans=10") as source:
        (window,) = evaluation_windows(source, 5, 5, KITTI_HDL64, channels=True)
    labels = window.future_labels
    assert labels is not None and labels.shape == window.future_range.shape
    assert window.future_channels is None  # labelled: no label model needed
    assert not labels[window.future_range <= 0].any()
    assert labels.max() < len(set(LEARNING_MAP.values()))
    assert (labels[window.future_range > 0] > 0).mean() > 0.5


def test_future_channels_are_the_reference_projection(shared_dir: Path, kitti_sample_dir: Path):
    """Scan 5 (the first future scan) as lidar-bonnetal projects it for the real network."""
    reference = np.load(shared_dir / "fixtures" / "rangenet_squeezeseg_semantickitti_io.npz")
    (window,) = evaluation_windows(
        KittiSequence(kitti_sample_dir), 5, 5, KITTI_HDL64, channels=True
    )
    assert window.future_labels is None
    assert window.future_channels is not None
    ours, theirs = window.future_channels[0], reference["channels"]
    # equal but where a point lies within float32 rounding of a pixel edge (test_range_image)
    edges, unsettled = edge_points(KittiSequence(kitti_sample_dir).scan(5).points, KITTI_HDL64)
    differs = (ours != theirs).any(axis=0)
    assert not (differs & ~unsettled).any()
    assert differs.sum() <= 2 * edges
    np.testing.assert_array_equal(ours[:, ~unsettled], theirs[:, ~unsettled])


def test_the_label_model_labels_as_the_reference_network(
    shared_dir: Path, kitti_sample_dir: Path, five_channel_model: Path
):
    reference = np.load(shared_dir / "fixtures" / "rangenet_squeezeseg_semantickitti_io.npz")
    (window,) = evaluation_windows(
        KittiSequence(kitti_sample_dir), 5, 5, KITTI_HDL64, channels=True
    )
    truth = Semantics(five_channel_model, five_channel_model, KITTI_HDL64).truth(window)
    assert truth.labels_from == LABELS_FROM_MODEL and truth.targets is not None
    valid = reference["channels"][0] > 0
    expected = reference["softmax"].astype(np.float32).argmax(axis=0)
    labels = truth.targets[0].numpy()
    assert (labels[valid] == expected[valid]).mean() > 0.999  # float16 reference: rare ties
    assert not labels[window.future_range[0] <= 0].any()  # 0 where our projection is empty


def test_one_way_to_open_a_segmentation_network(range_semantic_model: Path, tmp_path: Path):
    """open_labeller: the network's own geometry or the one asked for, errors naming the file;
    evaluation's classes check on top, errors naming the option too."""
    assert open_labeller(range_semantic_model).geometry == KITTI_HDL64
    labeller = open_labeller(range_semantic_model, KITTI_HDL64, semantic_kitti_classes=True)
    assert labeller.geometry == KITTI_HDL64 and not labeller.five_channel
    path = re.escape(str(range_semantic_model))
    with pytest.raises(SemanticModelError, match=f"^{path}: its range images .* not the predic"):
        open_labeller(range_semantic_model, OUSTER_OS1_64)
    with pytest.raises(EvaluationError, match=f"^--semantic-model {path}: its range images"):
        Semantics(range_semantic_model, None, OUSTER_OS1_64)
    missing = tmp_path / "none.pt"
    with pytest.raises(EvaluationError, match=f"^--label-model {re.escape(str(missing))}"):
        Semantics(range_semantic_model, missing, KITTI_HDL64)
    require_semantic_kitti_classes(labeller.metadata)
    swapped = {**labeller.metadata.learning_map_inv, 1: 11, 2: 10}
    with pytest.raises(SemanticModelError, match="not SemanticKITTI's 20 training classes"):
        require_semantic_kitti_classes(replace(labeller.metadata, learning_map_inv=swapped))


@pytest.fixture(scope="module")
def evaluated(
    kitti_sample_dir: Path,
    placeholder_model: Path,
    five_channel_model: Path,
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[Path, str]:
    """The sample with the real RangeNet++ as semantic and label model: folder and stdout."""
    out = tmp_path_factory.mktemp("evaluate_semantics") / "sample"
    stdout = tool_stdout(main,
        str(kitti_sample_dir), "--out", str(out), "--model", str(placeholder_model),
        "--methods", "model,repeat_last",
        "--semantic-model", str(five_channel_model), "--label-model", str(five_channel_model),
    )  # fmt: skip
    return out, stdout


def test_sample_semantic_metrics_are_present_and_finite(evaluated):
    out, stdout = evaluated
    document = metrics(out)
    (window,) = document["windows"]
    assert window["labels"] == LABELS_FROM_MODEL
    columns = [*window["methods"].values(), window["ground_truth"]]
    for scores in columns:
        for metric in SEMANTIC_METRICS:
            assert len(scores[metric]) == FUTURE
            assert all(math.isfinite(value) for value in scores[metric])
    summary = document["summary"]["repeat_last"]["semantic_similarity"]
    assert summary["steps"] == window["methods"]["repeat_last"]["semantic_similarity"]
    table = (out / "metrics.md").read_text()
    assert table in stdout
    assert "| Metric | Step | PCPNet | Repeat last | Ground truth |" in table
    with (out / "metrics.csv").open() as file:
        records = list(csv.DictReader(file))
    assert len(records) == 3 * FUTURE  # two methods and the ground truth
    truth = [r for r in records if r["method"] == "ground_truth"]
    assert [float(r["semantic_similarity"]) for r in truth] == window["ground_truth"][
        "semantic_similarity"
    ]


def test_the_ground_truth_bounds_every_method(evaluated):
    """With the label model as semantic network, the true images come closest to its labels."""
    document = metrics(evaluated[0])
    (window,) = document["windows"]
    truth = window["ground_truth"]
    assert truth["semantic_loss"] == [0.0] * FUTURE  # the true images are L_S's reference
    for scores in window["methods"].values():
        assert all(value > 0 for value in scores["semantic_loss"])
        similarity = zip(scores["semantic_similarity"], truth["semantic_similarity"], strict=True)
        assert all(method < bound for method, bound in similarity)


def test_a_labelled_simulated_drive_needs_no_label_model(
    placeholder_model: Path, range_semantic_model: Path, tmp_path: Path
):
    out = tmp_path / "sim"
    tool_stdout(main,
        "sim:seed=1,scans=10", "--out", str(out), "--model", str(placeholder_model),
        "--methods", "repeat_last", "--semantic-model", str(range_semantic_model),
    )  # fmt: skip
    document = metrics(out)
    assert document["label_model"] is None
    (window,) = document["windows"]
    assert window["labels"] == LABELS_FROM_SOURCE
    for scores in (window["methods"]["repeat_last"], window["ground_truth"]):
        assert all(math.isfinite(v) and v > 0 for v in scores["semantic_similarity"])
    assert "the source's own in 1" in (out / "metrics.md").read_text()


def test_without_labels_the_similarity_is_skipped_with_a_note(
    kitti_sample_dir: Path, placeholder_model: Path, range_semantic_model: Path, tmp_path: Path
):
    out = tmp_path / "unlabelled"
    stdout = tool_stdout(main,
        str(kitti_sample_dir), "--out", str(out), "--model", str(placeholder_model),
        "--methods", "repeat_last", "--semantic-model", str(range_semantic_model),
    )  # fmt: skip
    (window,) = metrics(out)["windows"]
    assert window["labels"] is None
    for scores in (window["methods"]["repeat_last"], window["ground_truth"]):
        assert scores["semantic_similarity"] == [None] * FUTURE
    assert all(v > 0 for v in window["methods"]["repeat_last"]["semantic_loss"])
    assert "Semantic similarity: skipped" in stdout


def test_a_label_model_needs_a_semantic_model(
    kitti_sample_dir: Path,
    placeholder_model: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
):
    label_model = tmp_path / "labels.pt"  # refused before it is read
    status = main(
        [str(kitti_sample_dir), "--out", str(tmp_path), "--model", str(placeholder_model),
         "--label-model", str(label_model)]
    )  # fmt: skip
    assert status == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("evaluate: error: --label-model") and "--semantic-model" in line
