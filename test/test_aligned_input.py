"""The aligned past (the past scans rendered into the newest scan's frame): its rendering, the
grown network, the model file, the pipeline and the training cache that feed it, train --init
--aligned-input, and the mover-weighted loss."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from pcpnet_ros.cli import train as train_cli
from pcpnet_ros.evaluation.windows import EvaluationWindow, evaluation_windows
from pcpnet_ros.model.checkpoint import INPUT_LAYER_WEIGHT, read_checkpoint, with_aligned_input
from pcpnet_ros.model.config import SMALL
from pcpnet_ros.model.errors import ConfigError, ModelError
from pcpnet_ros.model.export import build_inference_module, export_model, npz_input, sample_input
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.model.runtime import ModelRuntime
from pcpnet_ros.predictor import model_predictor
from pcpnet_ros.prior import PriorError, aligned_past, render_each
from pcpnet_ros.range_image import KITTI_HDL64
from pcpnet_ros.sources import open_source
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.pcpnet.data import cached_source, network_input, split_movers
from pcpnet_ros.training.pcpnet.loss import mover_loss, training_loss

from model_presets import TINY_TRAINING_SPEC

PAST = FUTURE = 5
CONDITIONED = dataclasses.replace(SMALL, prior="rigid_world")
ALIGNED = dataclasses.replace(CONDITIONED, aligned_input=True)
BOTH_WITHOUT = dataclasses.replace(CONDITIONED, motion_input=True)
BOTH = dataclasses.replace(BOTH_WITHOUT, aligned_input=True)
TRAFFIC = "sim:seed=7,scans=11,traffic=3"
"""A short simulated drive with traffic: two windows, movers in their future scans."""


def _trained_aligned(model: PCPNet, seed: int = 1) -> PCPNet:
    """`model` with random weights on its aligned-past channel (as training gives them)."""
    config, group = model.config, model.config.column_group
    channels = slice(config.aligned_channel * group, (config.aligned_channel + 1) * group)
    with torch.no_grad():
        weight = model.input_layer.conv.weight[:, channels]
        weight.copy_(torch.randn(weight.shape, generator=torch.Generator().manual_seed(seed)))
    return model


def test_the_aligned_past_puts_the_static_world_where_the_newest_scan_sees_it(
    real_window: EvaluationWindow,
) -> None:
    past = real_window.past
    aligned = aligned_past(past, KITTI_HDL64)
    assert aligned.shape == past.ranges.shape and aligned.dtype == np.float32
    assert np.array_equal(aligned[-1], past.ranges[-1])  # the newest scan as it is
    newest = past.ranges[-1]
    for older in range(PAST - 1):
        both = (aligned[older] > 0) & (newest > 0)
        raw = (past.ranges[older] > 0) & (newest > 0)
        moved = np.median(np.abs(aligned[older] - newest)[both])
        unmoved = np.median(np.abs(past.ranges[older] - newest)[raw])
        assert both.mean() > 0.3 and moved < 0.1  # the same static world, centimetres apart
        assert moved < unmoved / (3 if older == 0 else 1)  # each in its own frame: further off
    with pytest.raises(PriorError, match="poses"):
        aligned_past(dataclasses.replace(past, poses=None), KITTI_HDL64)


def test_each_cloud_is_rendered_on_its_own_nearest_point_winning() -> None:
    near = np.array([[10.0, 1.0, -1.0], [20.0, 2.0, -2.0]], dtype=np.float32)  # one pixel
    far = np.array([[30.0, 0.0, -3.0]], dtype=np.float32)
    shifted = np.eye(4)
    shifted[0, 3] = -5.0  # the second cloud seen from 5 m further along x
    images = render_each([near, far], np.stack([np.eye(4), shifted]), KITTI_HDL64)
    assert images.shape == (2, *KITTI_HDL64.shape)
    assert (images[0] > 0).sum() == (images[1] > 0).sum() == 1  # one pixel each, no mixing
    assert images[0].max() == pytest.approx(float(np.linalg.norm(near[0])))
    assert images[1].max() == pytest.approx(float(np.hypot(25.0, 3.0)))


def test_a_grown_network_computes_what_it_did_without_the_aligned_past() -> None:
    torch.manual_seed(0)
    for before_config, grown_config in ((CONDITIONED, ALIGNED), (BOTH_WITHOUT, BOTH)):
        before = PCPNet(before_config).eval()
        grown = PCPNet(grown_config).eval()
        grown.load_state_dict(with_aligned_input(before.state_dict(), grown_config))
        inputs = sample_input(grown_config)
        kept = [c for c in range(grown_config.input_channels) if c != ALIGNED.aligned_channel]
        with torch.no_grad():
            expected = before(inputs[:, kept])
            got = grown(inputs)
            assert torch.allclose(got[0], expected[0]) and torch.allclose(got[1], expected[1])
            _trained_aligned(grown)
            seen = grown(inputs)[0]
            inputs[:, ALIGNED.aligned_channel] = inputs[:, 0]
            assert not torch.equal(grown(inputs)[0], seen)  # the aligned past now matters
    with pytest.raises(ConfigError, match="aligned_input needs a prior"):
        dataclasses.replace(SMALL, aligned_input=True)


def test_the_model_file_and_the_pipeline_give_the_network_the_aligned_past(
    tmp_path: Path, real_window: EvaluationWindow
) -> None:
    torch.manual_seed(0)
    model = _trained_aligned(PCPNet(ALIGNED).eval())
    scripted = build_inference_module(model)
    inputs = sample_input(ALIGNED)
    with torch.no_grad():
        eager, exported = model(inputs), scripted(inputs)
    assert torch.allclose(eager[0], exported[0], atol=1e-3)
    path = tmp_path / "aligned.pt"
    export_model(model, {"source": "random", "trained": False}, path, log=lambda _: None)
    runtime = ModelRuntime(path)
    assert runtime.metadata.aligned_input and runtime.metadata.input_channels == 3
    predictor = model_predictor(runtime, standing_step=0.0)
    past = real_window.past
    aligned = predictor.aligned(past)
    assert aligned is not None and np.array_equal(aligned, aligned_past(past, KITTI_HDL64))
    prior = predictor.prior(past)
    prediction = predictor.predict_window(past)
    ranges, logits = runtime.predict(past.ranges, prior, aligned=aligned)
    assert np.array_equal(prediction.mask, logits >= 0)
    unaligned, _ = runtime.predict(past.ranges, prior, aligned=past.ranges)
    assert not np.array_equal(unaligned, ranges)  # the channel reaches the network
    with pytest.raises(ModelError, match="newest scan's frame"):
        runtime.predict(past.ranges, prior)
    npz = tmp_path / "window.npz"
    np.savez(npz, past_range=past.ranges, prior=prior, aligned=aligned)
    stacked = npz_input(npz, ALIGNED)
    assert stacked.shape == (1, 3, PAST, *KITTI_HDL64.shape)
    assert np.array_equal(stacked[0, 2].numpy(), aligned)


def test_the_training_cache_holds_each_window_s_aligned_past_and_movers(tmp_path: Path) -> None:
    cached = cached_source(
        TRAFFIC, KITTI_HDL64, PAST, FUTURE, tmp_path, "rigid_world", movers=True, aligned=True
    )
    with open_source(TRAFFIC) as source:
        windows = list(evaluation_windows(source, PAST, FUTURE, KITTI_HDL64))
    assert len(windows) == len(cached.windows) == 2
    for number, window in enumerate(windows):
        images = cached.window(number, movers=True)
        assert images.shape == (PAST + 2 * FUTURE + PAST + FUTURE, *KITTI_HDL64.shape)
        without, movers = split_movers(torch.from_numpy(images)[None], FUTURE)
        assert window.future_movers is not None and window.future_movers.any()
        assert np.array_equal(movers[0].numpy(), window.future_movers)
        inputs = network_input(without, PAST, FUTURE, aligned=True)
        assert inputs.shape == (1, 3, PAST, *KITTI_HDL64.shape)
        assert np.array_equal(inputs[0, 2].numpy(), aligned_past(window.past, KITTI_HDL64))
    with pytest.raises(TrainingError, match="aligned past needs a prior"):
        cached_source(TRAFFIC, KITTI_HDL64, PAST, FUTURE, tmp_path, aligned=True)


def test_the_mover_loss_is_the_range_error_on_the_movers_alone() -> None:
    target = torch.full((1, 2, 2, 3), 10.0)
    predicted = target.clone()
    predicted[0, 0, 0, 0] = 13.0  # a mover 3 m off
    predicted[0, 1, 1, 2] = 4.0  # the static world 6 m off: not L_V's
    movers = torch.zeros_like(target, dtype=torch.bool)
    movers[0, 0, 0, :2] = True  # two mover pixels, one right
    assert float(mover_loss(predicted, target, movers)) == pytest.approx(1.5)
    assert float(mover_loss(predicted, target, torch.zeros_like(movers))) == 0.0
    logits = torch.zeros_like(target)
    plain = training_loss(predicted, logits, target, 0.0, KITTI_HDL64, 0.5, 8, [0])
    weighted = training_loss(
        predicted, logits, target, 0.0, KITTI_HDL64, 0.5, 8, [0], movers=movers, mover_weight=2
    )
    assert plain.movers is None and weighted.movers is not None
    assert float(weighted.total - plain.total) == pytest.approx(3.0)


@pytest.mark.usefixtures("one_torch_thread")
def test_train_init_with_the_aligned_past_and_the_mover_loss(
    tiny_conditioned_checkpoint: tuple[Path, Path], tmp_path: Path
) -> None:
    start, cache = tiny_conditioned_checkpoint
    arguments = [
        "--train", TINY_TRAINING_SPEC, "--init", str(start), "--aligned-input",
        "--mover-weight", "1", "--max-steps", "1", "--cache", str(cache),
        "--out", str(tmp_path / "grown"), "--threads", "1", "--no-export",
    ]  # fmt: skip
    assert train_cli.main(arguments) == 0
    grown = read_checkpoint(tmp_path / "grown" / "last.ckpt")
    assert grown.config.aligned_input and not grown.config.motion_input
    weight = grown.state_dict[INPUT_LAYER_WEIGHT]
    group = grown.config.column_group
    assert weight.shape[1] == 3 * group
    assert bool((weight[:, 2 * group : 3 * group] != 0).any())  # one step taught it something
    log = (tmp_path / "grown" / "training.csv").read_text().splitlines()
    header, row = log[0].split(","), log[-1].split(",")
    assert float(row[header.index("mover_loss")]) > 0  # the drive's movers were scored
    refused = ["--train", TINY_TRAINING_SPEC, "--mover-weight", "-1", "--out", str(tmp_path)]
    assert train_cli.main(refused) == 2
