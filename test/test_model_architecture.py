"""PCPNet's architecture: state_dict schema of the authors' checkpoints, parameter count, config."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from pcpnet_ros.model.config import DEFAULT, SMALL, PCPNetConfig
from pcpnet_ros.model.errors import ConfigError
from pcpnet_ros.model.layers import PaddedConv3d, eca_kernel_size
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.range_image import SensorGeometry

from model_presets import TINY


def _schema(model: torch.nn.Module) -> list[list[object]]:
    return [
        [key, list(value.shape), str(value.dtype).removeprefix("torch.")]
        for key, value in model.state_dict().items()
    ]


@pytest.mark.parametrize(("name", "config"), [("default", DEFAULT), ("small", SMALL)])
def test_state_dict_equals_official_schema(
    shared_dir: Path, name: str, config: PCPNetConfig
) -> None:
    schema = json.loads((shared_dir / f"fixtures/pcpnet_official_{name}_schema.json").read_text())
    model = PCPNet(config)
    assert _schema(model) == schema["state_dict"]  # same keys, order, shapes and dtypes
    assert sum(p.numel() for p in model.parameters()) == schema["n_parameters"]


def test_parameter_counts() -> None:
    assert sum(p.numel() for p in PCPNet(DEFAULT).parameters()) == 22_613_530
    assert len(PCPNet(DEFAULT).state_dict()) == 374
    assert sum(p.numel() for p in PCPNet(SMALL).parameters()) == 1_616_730


def test_small_schema_config_gives_small(shared_dir: Path) -> None:
    schema = json.loads((shared_dir / "fixtures/pcpnet_official_small_schema.json").read_text())
    assert PCPNetConfig.from_hyper_parameters({"MODEL": schema["config_model"]}) == SMALL


def test_from_hyper_parameters_reads_data_config() -> None:
    model = {
        "N_PAST_STEPS": 5,
        "N_FUTURE_STEPS": 5,
        "MASK_THRESHOLD": 0.4,
        "CHANNELS": [4, 8],
        "SKIP_IF_CHANNEL_SIZE": [8],
        "TRANSFORMER_H_LAYERS": 1,
        "TRANSFORMER_W_LAYERS": 3,
        "CIRCULAR_PADDING": False,
        "NORM": "batch",
        "USE": {"XYZ": False, "INTENSITY": False},
    }
    data = {
        "HEIGHT": 32,
        "WIDTH": 512,
        "FOV_UP": 10.0,
        "FOV_DOWN": -30.0,
        "MIN_RANGE": 0.5,
        "MAX_RANGE": 70.0,
        "MEAN": [1, 2, 3, 4, 5],
        "STD": [6, 7, 8, 9, 10],
    }
    config = PCPNetConfig.from_hyper_parameters({"MODEL": model, "DATA_CONFIG": data})
    assert config.channels == (4, 8)
    assert (config.transformer_h_layers, config.transformer_w_layers) == (1, 3)
    assert config.mask_threshold == 0.4
    assert not config.circular_padding
    assert config.geometry == SensorGeometry(32, 512, 10.0, -30.0, 0.5, 70.0)
    assert config.mean == (1.0, 2.0, 3.0, 4.0, 5.0)
    assert config.std[0] == 6.0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"NORM": "group"}, "NORM"),
        ({"USE": {"XYZ": True, "INTENSITY": False}}, "XYZ"),
        ({"N_FUTURE_STEPS": 3}, "past_steps must equal future_steps"),
        ({"CHANNELS": "nonsense"}, "bad hyper_parameters"),
    ],
)
def test_from_hyper_parameters_rejects(change: dict[str, object], message: str) -> None:
    model = {
        "N_PAST_STEPS": 5,
        "N_FUTURE_STEPS": 5,
        "CHANNELS": [4, 8, 16],
        "SKIP_IF_CHANNEL_SIZE": [8, 16],
        "TRANSFORMER_H_LAYERS": 2,
        "TRANSFORMER_W_LAYERS": 2,
    }
    with pytest.raises(ConfigError, match=message):
        PCPNetConfig.from_hyper_parameters({"MODEL": {**model, **change}})


def test_from_hyper_parameters_needs_model_section() -> None:
    with pytest.raises(ConfigError, match="no MODEL section"):
        PCPNetConfig.from_hyper_parameters({"DATA_CONFIG": {}})
    with pytest.raises(ConfigError, match="CHANNELS"):
        PCPNetConfig.from_hyper_parameters({"MODEL": {"N_PAST_STEPS": 5}})


def test_config_checks_geometry_and_heads() -> None:
    with pytest.raises(ConfigError, match="30 x 1000"):
        dataclasses.replace(DEFAULT, geometry=SensorGeometry(30, 1000, 10.0, -30.0, 1.0, 85.0))
    with pytest.raises(ConfigError, match="divisible by heads"):
        dataclasses.replace(DEFAULT, heads=3)


def test_config_dict_round_trip() -> None:
    for config in (DEFAULT, SMALL, TINY):
        values = json.loads(json.dumps(config.to_dict()))
        assert PCPNetConfig.from_dict(values) == config
    with pytest.raises(ConfigError, match="unknown"):
        PCPNetConfig.from_dict({**DEFAULT.to_dict(), "colour": "red"})


def test_eca_kernel_sizes() -> None:
    assert [eca_kernel_size(c) for c in (4, 8, 16, 32, 64, 128, 256)] == [1, 3, 3, 3, 3, 5, 5]


def test_forward_shapes_any_batch_and_both_paddings() -> None:
    torch.manual_seed(0)
    for config in (TINY, dataclasses.replace(TINY, circular_padding=False)):
        model = PCPNet(config).eval()
        past = torch.rand(3, 1, 5, 16, 128) * 50
        past[:, :, :, :2] = -1.0
        with torch.no_grad():
            predicted, mask_logits = model(past)
        assert predicted.shape == mask_logits.shape == (3, 5, 16, 128)
        assert float(predicted.min()) >= 1.0
        assert float(predicted.max()) <= 85.0
        with torch.no_grad():
            single, _ = model(past[1:2])
        torch.testing.assert_close(single[0], predicted[1], atol=1e-5, rtol=0)


def test_circular_padding_wraps_the_azimuth() -> None:
    """A circularly padded conv commutes with rolling W (the azimuth); a zero-padded one not."""
    torch.manual_seed(0)
    x = torch.rand(1, 2, 5, 8, 32)
    for circular in (True, False):
        conv = PaddedConv3d(2, 3, 3, padding=1, circular=circular)
        with torch.no_grad():
            rolled_after = torch.roll(conv(x), 5, dims=-1)
            rolled_before = conv(torch.roll(x, 5, dims=-1))
        assert torch.allclose(rolled_after, rolled_before, atol=1e-6) == circular


def test_module_trains() -> None:
    """The same module trains: gradients reach every parameter."""
    torch.manual_seed(0)
    model = PCPNet(TINY).train()
    predicted, mask_logits = model(torch.rand(2, 1, 5, 16, 128) * 50)
    (predicted.mean() + mask_logits.mean()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing


def test_forward_rejects_wrong_shape() -> None:
    with pytest.raises(ValueError, match=r"\[B, 1, P, H, W\]"):
        PCPNet(TINY)(torch.zeros(1, 5, 16, 128))
