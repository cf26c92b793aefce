"""`benchmark` runs each section and prints every figure with its baseline (no timing asserts:
the numbers belong in notes, not in pass/fail)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from pcpnet_ros import precision
from pcpnet_ros.cli import benchmark, export_model
from pcpnet_ros.precision import cpu_bf16_supported

NUMBER = r"(\d+\.\d+) ms"


def _figure(output: str, label: str) -> float:
    match = re.search(re.escape(label) + r".*?" + NUMBER, output)
    assert match, f"{label!r} missing from:\n{output}"
    return float(match.group(1))


def test_core_section_prints_projection_decode_and_chamfer(
    shared_dir: Path, capsys: pytest.CaptureFixture[str]
):
    kitti = shared_dir / "data" / "kitti_sample"
    assert benchmark.main(["core", "--kitti", str(kitti), "--repeats", "3"]) == 0
    output = capsys.readouterr().out
    assert "scan: 124668 points" in output
    assert _figure(output, "projection, reference argsort (baseline)") > 0
    assert _figure(output, "projection, pcpnet_ros.range_image.project") > 0
    assert "faster than baseline" in output
    assert _figure(output, "decode PointCloud2 x,y,z, read_xyz (view)") >= 0
    assert _figure(output, "chamfer_distance exact") > 0


def test_node_section_prints_latency_minus_model(
    shared_dir: Path, capsys: pytest.CaptureFixture[str]
):
    kitti = shared_dir / "data" / "kitti_sample"
    assert benchmark.main(["node", "--kitti", str(kitti), "--windows", "2"]) == 0
    output = capsys.readouterr().out
    assert _figure(output, "clouds                   end-to-end minus model") > 0
    assert _figure(output, "clouds + range images    end-to-end minus model") > 0
    assert "node in its own process" in output
    assert _figure(output, "voxel 1.0 m: median") > 0
    assert _figure(output, "rigid-world prior (F = 5, 12 windows") > 0  # 2 plays x 6 windows
    assert _figure(output, "odometry + prior, voxel 1.5 m:") > 0


def test_node_section_with_a_semantic_model_times_every_output(
    shared_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    fixture = shared_dir / "fixtures" / "rangenet_squeezesegV2_range_random"
    semantic = tmp_path / "semantic.pt"
    assert export_model.main(["--rangenet", str(fixture), "--out", str(semantic)]) == 0
    kitti = shared_dir / "data" / "kitti_sample"
    arguments = ["node", "--kitti", str(kitti), "--windows", "1", "--semantic-model", str(semantic)]
    assert benchmark.main(arguments) == 0
    output = capsys.readouterr().out
    for encoding in ("32FC", "8UC"):  # the probability images as float32 and as 8-bit
        label = f"every output + semantics ({encoding}<C>) end-to-end minus both networks"
        assert _figure(output, label) > 0
    assert re.search(r"semantic network \d+\.\d+ ms, labelling \d+\.\d+ ms in all", output)


def test_node_section_across_processes_compares_fast_dds_defaults_with_the_profile(
    shared_dir: Path, capsys: pytest.CaptureFixture[str]
):
    sequence = shared_dir / "data" / "kitti_sample" / "sequences" / "91"
    arguments = ["node", "--processes", "--source", str(sequence), "--scans", "20"]
    assert benchmark.main(arguments) == 0
    output = capsys.readouterr().out
    rows = {label: re.search(label + r"\s+scans received\s+(\d+)/(\d+)", output)
            for label in ("Fast DDS defaults", "shipped profile")}  # fmt: skip
    assert all(rows.values()), output
    received, sent = map(int, rows["shipped profile"].groups())
    assert sent == 20 and received <= sent, output  # how many arrive depends on the machine
    assert re.search(r"windows predicted\s+\d+/16 dropped\s+\d+", output), output
    assert "CPU " in output and "t+5" in output
    # the packaged models (semantics on), every output subscribed: clouds and label images
    packaged = re.search(r"packaged models\s+scans received\s+(\d+)/20", output)
    assert packaged, output
    labelled = re.search(r"label images t\+1\s+(\d+) .*skipped by the labeller\s+(\d+)", output)
    assert labelled, output
    assert int(labelled.group(1)) >= 1, output  # the labeller ran, however slowly


MODEL = ["model", "--repeats", "1", "--eager-repeats", "1"]


def _timed(output: str, label: str) -> bool:
    return re.search(re.escape(label) + r"\s+\d+\.\d+ s", output) is not None


@pytest.mark.skipif(not cpu_bf16_supported(), reason="this CPU has no bf16 (refusal tested below)")
def test_model_section_times_bf16_where_the_cpu_runs_it(capsys: pytest.CaptureFixture[str]):
    assert benchmark.main([*MODEL, "--config", "small"]) == 0
    output = capsys.readouterr().out
    for label in ("eager (reference-style) fp32", "exported fp32", "exported bf16"):
        assert _timed(output, label), output
    assert re.search(r"speed-up exported fp32 vs eager: \d+\.\d+x", output)
    assert re.search(r"speed-up bf16 vs eager: \d+\.\d+x, vs exported fp32: \d+\.\d+x", output)
    assert re.search(r"exported fp32 vs eager, max abs: range \S+ m", output)
    assert re.search(r"median \|range diff\| \d+\.\d+ m .*mask agreement \d+\.\d+ %", output)
    assert "not run" not in output


def test_model_section_prints_the_bf16_refusal_where_the_cpu_lacks_it(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
):
    """An AVX2-only CPU (simulated through the capability check the runtime asks): the fp32
    timings, and the refusal instead of bf16's."""
    monkeypatch.setattr(precision, "cpu_bf16_supported", lambda: False)
    assert benchmark.main([*MODEL, "--config", "realtime"]) == 0
    output = capsys.readouterr().out
    assert _timed(output, "eager (reference-style) fp32") and _timed(output, "exported fp32")
    assert re.search(r"speed-up exported fp32 vs eager: \d+\.\d+x", output)
    assert "reduced precision not run: precision 'bf16' needs a CPU with AVX-512" in output
    assert not _timed(output, "exported bf16") and "mask agreement" not in output


def test_model_section_prints_the_fp16_refusal_on_cpu(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    report = tmp_path / "model.json"
    arguments = [*MODEL, "--config", "realtime", "--precision", "fp16", "--json", str(report)]
    assert benchmark.main(arguments) == 0
    refusal = "precision 'fp16' needs a CUDA device; use 'bf16' on CPU"
    assert f"reduced precision not run: {refusal}" in capsys.readouterr().out
    written = json.loads(report.read_text())["model"]
    assert written["reduced_refusal"] == refusal and written["reduced_mask_agreement"] is None


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (refusal tested above)")
def test_model_section_times_fp16_on_cuda(capsys: pytest.CaptureFixture[str]):
    assert benchmark.main([*MODEL, "--config", "small", "--device", "cuda"]) == 0
    output = capsys.readouterr().out
    assert _timed(output, "exported fp16") and "mask agreement" in output, output


def test_evaluate_section_prints_time_per_window_per_method(
    visible_model: Path, capsys: pytest.CaptureFixture[str]
):
    arguments = ["evaluate", "--model", str(visible_model), "--windows", "1"]
    assert benchmark.main(arguments) == 0
    output = capsys.readouterr().out
    assert re.search(r"time per window .*model \d+\.\d+ \+ \d+\.\d+ s", output), output
    assert "repeat_last" in output and "constant_velocity" in output


def test_semantics_section_prints_eager_and_exported(
    shared_dir: Path, capsys: pytest.CaptureFixture[str]
):
    directory = shared_dir / "fixtures" / "rangenet_squeezesegV2_range_random"
    arguments = ["semantics", str(directory), "--batch", "2", "--repeats", "1"]
    assert benchmark.main(arguments) == 0
    output = capsys.readouterr().out
    for label in ("eager, batch 1", "eager, batch 2", "exported, batch 2"):
        assert re.search(re.escape(label) + r".*?\d+\.\d+ s", output), output


def test_odometry_section_prints_kiss_icp_step_errors_against_true_poses(
    shared_dir: Path, capsys: pytest.CaptureFixture[str]
):
    assert benchmark.main(["odometry", "sim:seed=7,scans=8"]) == 0
    output = capsys.readouterr().out
    match = re.search(r"sim:seed=7,scans=8: 8 scans, .* step error median (\d+\.\d) mm", output)
    assert match, output
    assert float(match.group(1)) < 500  # millimetres: it registers, however well
    assert "CPU " in output
    sample = str(shared_dir / "data" / "kitti_sample")  # no poses: nothing to compare with
    assert benchmark.main(["odometry", sample]) == 2
    assert "each with a pose of its own" in capsys.readouterr().err
