"""`evaluate --live`: the source played into a predictor running in another process; what it
publishes is scored beside the offline model on the same windows, with equal Chamfer distances."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pcpnet_ros.cli import evaluate
from pcpnet_ros.ros.transport import large_data_profile, profile_environment


def _predictor(model: Path) -> subprocess.Popen[bytes]:
    command = [sys.executable, "-m", "pcpnet_ros.ros.predictor_node", "--ros-args",
               "-p", f"model_path:={model}", "-p", "diagnostics_period:=0.2"]  # fmt: skip
    return subprocess.Popen(
        command, env=profile_environment(large_data_profile()), stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip


def test_live_evaluation_equals_the_offline_model_on_the_sample(
    fast_model, shared_dir, tmp_path, capsys: pytest.CaptureFixture[str]
):
    sequence = shared_dir / "data" / "kitti_sample" / "sequences" / "91"
    node = _predictor(fast_model)
    try:
        arguments = [str(sequence), "--out", str(tmp_path), "--live", "--model", str(fast_model),
                     "--methods", "model,repeat_last"]  # fmt: skip
        assert evaluate.main(arguments) == 0
    finally:
        node.terminate()
        node.wait(10)
    output = capsys.readouterr().out
    assert "live: the node published 6 windows (0 dropped by the node, 0 incomplete" in output
    assert "scored the 1 of them" in output and "0 such windows had no prediction" in output
    assert "Node (live)" in output
    (window,) = json.loads((tmp_path / "metrics.json").read_text())["windows"]
    live, offline = window["methods"]["node"], window["methods"]["model"]
    assert all(points > 100_000 for points in live["points"])  # not empty predictions
    assert live["points"] == offline["points"]
    assert live["chamfer"] == offline["chamfer"]
    assert live["chamfer_sampled"] == offline["chamfer_sampled"]


def test_live_evaluation_without_a_node_says_so_in_one_line(shared_dir, tmp_path, capsys):
    sequence = shared_dir / "data" / "kitti_sample" / "sequences" / "91"
    arguments = [str(sequence), "--out", str(tmp_path), "--live", "--input-topic", "/nobody",
                 "--timeout", "3"]  # fmt: skip
    assert evaluate.main(arguments) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "no predictor" in error[0]
