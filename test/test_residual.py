"""The residual PCPNet option (the default model's network): a change to the newest scan, and
every implementation of it (eager, fast training, exported file, checkpoints) agrees."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch

from pcpnet_ros.model.checkpoint import read_checkpoint
from pcpnet_ros.model.config import PCPNetConfig
from pcpnet_ros.model.export import build_inference_module, export_model, sample_input
from pcpnet_ros.model.fast_training import fast_training_module
from pcpnet_ros.model.pcpnet import MASK_PRIOR, PCPNet
from pcpnet_ros.model.runtime import ModelRuntime, read_metadata
from pcpnet_ros.range_image import EMPTY
from pcpnet_ros.training.pcpnet.lightning import hyper_parameters

from model_presets import TINY

RESIDUAL = dataclasses.replace(TINY, residual=True)


def _scene(config: PCPNetConfig, seed: int = 0) -> torch.Tensor:
    """Past ranges [1, 1, P, H, W] with empty pixels and ranges beyond max_range."""
    past = sample_input(config, seed)
    past[..., :3, :] = 120.0  # farther than the output scaling's 85 m
    return past


def test_residual_network_without_change_is_repeat_last() -> None:
    """A residual network whose output layer is zero predicts the newest scan, far points
    included, and its mask keeps exactly the pixels that scan hit."""
    torch.manual_seed(0)
    model = PCPNet(RESIDUAL).eval()
    with torch.no_grad():
        model.output_layer.conv.weight.zero_()
        model.output_layer.conv.bias.zero_()
    past = _scene(RESIDUAL)
    with torch.no_grad():
        predicted, logits = model(past)
    newest = past[0, 0, -1]
    hit = newest != EMPTY
    assert 0 < int(hit.sum()) < hit.numel()
    assert torch.all((logits[0] >= 0) == hit)
    assert torch.equal(predicted[0][:, hit], newest[hit].expand(RESIDUAL.future_steps, -1))
    assert float(predicted[0][:, hit].max()) > 100.0  # not clipped to the 85 m output scaling
    assert torch.all(logits[0][:, hit] == MASK_PRIOR)


def test_plain_network_is_unchanged_by_the_option() -> None:
    """residual=False builds the authors' network exactly (same init, same outputs)."""
    torch.manual_seed(0)
    plain = PCPNet(TINY).eval()
    torch.manual_seed(0)
    again = PCPNet(dataclasses.replace(TINY, residual=False)).eval()
    past = _scene(TINY)
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(plain(past), again(past), strict=True))


def _trained_like(config: PCPNetConfig) -> PCPNet:
    torch.manual_seed(1)
    model = PCPNet(config)
    with torch.no_grad():  # an output layer that changes ranges by metres
        model.output_layer.conv.weight.normal_(0.0, 0.3)
        model.output_layer.conv.bias.normal_(0.0, 0.3)
    return model.eval()


def test_fast_training_and_export_agree_with_the_eager_residual_network() -> None:
    model = _trained_like(RESIDUAL)
    past = _scene(RESIDUAL)
    with torch.no_grad():
        eager = model(past)
        fast = fast_training_module(model).eval()(past)
        exported = build_inference_module(model)(past)
    for other in (fast, exported):
        assert float((other[0] - eager[0]).abs().max()) < 1e-4
        assert float((other[1] - eager[1]).abs().max()) < 1e-4
    newest = past[0, 0, -1]
    assert float((eager[0][0] - newest).abs()[:, newest > 0].mean()) > 0.1  # it does change


def test_residual_survives_checkpoint_and_model_file(tmp_path: Path) -> None:
    model = _trained_like(RESIDUAL)
    training = {"lr": 1e-3, "gamma": 0.99, "epochs": 1, "batch_size": 1, "accumulate": 1}
    stored = hyper_parameters(RESIDUAL, {**training, "chamfer_weight": 0.0})
    assert stored["MODEL"]["RESIDUAL"] is True
    assert PCPNetConfig.from_hyper_parameters(stored) == RESIDUAL
    checkpoint = tmp_path / "residual.ckpt"
    torch.save({"state_dict": model.state_dict(), "hyper_parameters": stored}, checkpoint)
    assert read_checkpoint(checkpoint).config.residual
    weights = {"source": "test", "trained": True}
    out = export_model(model, weights, tmp_path / "residual.pt", log=lambda _: None).path
    assert read_metadata(out).config["residual"] is True
    past = _scene(RESIDUAL)
    predicted, logits = ModelRuntime(out).predict(past[0, 0].numpy())
    with torch.no_grad():
        eager = model(past)
    assert np.abs(predicted - eager[0][0].numpy()).max() < 1e-4
    assert np.abs(logits - eager[1][0].numpy()).max() < 1e-4
