"""`evaluate_semantic`: a segmentation network's IoU on a source's true scans, against their
labels (a simulated drive) or against a reference network's labels (the real KITTI sample, which
has none). Networks are exported from ../shared: the random range-only SqueezeSegV2 fixture and
the real pretrained five-channel SqueezeSeg."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pcpnet_ros.cli.evaluate_semantic import main
from pcpnet_ros.labels import label_image
from pcpnet_ros.range_image import KITTI_HDL64, project
from pcpnet_ros.semantics.runtime import load_semantic_model
from pcpnet_ros.sources import open_source

from tool_output import run_tool

DRIVE = "sim:seed=3,scans=2"


def test_scores_against_labels_match_a_direct_count(
    range_semantic_model: Path, tmp_path: Path
) -> None:
    status, stdout, stderr = run_tool(
        main, DRIVE, "--model", str(range_semantic_model), "--out", str(tmp_path)
    )
    assert status == 0, stderr
    assert "| **mean IoU** |" in stdout and "against the source's labels" in stdout
    report = json.loads((tmp_path / "segmentation.json").read_text())
    model = load_semantic_model(range_semantic_model)
    hits = labelled = 0
    counts = np.zeros(20, dtype=np.int64)
    with open_source(DRIVE) as source:
        for scan in source:
            projection = project(scan.points, KITTI_HDL64)
            assert scan.labels is not None
            truth = label_image(projection.index, scan.labels)
            image = torch.from_numpy(projection.range[None, None])
            predicted = model(image)[0].argmax(dim=0).numpy()
            kept = truth > 0
            hits += int((predicted[kept] == truth[kept]).sum())
            labelled += int(kept.sum())
            counts += np.bincount(truth[kept], minlength=20)
    assert labelled > 100_000
    assert report["accuracy"] == pytest.approx(hits / labelled)
    assert list(report["target_pixels"].values()) == counts.tolist()
    assert 0 <= report["miou"] < 1 and report["scans"] == [0, 1]
    assert (tmp_path / "segmentation.png").stat().st_size > 10_000
    assert (
        (tmp_path / "segmentation.md")
        .read_text()
        .startswith(f"{range_semantic_model.name} on simulated drive")
    )


def test_agreement_with_a_reference_on_real_scans(
    five_channel_model: Path, range_semantic_model: Path, kitti_sample_dir: Path, tmp_path: Path
) -> None:
    sample, reference = str(kitti_sample_dir), str(five_channel_model)
    status, _, stderr = run_tool(
        main, sample, "--model", reference, "--reference", reference, "--max-scans", "2",
        "--out", str(tmp_path / "self"),
    )  # fmt: skip
    assert status == 0, stderr
    itself = json.loads((tmp_path / "self" / "segmentation.json").read_text())
    assert itself["miou"] == 1.0 and itself["accuracy"] == 1.0 and itself["scans"] == [0, 9]
    status, _, stderr = run_tool(
        main, sample, "--model", str(range_semantic_model), "--reference", reference,
        "--max-scans", "1", "--out", str(tmp_path / "random"),
    )  # fmt: skip
    assert status == 0, stderr
    other = json.loads((tmp_path / "random" / "segmentation.json").read_text())
    assert other["accuracy"] < 0.5 and other["target"] == str(five_channel_model)
    assert sum(other["target_pixels"].values()) > 90_000  # scan 0 has 99,545 valid pixels


def test_bad_inputs_one_line_exit_2(
    range_semantic_model: Path, kitti_sample_dir: Path, tmp_path: Path
) -> None:
    status, _, stderr = run_tool(
        main, str(kitti_sample_dir), "--model", str(range_semantic_model), "--out", str(tmp_path)
    )
    assert status == 2 and stderr.count("\n") == 1
    assert "has no labels; give --reference MODEL" in stderr
    status, _, stderr = run_tool(
        main, DRIVE, "--model", str(tmp_path / "none.pt"), "--out", str(tmp_path)
    )
    assert status == 2 and stderr.startswith("evaluate_semantic: error: ")
    assert stderr.count("\n") == 1
    status, _, stderr = run_tool(main, DRIVE, "--max-scans", "0", "--out", str(tmp_path))
    assert (status, stderr) == (2, "evaluate_semantic: error: --max-scans 0: give at least 1\n")
