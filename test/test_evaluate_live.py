"""`evaluate --live`: the source played into a predictor running in another process; what it
publishes is scored beside the offline model on the same windows, with equal Chamfer distances.
The node may drop windows while busy on a loaded machine: the assertions hold either way."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest

from pcpnet_ros.cli import evaluate
from pcpnet_ros.ros.transport import large_data_profile, profile_environment

from predictor_command import predictor_command


def _predictor(model: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        predictor_command(model, "diagnostics_period:=0.2"),
        env=profile_environment(large_data_profile()),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def test_live_evaluation_equals_the_offline_model_on_the_sample(
    fast_model, kitti_sample_dir, tmp_path, capsys: pytest.CaptureFixture[str]
):
    sequence = kitti_sample_dir
    node = _predictor(fast_model)
    try:
        arguments = [str(sequence), "--out", str(tmp_path), "--live", "--model", str(fast_model),
                     "--methods", "model"]  # fmt: skip
        assert evaluate.main(arguments) == 0
    finally:
        node.terminate()
        node.wait(10)
    output = capsys.readouterr().out
    assert "live: the source's 10 scans hold 6 windows of consecutive scans" in output
    node_line = re.search(
        r"the node predicted (\d+) windows and dropped (\d+) while busy .* (\d+) failed, (\d+) "
        r"never formed", output
    )  # fmt: skip
    assert node_line is not None, output
    predicted, dropped, failed, not_formed = (int(n) for n in node_line.groups())
    assert predicted + dropped + failed + not_formed == 6 and failed == 0
    assert f"{predicted} of its windows came back complete, 0 incomplete\n" in output
    line = next(line for line in output.splitlines() if "its latency: scan arrival" in line)
    latencies = [float(v) for v in re.findall(r"(?:published|t\+5) ([\d.]+) ms", line)]
    leads = [float(v) for v in re.findall(r"lead (-?[\d.]+) ms", line)]
    assert len(latencies) == len(leads) == 2, line
    assert 0 < latencies[0] <= latencies[1]  # t+1 goes out before t+5
    for step, latency, lead in zip((1, 5), latencies, leads, strict=True):
        # the lead is the predicted moment (k scan periods after the scan) minus the latency
        assert lead == pytest.approx(100 * step - latency, abs=0.02), line
    assert "outputs matched no scan" not in output and "twice" not in output
    # the first window reaches an idle node: it is scored whatever the node dropped later
    assert "scored the node on the 1 of its windows" in output
    assert "0 such windows had no prediction" in output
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
