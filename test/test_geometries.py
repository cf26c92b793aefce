"""Any sensor geometry: the transformer branches collapse what the encoder leaves, the published
geometry keeps the authors' schema, other sensors build, train, export and predict, and
`simulate --sensor` writes scans that fit their geometry."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pcpnet_ros.cli import simulate
from pcpnet_ros.model.axial_transformer import branch_strides, split_stride
from pcpnet_ros.model.config import BRANCH_COLLAPSE, DEFAULT, PCPNetConfig
from pcpnet_ros.model.errors import ConfigError
from pcpnet_ros.model.export import export_model, sample_input
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.model.runtime import ModelRuntime, read_metadata
from pcpnet_ros.range_image import PRESETS, SensorGeometry, project
from pcpnet_ros.sim.sensor import SENSORS
from pcpnet_ros.sources.kitti import KittiSequence

NARROW = PCPNetConfig(
    channels=(1, 2, 4),
    skip_if_channel_size=(2, 4),
    transformer_h_layers=1,
    transformer_w_layers=1,
    feedforward=16,
)
"""Two encoder DownBlocks as published (so the branches see the real bottleneck), 1-4 channels."""


def _strides(model: PCPNet, branch: str) -> list[tuple[int, ...]]:
    blocks = getattr(model, f"Transformer_{branch}").downs()
    return [tuple(block.conv1.conv.stride[1:]) for block in blocks]


def test_split_stride_is_the_references_at_the_published_size() -> None:
    assert split_stride(16, 2) == (4, 4) and split_stride(128, 3) == (4, 4, 8)
    assert [split_stride(n, 3) for n in (64, 256, 112, 1)] == [
        (4, 4, 4),
        (4, 8, 8),
        (4, 4, 7),
        (1, 1, 1),
    ]
    assert [split_stride(n, 2) for n in (8, 32, 2)] == [(2, 4), (4, 8), (1, 2)]
    assert branch_strides("H", BRANCH_COLLAPSE) == ((1, 4), (1, 4), (1, 8))
    assert branch_strides("W", BRANCH_COLLAPSE) == ((4, 1), (4, 1))


def test_default_keeps_the_official_schema(shared_dir: Path) -> None:
    schema = json.loads((shared_dir / "fixtures/pcpnet_official_default_schema.json").read_text())
    state = PCPNet(DEFAULT).state_dict()
    assert [[key, list(value.shape)] for key, value in state.items()] == [
        entry[:2] for entry in schema["state_dict"]
    ]


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_builds_and_collapses_its_bottleneck(name: str) -> None:
    config = dataclasses.replace(NARROW, geometry=PRESETS[name])
    height, width = config.bottleneck_shape
    assert (height * 4, width * 16) == PRESETS[name].shape
    model = PCPNet(config)
    assert np.prod(_strides(model, "W"), axis=0).tolist() == [height, 1]
    assert np.prod(_strides(model, "H"), axis=0).tolist() == [1, width]
    assert PCPNetConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


@pytest.mark.parametrize("name", ["os1_32", "os1_128", "os1_128_2048"])
def test_geometry_trains_exports_and_predicts(name: str, tmp_path: Path) -> None:
    """32 x 1024, 128 x 1024 and 128 x 2048: forward and backward, TorchScript export with its
    parity self-check, and prediction through ModelRuntime from the file."""
    geometry = PRESETS[name]
    config = dataclasses.replace(NARROW, geometry=geometry)
    torch.manual_seed(0)
    model = PCPNet(config).train()
    past = sample_input(config)
    predicted, mask_logits = model(past)
    assert predicted.shape == mask_logits.shape == (1, 5, *geometry.shape)
    (predicted.mean() + mask_logits.mean()).backward()
    assert all(p.grad is not None for p in model.parameters())

    model.eval()
    result = export_model(model, {"source": "test"}, tmp_path / "m.pt", log=lambda _: None)
    assert max(result.max_abs_range, result.max_abs_mask_logits) <= 1e-4
    assert read_metadata(result.path).geometry == geometry
    runtime = ModelRuntime(result.path)
    window = past[0, 0].numpy()
    predicted_np, mask_np = runtime.predict(window)
    assert predicted_np.shape == mask_np.shape == (5, *geometry.shape)
    with torch.inference_mode():
        eager = model(past)
    np.testing.assert_allclose(predicted_np, eager[0][0].numpy(), atol=1e-4, rtol=0)


@pytest.mark.parametrize(("height", "width"), [(30, 1024), (64, 1800), (62, 1000)])
def test_geometry_the_encoder_cannot_take(height: int, width: int) -> None:
    geometry = SensorGeometry(height, width, 10.0, -30.0, 1.0, 85.0)
    pattern = f"{height} x {width}.*H a multiple of 4 and W a multiple of 16"
    with pytest.raises(ConfigError, match=pattern):
        dataclasses.replace(DEFAULT, geometry=geometry)


@pytest.mark.parametrize("name", sorted(set(SENSORS) - {"kitti_hdl64"}))
def test_simulated_beams_sit_in_their_own_rows(name: str) -> None:
    """Each beam of a preset sensor projects into the middle of its own row of its geometry."""
    geometry, sensor = PRESETS[name], SENSORS[name]
    assert sensor.beams == geometry.height
    pitch = sensor.elevations()
    v = (1.0 - (pitch + abs(geometry.fov_down)) / geometry.fov) * geometry.height
    np.testing.assert_allclose(v, np.arange(geometry.height) + 0.5, atol=0.01)


def test_simulate_os1_32_fits_its_geometry(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "os1"
    argv = ["--out", str(out), "--sequences", "1", "--scans", "2", "--seed", "3"]
    assert simulate.main([*argv, "--sensor", "os1_32"]) == 0
    assert "sensor os1_32" in capsys.readouterr().out
    sequence = KittiSequence(out, "00")
    assert len(sequence) == 2
    for index in range(2):
        points = sequence.scan(index).points[:, :3]
        image = project(points, PRESETS["os1_32"]).range
        assert image.shape == (32, 1024)
        assert (image > 0).sum() >= 0.99 * len(points)  # one point per pixel: no collisions
        assert ((image > 0).mean(axis=1) > 0.3).all()  # every beam fills its row


def test_realism_needs_the_kitti_sensor(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--out", str(tmp_path), "--sequences", "1", "--scans", "1", "--seed", "0"]
    with pytest.raises(SystemExit):
        simulate.main([*argv, "--sensor", "hdl32", "--realism", "r", "--real", "x"])
    assert "needs --sensor kitti_hdl64" in capsys.readouterr().err
