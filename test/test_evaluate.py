"""evaluate on the real KITTI sample (one window, no poses: one KISS-ICP over the stream gives
constant velocity and the rigid world their ego-motion), on the same scans as a bag and across a
pause, with the visible model or the untrained placeholder beside the baselines.

The visible model predicts a near-constant shell of about 34.4 m; the exact Chamfer distance from
real scans to such a shell is metrics.py's slow case (seconds per step), so only one evaluation
here runs it; the others use the placeholder, whose empty masks leave the Chamfer undefined."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from PIL import Image

from pcpnet_ros.baselines import rigid_world
from pcpnet_ros.cli.evaluate import main
from pcpnet_ros.evaluation import METHODS, METRICS
from pcpnet_ros.kitti_to_bag import kitti_to_bag
from pcpnet_ros.metrics import PAPER_SAMPLED_POINTS, chamfer_distance
from pcpnet_ros.odometry import kiss_icp_poses
from pcpnet_ros.range_image import project, reproject
from pcpnet_ros.sources.kitti import KittiSequence

from paused_sample import paused_sample
from tool_output import tool_stdout

FUTURE = 5
PICTURES = ("chamfer_per_step.png", "window_0_birds_eye.png", "window_0_range_images.png")


def metrics(folder: Path) -> dict[str, Any]:
    return json.loads((folder / "metrics.json").read_text())


@pytest.fixture(scope="module")
def evaluated(
    kitti_sample_dir: Path, visible_model: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, str]:
    """The sample evaluated with every method in one process: output folder and stdout."""
    out = tmp_path_factory.mktemp("evaluate") / "sample"
    return out, tool_stdout(
        main, str(kitti_sample_dir), "--out", str(out), "--model", str(visible_model)
    )


def test_repeat_last_scores_are_scan_4_against_the_next_five(kitti_sample_dir: Path, evaluated):
    images = [project(scan.points).range for scan in KittiSequence(kitti_sample_dir)]
    last, truth = reproject(images[4]), [reproject(image) for image in images[5:]]
    (window,) = metrics(evaluated[0])["windows"]
    assert window["scans"] == list(range(10))
    scores = window["methods"]["repeat_last"]
    assert scores["chamfer"] == [chamfer_distance(last, t) for t in truth]
    sampled = [chamfer_distance(last, t, PAPER_SAMPLED_POINTS) for t in truth]
    assert scores["chamfer_sampled"] == sampled
    assert scores["points"] == [len(last)] * FUTURE
    assert np.all(np.diff(scores["chamfer"]) > 0)  # a frozen scan drifts away from the truth


def test_constant_velocity_beats_repeat_last(evaluated):
    summary = metrics(evaluated[0])["summary"]
    for metric in ("chamfer", "chamfer_sampled"):
        moved, frozen = summary["constant_velocity"][metric], summary["repeat_last"][metric]
        assert moved["mean"] < frozen["mean"]
        assert moved["mean"] == np.mean(moved["steps"])
    window = metrics(evaluated[0])["windows"][0]
    assert window["posed"] is False and window["odometry"] is True  # the stream's KISS-ICP


def test_the_rigid_world_column_is_rigid_world_on_the_window(kitti_sample_dir: Path, evaluated):
    """The strongest hand-made predictor: its scores are those of baselines.rigid_world on the
    window's scans with KISS-ICP's poses, and it beats constant velocity on the sample."""
    scans = [scan.points for scan in KittiSequence(kitti_sample_dir)]
    images = rigid_world(
        scans[:5], kiss_icp_poses(scans[:5]), FUTURE, newest_range=project(scans[4]).range
    )
    truth = [reproject(project(scan).range) for scan in scans[5:]]
    document = metrics(evaluated[0])
    scores = document["windows"][0]["methods"]["rigid_world"]
    assert scores["chamfer"] == [
        chamfer_distance(reproject(image), t) for image, t in zip(images, truth, strict=True)
    ]
    assert scores["points"] == [int(np.count_nonzero(image > 0)) for image in images]
    summary = document["summary"]
    assert (
        summary["rigid_world"]["chamfer"]["mean"] < summary["constant_velocity"]["chamfer"]["mean"]
    )
    table = (evaluated[0] / "metrics.md").read_text()
    assert "Rigid world (a learned model is worth shipping only where it beats it" in table
    assert "one KISS-ICP over the stream (each scan registered once) in 1," in table


def test_the_visible_model_predicts_points(evaluated):
    document = metrics(evaluated[0])
    assert document["methods"] == list(METHODS)
    model = document["windows"][0]["methods"]["model"]
    assert model["points"] == [64 * 2048] * FUTURE  # its mask keeps every pixel
    assert all(value > 0 for metric in METRICS for value in model[metric])


def test_tables_and_pictures(evaluated):
    out, stdout = evaluated
    table = (out / "metrics.md").read_text()
    assert table in stdout
    assert f"to {out}" in stdout
    assert "time per window" in stdout
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    assert rows[0] == (
        "| Metric | Step | PCPNet | Repeat last | Constant velocity | Rigid world | Moving world |"
    )
    assert len(rows) == 1 + len(METRICS) * (FUTURE + 1)
    assert sum(row.split("|")[2].strip() == "mean" for row in rows) == len(METRICS)
    with (out / "metrics.csv").open() as file:
        records = list(csv.DictReader(file))
    assert len(records) == len(METHODS) * FUTURE
    document = metrics(out)
    for record in records:
        value = document["windows"][0]["methods"][record["method"]]["chamfer"]
        assert float(record["chamfer"]) == value[int(record["step"]) - 1]
    for name in PICTURES:
        with Image.open(out / name) as picture:
            picture.verify()
            assert picture.width > 500 and picture.height > 300


@pytest.fixture(scope="module")
def placeholder(
    kitti_sample_dir: Path, placeholder_model: Path, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    """The sample evaluated with the untrained placeholder model, one process: the model and the
    rigid world, whose KISS-ICP poses over the stream a second worker or a bag must reproduce
    (repeat last and constant velocity, which add most of an evaluation's time, are scored in
    `evaluated`)."""
    out = tmp_path_factory.mktemp("evaluate") / "placeholder"
    tool_stdout(
        main, str(kitti_sample_dir), "--out", str(out), *placeholder_options(placeholder_model)
    )
    return out


def placeholder_options(placeholder_model: Path) -> list[str]:
    """The options of `placeholder`'s evaluation, which the other sources repeat."""
    return ["--model", str(placeholder_model), "--methods", "model,rigid_world"]


def test_the_placeholder_predicts_nothing_to_compare(placeholder: Path):
    document = metrics(placeholder)
    assert document["model_trained"] is False
    model = document["windows"][0]["methods"]["model"]
    assert model["points"] == [0] * FUTURE
    assert model["chamfer"] == model["chamfer_sampled"] == [None] * FUTURE
    assert document["summary"]["model"]["chamfer"]["mean"] is None
    assert all(value > 0 for value in model["range_loss"] + model["mask_loss"])
    assert "(UNTRAINED weights)" in (placeholder / "metrics.md").read_text()


def test_two_workers_write_the_same_metrics(
    kitti_sample_dir: Path, placeholder: Path, placeholder_model: Path
):
    out = placeholder.parent / "two_workers"
    options = placeholder_options(placeholder_model)
    tool_stdout(main, str(kitti_sample_dir), "--out", str(out), "--workers", "2", *options)
    assert (out / "metrics.json").read_bytes() == (placeholder / "metrics.json").read_bytes()


def test_workers_score_as_the_process_does_after_a_node_set_its_threads(
    kitti_sample_dir: Path, tmp_path: Path
):
    """A node started in the process sets torch's threads (one on two cores): spawned workers
    take that count too, so the last bits of the losses match the in-process scoring."""
    before = torch.get_num_threads()
    torch.set_num_threads(1 if before > 1 else 2)
    try:
        runs = {}
        for workers in ("1", "2"):
            out = tmp_path / workers
            options = ["--methods", "repeat_last", "--workers", workers]
            tool_stdout(main, str(kitti_sample_dir), "--out", str(out), *options)
            runs[workers] = (out / "metrics.json").read_bytes()
    finally:
        torch.set_num_threads(before)
    assert runs["1"] == runs["2"]


def test_a_bag_of_the_sample_scores_as_the_folder(
    kitti_sample_dir: Path, placeholder: Path, placeholder_model: Path
):
    bag = placeholder.parent / "bag"
    kitti_to_bag(kitti_sample_dir, bag)
    out = placeholder.parent / "from_bag"
    tool_stdout(main, str(bag), "--out", str(out), *placeholder_options(placeholder_model))
    from_bag, from_folder = metrics(out), metrics(placeholder)
    assert from_bag["source"] != from_folder["source"]
    assert from_bag["summary"] == from_folder["summary"]
    assert from_bag["windows"] == from_folder["windows"]


def test_windows_across_a_pause_are_not_evaluated(
    kitti_sample_dir: Path, tmp_path: Path, evaluated
):
    """The sample twice, 4 s apart: the two runs are windows, none of the nine spanning both."""
    copy = paused_sample(kitti_sample_dir, tmp_path / "paused")
    out = tmp_path / "out"
    tool_stdout(main, str(copy), "--out", str(out), "--methods", "repeat_last", "--workers", "2")
    windows = metrics(out)["windows"]
    assert [w["scans"] for w in windows] == [list(range(10)), list(range(10, 20))]
    expected = metrics(evaluated[0])["windows"][0]["methods"]["repeat_last"]
    assert [w["methods"]["repeat_last"] for w in windows] == [expected, expected]


def test_bad_source_is_one_line_and_exit_2(tmp_path: Path):
    missing = tmp_path / "no_such_sequence"
    result = subprocess.run(
        [sys.executable, "-m", "pcpnet_ros.cli.evaluate", str(missing), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 2
    assert result.stdout == ""
    (line,) = result.stderr.splitlines()
    assert line.startswith("evaluate: error: ") and str(missing) in line


def test_a_negative_standing_step_is_one_line_and_exit_2(tmp_path: Path):
    command = [sys.executable, "-m", "pcpnet_ros.cli.evaluate", "sim:seed=1,scans=10"]
    command += ["--out", str(tmp_path), "--standing-step", "-0.5"]
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    assert result.returncode == 2 and result.stdout == ""
    (line,) = result.stderr.splitlines()
    assert line == "evaluate: error: --standing-step -0.5: must be >= 0 metres"
    assert not any(tmp_path.iterdir())  # refused before anything was written


def test_the_command_line_does_not_load_ros():
    """Offline evaluation needs no ROS: the tool imports rclpy only for --live."""
    loaded = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys, pcpnet_ros.cli.evaluate; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'sensor_msgs')))",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert loaded.stdout == "[]\n"
