"""`benchmark` runs each section and prints every figure with its baseline (no timing asserts:
the numbers belong in notes, not in pass/fail)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

from pcpnet_ros import precision
from pcpnet_ros.cli import benchmark
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.model.runtime import default_model_path, read_metadata
from pcpnet_ros.precision import cpu_bf16_supported
from pcpnet_ros.training.pcpnet.lightning import hyper_parameters

from model_presets import TINY
from tool_output import tool_stdout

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
    assert _figure(output, "decode PointCloud2 x,y,z, per-field copies (baseline)") > 0
    # the zero-copy view may take under 0.01 ms: its row must carry its ratio to the copies
    view = re.escape("decode PointCloud2 x,y,z, read_xyz (view)")
    assert re.search(view + r" .*\d+\.\d+ ms .*\d+\.\d+x faster than baseline", output), output
    assert _figure(output, "chamfer_distance exact") > 0


@pytest.fixture(scope="module")
def node_section(kitti_sample_dir: Path, range_semantic_model: Path) -> str:
    """`benchmark node --semantic-model` on one window: every row of the node section (both
    cloud runs, both semantic encodings, KISS-ICP and the prior) from one benchmark."""
    arguments = ["node", "--source", str(kitti_sample_dir), "--windows", "1"]
    return tool_stdout(benchmark.main, *arguments, "--semantic-model", str(range_semantic_model))


def test_node_section_prints_latency_minus_model(node_section: str):
    output = node_section
    assert _figure(output, "clouds                   end-to-end minus model") > 0
    assert _figure(output, "clouds + range images    end-to-end minus model") > 0
    assert "node in its own process" in output
    assert _figure(output, "voxel 1.0 m: median") > 0
    prior = read_metadata(default_model_path()).prior  # the default's: rigid or moving world
    assert _figure(output, f"prior {prior} (F = 5, 12 windows") > 0  # 2 plays x 6 windows
    for threads in (1, 2):  # one thread, and the node's two, interleaved
        assert f"poses) on {threads} thread(s): median" in output
    assert _figure(output, "odometry + prior (2 threads), voxel 1.5 m:") > 0
    # a smooth real drive: KISS-ICP's guesses hold, so its windows are predicted at a guess
    held = re.search(r"predicted before its registration \((\d+) of 12 windows", output)
    assert held and int(held.group(1)) > 0, output
    assert _figure(output, "guess held): projection") > 0
    assert _figure(output, "its older scan rendered ahead,") > 0


def test_node_section_with_a_semantic_model_times_every_output(node_section: str):
    output = node_section
    assert "semantic outputs: not measured" not in output
    for encoding in ("32FC", "8UC"):  # the probability images as float32 and as 8-bit
        label = f"every output + semantics ({encoding}<C>) end-to-end minus both networks"
        assert _figure(output, label) > 0
    assert re.search(r"semantic network \d+\.\d+ ms, labelling \d+\.\d+ ms in all", output)


def test_node_section_across_processes_compares_fast_dds_defaults_with_the_profile(
    kitti_sample_dir: Path,
):
    # 10 scans: 6 windows, the first of which reaches an idle node in every run
    arguments = ["node", "--processes", "--source", str(kitti_sample_dir), "--scans", "10"]
    output = tool_stdout(benchmark.main, *arguments, "--runs", "defaults,profile,packaged")
    rows = {label: re.search(label + r"\s+scans received\s+(\d+)/(\d+)", output)
            for label in ("Fast DDS defaults", "shipped profile")}  # fmt: skip
    assert all(rows.values()), output
    received, sent = map(int, rows["shipped profile"].groups())
    # how many arrive depends on the machine; with the profile, the first window's do
    assert sent == 10 and 5 <= received <= sent, output
    predicted = re.findall(r"windows predicted\s+(\d+)/(\d+) formed \(6 in the stream", output)
    assert len(predicted) == 3 and int(predicted[1][0]) >= 1, output  # the profile's run
    assert all(int(p) <= int(formed) <= 6 for p, formed in predicted), output
    assert "default PCPNet" not in output  # the run left out
    assert "CPU " in output and "t+5" in output
    # the packaged models (semantics on), every output subscribed: clouds and label images
    packaged = re.search(r"packaged models\s+scans received\s+(\d+)/10", output)
    assert packaged, output
    labelled = re.search(r"label images t\+1\s+(\d+) .*skipped by the labeller\s+(\d+)", output)
    assert labelled, output
    assert int(labelled.group(1)) >= 1, output  # the labeller ran, however slowly


MODEL = ["model", "--repeats", "1", "--eager-repeats", "1"]


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint of the seeded random TINY network (16 x 128 pixels), as train writes one:
    the model section's rows for a network that runs in milliseconds."""
    torch.manual_seed(0)
    training = {"lr": 1e-3, "gamma": 0.99, "epochs": 1, "batch_size": 1, "accumulate": 1,
                "chamfer_weight": 0.0}  # fmt: skip
    content = {"state_dict": PCPNet(TINY).state_dict(),
               "hyper_parameters": hyper_parameters(TINY, training)}  # fmt: skip
    path = tmp_path_factory.mktemp("checkpoint") / "tiny.ckpt"
    torch.save(content, path)
    return path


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
    tiny_checkpoint: Path, monkeypatch: pytest.MonkeyPatch
):
    """An AVX2-only CPU (simulated through the capability check the runtime asks): the fp32
    timings, and the refusal instead of bf16's."""
    monkeypatch.setattr(precision, "cpu_bf16_supported", lambda: False)
    output = tool_stdout(benchmark.main, *MODEL, "--checkpoint", str(tiny_checkpoint))
    assert "PCPNet [4], batch 1, 5 x 16 x 128" in output  # the checkpoint's network
    assert _timed(output, "eager (reference-style) fp32") and _timed(output, "exported fp32")
    assert re.search(r"speed-up exported fp32 vs eager: \d+\.\d+x", output)
    assert "reduced precision not run: precision 'bf16' needs a CPU with AVX-512" in output
    assert not _timed(output, "exported bf16") and "mask agreement" not in output


def test_model_section_prints_the_fp16_refusal_on_cpu(tiny_checkpoint: Path, tmp_path: Path):
    report = tmp_path / "model.json"
    arguments = [*MODEL, "--checkpoint", str(tiny_checkpoint), "--precision", "fp16"]
    output = tool_stdout(benchmark.main, *arguments, "--json", str(report))
    refusal = "precision 'fp16' needs a CUDA device; use 'bf16' on CPU"
    assert f"reduced precision not run: {refusal}" in output
    written = json.loads(report.read_text())["model"]
    assert written["reduced_refusal"] == refusal and written["reduced_mask_agreement"] is None


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device (refusal tested above)")
def test_model_section_times_fp16_on_cuda(capsys: pytest.CaptureFixture[str]):
    assert benchmark.main([*MODEL, "--config", "small", "--device", "cuda"]) == 0
    output = capsys.readouterr().out
    assert _timed(output, "exported fp16") and "mask agreement" in output, output


def test_evaluate_section_prints_time_per_window_per_method(tiny_dense_model: Path):
    # one window of a ten-scan drive at the tiny model's 16 x 128 pixels
    arguments = ["evaluate", "--source", "sim:seed=0,scans=10", "--windows", "1"]
    output = tool_stdout(benchmark.main, *arguments, "--model", str(tiny_dense_model))
    assert re.search(r"time per window .*model \d+\.\d+ \+ \d+\.\d+ s", output), output
    assert "repeat_last" in output and "constant_velocity" in output


def test_semantics_section_prints_eager_and_exported(
    shared_dir: Path, capsys: pytest.CaptureFixture[str]
):
    directory = shared_dir / "fixtures" / "rangenet_squeezesegV2_range_random"
    arguments = ["semantics", str(directory), "--batch", "2", "--repeats", "1", "--warmups", "0"]
    assert benchmark.main(arguments) == 0
    output = capsys.readouterr().out
    assert "median of 1 after 0 warm-up runs" in output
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
