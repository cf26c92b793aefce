"""`demo`, the README's main job: simulate, bag, node, replay, score against the baselines."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from PIL import Image

from pcpnet_ros.cli import demo


def test_demo_scores_the_node_on_a_simulated_drive(
    fast_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    assert demo.main(["--out", str(tmp_path), "--scans", "12", "--model", str(fast_model)]) == 0
    output = capsys.readouterr().out
    assert "live: the node published 8 windows (0 dropped by the node" in output
    assert "scored the 3 of them with true future scans" in output
    assert len(list((tmp_path / "drive" / "sequences" / "00" / "velodyne").glob("*.bin"))) == 12
    assert (tmp_path / "drive_bag" / "metadata.yaml").is_file()
    header = next(line for line in output.splitlines() if line.startswith("| Metric"))
    assert "Node (live)" in header and "Repeat last" in header and "Constant velocity" in header
    chamfer = next(line for line in output.splitlines() if line.startswith("| Chamfer"))
    assert len(re.findall(r"\d+\.\d{4}", chamfer)) == 3  # the node's predictions are not empty
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["methods"] == ["node", "repeat_last", "constant_velocity"]
    assert len(metrics["windows"]) == 3
    for picture in tmp_path.glob("*.png"):
        assert Image.open(picture).width > 100
    assert {p.name for p in tmp_path.glob("*.png")} >= {"chamfer_per_step.png"}


def test_demo_takes_a_kitti_folder_and_says_when_the_model_is_a_placeholder(
    shared_dir: Path, placeholder_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    sample = shared_dir / "data" / "kitti_sample" / "sequences" / "91"
    arguments = [str(sample), "--out", str(tmp_path), "--model", str(placeholder_model)]
    assert demo.main(arguments) == 0
    output = capsys.readouterr().out
    assert "scored the 1 of them" in output
    assert "UNTRAINED placeholder" in output
    assert (tmp_path / "metrics.md").is_file()


def test_demo_refuses_too_short_a_drive(capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit):
        demo.main(["--scans", "9"])
    assert "at least 10" in capsys.readouterr().err
