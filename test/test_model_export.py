"""TorchScript export: parity with the reference fixture, metadata, loading with torch alone,
runtime devices and precisions, and the packaged placeholder."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from pcpnet_ros import precision
from pcpnet_ros.cli import export_model as export_cli
from pcpnet_ros.evaluation.windows import EvaluationWindow
from pcpnet_ros.model import export
from pcpnet_ros.model.checkpoint import load_model
from pcpnet_ros.model.config import DEFAULT, SMALL, PCPNetConfig
from pcpnet_ros.model.export import build_inference_module, sample_input
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.model.runtime import (
    ModelError,
    ModelMetadata,
    ModelRuntime,
    default_model_path,
    read_metadata,
    verdict_refusal,
)
from pcpnet_ros.precision import cpu_bf16_supported
from pcpnet_ros.predictor import model_predictor
from pcpnet_ros.range_image import KITTI_HDL64, SensorGeometry

from model_presets import TINY
from tool_output import tool_stdout

TOLERANCE = 1e-4

NO_CPU_BF16 = "precision 'bf16' needs a CPU with AVX-512 (BF16/AMX for speed)"
"""The runtime's refusal, and the export's recorded reason, where the CPU lacks bf16."""

needs_cpu_bf16 = pytest.mark.skipif(
    not cpu_bf16_supported(), reason="this CPU has no bf16 (its refusal is tested below)"
)
needs_cuda = pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device (fp16's refusal is tested below)"
)


@pytest.fixture
def without_cpu_bf16(monkeypatch: pytest.MonkeyPatch) -> None:
    """This CPU as one without bf16 (an AVX2-only CPU such as AMD Zen 3), through the
    capability check that the runtime and the export ask."""
    monkeypatch.setattr(precision, "cpu_bf16_supported", lambda: False)


@pytest.fixture(scope="module")
def fixture_io(shared_dir: Path) -> dict[str, np.ndarray]:
    with np.load(shared_dir / "fixtures/pcpnet_official_small_io.npz") as archive:
        return {key: archive[key] for key in archive.files}


@pytest.fixture(scope="module")
def small_export(shared_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The small fixture checkpoint exported with the console script, and what it printed."""
    out = tmp_path_factory.mktemp("export") / "small.pt"
    checkpoint = shared_dir / "fixtures/pcpnet_official_small.ckpt"
    check = shared_dir / "fixtures/pcpnet_official_small_io.npz"
    printed = tool_stdout(
        export_cli.main, str(checkpoint), "--out", str(out), "--check-input", str(check)
    )
    return out, printed


def test_export_prints_progress_and_parity(small_export: tuple[Path, str]) -> None:
    _, printed = small_export
    assert "[1/4]" in printed
    assert "[4/4]" in printed
    assert "parity self-check" in printed.splitlines()[-1]


def test_export_reproduces_fixture(
    small_export: tuple[Path, str], fixture_io: dict[str, np.ndarray]
) -> None:
    module = torch.jit.load(str(small_export[0]), map_location="cpu")
    past = torch.from_numpy(fixture_io["past_range"])[None, None]
    with torch.inference_mode():
        predicted, mask_logits = module(past)
    assert predicted.shape == mask_logits.shape == (1, 5, 64, 2048)
    assert predicted.dtype == mask_logits.dtype == torch.float32
    assert np.abs(predicted[0].numpy() - fixture_io["rv"]).max() <= TOLERANCE
    assert np.abs(mask_logits[0].numpy() - fixture_io["mask_logits"]).max() <= TOLERANCE


def test_eager_model_reproduces_fixture(
    shared_dir: Path, fixture_io: dict[str, np.ndarray]
) -> None:
    model, _ = load_model(shared_dir / "fixtures/pcpnet_official_small.ckpt")
    with torch.inference_mode():
        predicted, mask_logits = model(torch.from_numpy(fixture_io["past_range"])[None, None])
    assert np.abs(predicted[0].numpy() - fixture_io["rv"]).max() <= TOLERANCE
    assert np.abs(mask_logits[0].numpy() - fixture_io["mask_logits"]).max() <= TOLERANCE


def test_metadata(small_export: tuple[Path, str]) -> None:
    metadata = read_metadata(small_export[0])
    assert metadata.geometry == KITTI_HDL64
    assert (metadata.past_steps, metadata.future_steps, metadata.mask_threshold) == (5, 5, 0.5)
    assert PCPNetConfig.from_dict(metadata.config) == SMALL
    assert metadata.weights["source"] == "checkpoint"
    assert metadata.weights["file"] == "pcpnet_official_small.ckpt"
    assert len(metadata.weights["sha256"]) == 64
    assert metadata.weights["trained"] is True
    assert not metadata.is_placeholder
    assert metadata.export["parity"]["max_abs_range"] <= TOLERANCE
    # the raw JSON, as any consumer (not only pcpnet_ros) reads it from the archive
    raw = json.loads(metadata.to_json())
    assert raw["min_range"] == 1.0
    assert raw["max_range"] == 85.0
    assert raw["input"]["shape"] == ["B", 1, 5, 64, 2048]
    assert ModelMetadata.from_json(metadata.to_json()) == metadata


def test_fresh_process_with_torch_alone(
    small_export: tuple[Path, str], fixture_io: dict[str, np.ndarray], tmp_path: Path
) -> None:
    """A fresh, isolated interpreter that imports nothing but torch loads the file, reads its
    metadata and reproduces the fixture."""
    tensors = tmp_path / "io.pt"
    torch.save({key: torch.from_numpy(value) for key, value in fixture_io.items()}, tensors)
    script = textwrap.dedent(
        f"""
        import json, sys
        import torch
        extra = {{"pcpnet.json": ""}}
        module = torch.jit.load({str(small_export[0])!r}, map_location="cpu", _extra_files=extra)
        meta = json.loads(extra["pcpnet.json"])
        io = torch.load({str(tensors)!r}, weights_only=True)
        with torch.inference_mode():
            rv, mask_logits = module(io["past_range"][None, None])
        print(json.dumps({{
            "range_error": float((rv[0] - io["rv"]).abs().max()),
            "mask_error": float((mask_logits[0] - io["mask_logits"]).abs().max()),
            "height": meta["geometry"]["height"],
            "pcpnet_ros_imported": any(m.startswith("pcpnet_ros") for m in sys.modules),
        }}))
        """
    )
    result = subprocess.run(
        [sys.executable, "-I", "-c", script],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["range_error"] <= TOLERANCE
    assert report["mask_error"] <= TOLERANCE
    assert report["height"] == 64
    assert not report["pcpnet_ros_imported"]


def test_any_batch_size(small_export: tuple[Path, str], fixture_io: dict[str, np.ndarray]) -> None:
    runtime = ModelRuntime(small_export[0])
    past = torch.from_numpy(fixture_io["past_range"])[None, None]
    batch = torch.cat((past, past.flip(-1)), dim=0)
    predicted, mask_logits = runtime.forward(batch)
    assert predicted.shape == (2, 5, 64, 2048)
    one, one_mask = runtime.forward(past.flip(-1))
    torch.testing.assert_close(predicted[1], one[0], atol=TOLERANCE, rtol=0)
    torch.testing.assert_close(mask_logits[1], one_mask[0], atol=TOLERANCE, rtol=0)


def test_plain_conv3d_path(
    small_export: tuple[Path, str], fixture_io: dict[str, np.ndarray]
) -> None:
    """The path of devices other than the CPU (conv3d on channels-last views instead of direct
    oneDNN calls; also taken by torch builds without oneDNN), checked on the CPU."""
    module = torch.jit.load(str(small_export[0]), map_location="cpu")
    switched = 0
    for submodule in module.modules():
        if hasattr(submodule, "onednn"):
            submodule.onednn = False
            switched += 1
    assert switched > 0
    with torch.inference_mode():
        predicted, mask_logits = module(torch.from_numpy(fixture_io["past_range"])[None, None])
    assert np.abs(predicted[0].numpy() - fixture_io["rv"]).max() <= TOLERANCE
    assert np.abs(mask_logits[0].numpy() - fixture_io["mask_logits"]).max() <= TOLERANCE


def test_runtime_predict_fp32(
    small_export: tuple[Path, str], fixture_io: dict[str, np.ndarray]
) -> None:
    runtime = ModelRuntime(small_export[0])
    assert (runtime.device, runtime.precision) == ("cpu", "fp32")
    predicted, mask_logits = runtime.predict(fixture_io["past_range"])
    assert predicted.dtype == mask_logits.dtype == np.float32
    assert np.abs(predicted - fixture_io["rv"]).max() <= TOLERANCE
    assert np.abs(mask_logits - fixture_io["mask_logits"]).max() <= TOLERANCE
    with pytest.raises(ModelError, match=r"\(5, 64, 2048\)"):
        runtime.predict(fixture_io["past_range"][:4])


@needs_cpu_bf16
def test_runtime_bf16_where_the_cpu_runs_it(
    small_export: tuple[Path, str], fixture_io: dict[str, np.ndarray]
) -> None:
    runtime = ModelRuntime(small_export[0], precision="bf16")
    predicted, mask_logits = runtime.predict(fixture_io["past_range"])
    assert predicted.dtype == np.float32
    assert np.median(np.abs(predicted - fixture_io["rv"])) <= 0.02
    agreement = ((mask_logits >= 0) == (fixture_io["mask_logits"] >= 0)).mean()
    assert agreement >= 0.995


@pytest.mark.usefixtures("without_cpu_bf16")
def test_runtime_refuses_bf16_where_the_cpu_lacks_it(small_export: tuple[Path, str]) -> None:
    with pytest.raises(ModelError, match=re.escape(NO_CPU_BF16)):
        ModelRuntime(small_export[0], precision="bf16")
    assert ModelRuntime(small_export[0]).precision == "fp32"


def test_export_records_each_reduced_precision_or_why_it_was_not_measured(
    small_export: tuple[Path, str],
) -> None:
    """On this machine: bf16 measured where the CPU runs it (else the CPU's reason), fp16
    where CUDA exists (else that there was none)."""
    verdicts = read_metadata(small_export[0]).export["reduced_precision"]
    assert sorted(verdicts) == ["bf16", "fp16"]
    bf16, fp16 = verdicts["bf16"], verdicts["fp16"]
    assert bf16["measured"] is cpu_bf16_supported()
    if not bf16["measured"]:
        assert bf16 == {"measured": False, "reason": NO_CPU_BF16}
    assert fp16["measured"] is torch.cuda.is_available()
    if not fp16["measured"]:
        assert fp16 == {
            "measured": False,
            "reason": "precision 'fp16' runs on CUDA and this machine had no CUDA device",
        }
    _, printed = small_export
    for name, verdict in verdicts.items():
        assert (f"{name} not measured: " in printed) is not verdict["measured"]


@pytest.mark.usefixtures("without_cpu_bf16")
def test_export_without_cpu_bf16_records_the_reason_and_the_runtime_refuses(
    tmp_path: Path,
) -> None:
    torch.manual_seed(0)
    logged: list[str] = []
    out = tmp_path / "tiny.pt"
    export.export_model(PCPNet(TINY).eval(), {"source": "test"}, out, log=logged.append)
    verdict = read_metadata(out).export["reduced_precision"]["bf16"]
    assert verdict == {"measured": False, "reason": NO_CPU_BF16}
    assert f"      bf16 not measured: {NO_CPU_BF16}" in logged
    assert verdict_refusal(read_metadata(out), "bf16") is None  # no verdict to refuse on
    with pytest.raises(ModelError, match=re.escape(NO_CPU_BF16)):
        ModelRuntime(out, precision="bf16")


@needs_cuda
def test_fp16_verdict_and_runtime_where_cuda_exists(
    small_export: tuple[Path, str], fixture_io: dict[str, np.ndarray]
) -> None:
    verdict = read_metadata(small_export[0]).export["reduced_precision"]["fp16"]
    assert verdict["measured"] and verdict["device"] == "cuda"
    assert verdict["accepted"] is (
        verdict["median_abs_range"] <= 0.02 and verdict["mask_agreement"] >= 0.995
    )
    runtime = ModelRuntime(small_export[0], device="cuda", precision="fp16")
    predicted, _ = runtime.predict(fixture_io["past_range"])
    assert np.median(np.abs(predicted - fixture_io["rv"])) <= 0.02


def test_fp16_is_refused_on_cpu_and_cuda_without_a_gpu(small_export: tuple[Path, str]) -> None:
    with pytest.raises(ModelError, match="precision 'fp16' needs a CUDA device; use 'bf16'"):
        ModelRuntime(small_export[0], precision="fp16")
    if not torch.cuda.is_available():
        with pytest.raises(ModelError, match="CUDA is not available"):
            ModelRuntime(small_export[0], device="cuda", precision="fp16")


def test_verdicts_of_every_metadata_format(small_export: tuple[Path, str]) -> None:
    """Refused only for a measured verdict outside the limits; the packaged model's older
    verdicts (no "measured" field) read as measured."""
    metadata = read_metadata(small_export[0])
    measured = {"median_abs_range": 0.036, "mask_agreement": 0.9875}

    def refusal(verdict: dict[str, object]) -> str | None:
        export = {**metadata.export, "reduced_precision": {"bf16": verdict}}
        return verdict_refusal(dataclasses.replace(metadata, export=export), "bf16")

    assert refusal({**measured, "accepted": True}) is None
    assert refusal({"measured": False, "reason": NO_CPU_BF16}) is None
    refused = {**measured, "accepted": False}
    for verdict in (refused, {**refused, "measured": True}):
        assert refusal(verdict) == (
            "precision 'bf16' is refused for this model: at export it differed from fp32 by "
            "0.036 m in median range (limit 0.02 m) and agreed on 98.75 % of the mask (limit "
            "99.5 %); use 'fp32'"
        )
    assert verdict_refusal(dataclasses.replace(metadata, export={}), "bf16") is None


def test_runtime_rejects_bad_device_and_precision(small_export: tuple[Path, str]) -> None:
    path = small_export[0]
    with pytest.raises(ModelError, match="precision must be"):
        ModelRuntime(path, precision="int8")
    with pytest.raises(ModelError, match="device must be"):
        ModelRuntime(path, device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ModelError, match="CUDA is not available"):
            ModelRuntime(path, device="cuda:0")


def test_not_a_model_file(tmp_path: Path) -> None:
    text = tmp_path / "model.pt"
    text.write_text("not a model")
    with pytest.raises(ModelError, match="not a TorchScript model file"):
        read_metadata(text)
    with pytest.raises(ModelError, match="no such model file"):
        ModelRuntime(tmp_path / "missing.pt")
    scripted = tmp_path / "other.pt"
    torch.jit.save(torch.jit.script(torch.nn.ReLU()), str(scripted))
    with pytest.raises(ModelError, match=r"no pcpnet\.json"):
        ModelRuntime(scripted)
    with pytest.raises(ModelError, match="not valid JSON"):
        ModelMetadata.from_json("{")


def test_default_model_is_packaged_trained_and_predicts_real_scans(
    real_window: EvaluationWindow,
) -> None:
    """The packaged default is trained, conditioned on ego-motion (around the moving world),
    small enough to ship, and predicts clouds (not empty masks) from the real sample's scans
    and their KISS-ICP poses."""
    path = default_model_path()
    assert path.name == "pcpnet_default.pt"
    assert path.stat().st_size < 25_000_000
    metadata = read_metadata(path)
    assert not metadata.is_placeholder
    assert metadata.weights["trained"] is True
    assert metadata.geometry == KITTI_HDL64
    assert metadata.ego_motion and metadata.prior == "moving_world"
    past = real_window.past
    predictor = model_predictor(ModelRuntime(path))
    assert predictor.prior_name == "moving_world"
    prediction = predictor.predict_window(past)
    assert prediction.range.shape == (5, 64, 2048)
    kept = prediction.mask.mean(axis=(1, 2))
    observed = (past.ranges[-1] > 0).mean()
    assert np.all(kept > 0.5 * observed)  # most of the scan survives every step
    ranges = prediction.range[prediction.mask]
    assert np.isfinite(ranges).all() and ranges.min() >= KITTI_HDL64.min_range


STANDING = "sim:seed=161,scans=60"
"""A drive standing at a light until scan 19, never trained on."""


def test_default_model_predicts_a_standing_car_standing() -> None:
    """Issue 17's bound on a drive standing at a light (never trained on): the default's mean
    Chamfer distance within 10 % of repeat-last's, the right answer there up to the sensor's
    noise and dropouts. Met by the standing rule (the poses' last step below STANDING_STEP:
    the newest scan repeated); the network alone scores 1.4-1.8x repeat-last there (README)."""
    from pcpnet_ros.evaluation import EvaluationConfig, evaluate
    from pcpnet_ros.sources import open_source

    config = EvaluationConfig(default_model_path(), methods=("model", "repeat_last"))
    with open_source(STANDING) as source:  # the first 4 windows: scans 0-12
        evaluation = evaluate(source, config, max_windows=4)
        assert all(np.allclose(source[n].pose, np.eye(4), atol=1e-6) for n in range(13))
    windows = len(evaluation.windows)
    assert windows == 4

    def mean(method: str) -> float:
        values = [
            value
            for window in evaluation.windows
            for value in window.methods[method].values["chamfer"]
            if value is not None
        ]
        assert len(values) == 5 * windows  # every step of every window scored
        return float(np.mean(values))

    model, repeat_last = mean("model"), mean("repeat_last")
    assert model <= 1.10 * repeat_last, (model, repeat_last)


@needs_cpu_bf16
def test_default_model_runs_bf16_as_its_export_verdict_says() -> None:
    """The default's bf16 verdict, where its export measured one (on a bf16 CPU, on the real
    sample's window and prior): the runtime runs bf16 where it was accepted and refuses it where
    not; a default exported on a CPU without bf16 has none, and runs it."""
    verdict = read_metadata(default_model_path()).export["reduced_precision"]["bf16"]
    if not verdict["measured"]:  # exported on a CPU without bf16: run, without a verdict
        assert "AVX-512" in verdict["reason"]
        assert ModelRuntime(default_model_path(), precision="bf16").precision == "bf16"
        return
    assert verdict["device"] == "cpu"
    if verdict["accepted"]:
        assert ModelRuntime(default_model_path(), precision="bf16").precision == "bf16"
    else:
        with pytest.raises(ModelError, match="precision 'bf16' is refused for this model"):
            ModelRuntime(default_model_path(), precision="bf16")


@pytest.mark.usefixtures("without_cpu_bf16")
def test_default_model_bf16_is_refused_for_the_cpu_where_it_lacks_bf16() -> None:
    with pytest.raises(ModelError, match=re.escape(NO_CPU_BF16)):
        ModelRuntime(default_model_path(), precision="bf16")


@needs_cpu_bf16
def test_reduced_precision_keeps_the_full_resolution_block_fp32_and_is_measured_at_export(
    small_export: tuple[Path, str],
) -> None:
    metadata = read_metadata(small_export[0])
    verdict = metadata.export["reduced_precision"]["bf16"]
    assert verdict["measured"] and verdict["device"] == "cpu"
    assert verdict["accepted"] and verdict["median_abs_range"] <= 0.02
    runtime = ModelRuntime(small_export[0], precision="bf16")
    blocks = list(runtime.module.body.ups.children())
    assert [block.dtype_marker.dtype for block in blocks] == [torch.bfloat16, torch.float32]


def test_placeholder_export_is_reproducible_and_untrained(
    tmp_path: Path, placeholder_model: Path
) -> None:
    """`export_model --random small --seed 0` (the tests' tiny model) regenerates the same
    weights and marks them untrained."""
    out = tmp_path / "placeholder.pt"
    assert export_cli.main(["--random", "small", "--seed", "0", "--out", str(out)]) == 0
    first = torch.jit.load(str(placeholder_model)).state_dict()
    again = torch.jit.load(str(out)).state_dict()
    assert first.keys() == again.keys()
    assert all(torch.equal(first[key], again[key]) for key in first)
    metadata = read_metadata(out)
    assert metadata.is_placeholder
    assert metadata.weights == {"source": "random", "preset": "small", "seed": 0, "trained": False}


def test_export_cli_reports_bad_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"nonsense")
    assert export_cli.main([str(bad), "--out", str(tmp_path / "x.pt")]) == 2
    assert "not a PyTorch checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def test_parity_beyond_tolerance_falls_back_to_float64(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Beyond PARITY_TOLERANCE the export is judged against a float64 evaluation: accepted when
    its error is of the eager fp32 model's order, refused (no file) when not."""
    torch.manual_seed(0)
    model = PCPNet(TINY).eval()
    monkeypatch.setattr(export, "PARITY_TOLERANCE", 0.0)
    result = export.export_model(model, {"source": "test"}, tmp_path / "ok.pt", log=lambda _: None)
    errors = result.metadata.export["parity"]["float64"]
    assert errors["exported_range"] <= 2 * errors["eager_range"] + 1e-6
    monkeypatch.setattr(export, "ROUNDING_MARGIN", -1.0)
    with pytest.raises(ModelError, match="more than"):
        export.export_model(model, {"source": "test"}, tmp_path / "bad.pt", log=lambda _: None)
    assert not (tmp_path / "bad.pt").exists()


@pytest.mark.parametrize("circular", [True, False])
def test_export_without_skips_matches_eager(circular: bool) -> None:
    """Up blocks without a skip connection, and zero instead of circular padding."""
    config = dataclasses.replace(
        TINY,
        channels=(4, 8),
        circular_padding=circular,
        geometry=SensorGeometry(32, 512, 3.0, -25.0, 1.0, 85.0),
    )
    torch.manual_seed(0)
    model = PCPNet(config).eval()
    past = sample_input(config).expand(2, -1, -1, -1, -1)
    with torch.inference_mode():
        eager = model(past)
        fast = build_inference_module(model)(past)
    assert float((fast[0] - eager[0]).abs().max()) <= TOLERANCE
    assert float((fast[1] - eager[1]).abs().max()) <= TOLERANCE


def test_default_size_export_matches_eager() -> None:
    """The rewrites at the published size (other channel counts, other oneDNN kernels)."""
    torch.manual_seed(1)
    model = PCPNet(DEFAULT).eval()
    exported = build_inference_module(model)
    past = sample_input(DEFAULT)
    with torch.inference_mode():
        eager = model(past)
        fast = exported(past)
    assert float((fast[0] - eager[0]).abs().max()) <= TOLERANCE
    assert float((fast[1] - eager[1]).abs().max()) <= TOLERANCE
