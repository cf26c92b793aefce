"""A conditioned PCPNet that also takes the step's motion (motion_input): grown from a network
without it, it computes what that network did; the input changes its output once it has weights;
export equals the eager forward; the runtime refuses a missing or unexpected motion; the node's
pipeline and the training cache give it the window's step; `train --init --motion-input`."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from pcpnet_ros.cli import train as train_cli
from pcpnet_ros.evaluation.windows import EvaluationWindow, evaluation_windows
from pcpnet_ros.model.checkpoint import INPUT_LAYER_WEIGHT, read_checkpoint, with_motion_input
from pcpnet_ros.model.config import SMALL
from pcpnet_ros.model.errors import ConfigError, ModelError
from pcpnet_ros.model.export import build_inference_module, export_model, npz_input, sample_input
from pcpnet_ros.model.pcpnet import MOTION_CENTRE, MOTION_SCALE, PCPNet
from pcpnet_ros.model.runtime import ModelRuntime
from pcpnet_ros.predictor import Predictor
from pcpnet_ros.prior import PriorError, rigid_prior, step_motion
from pcpnet_ros.range_image import KITTI_HDL64
from pcpnet_ros.sources import open_source
from pcpnet_ros.training.pcpnet.data import cached_source, network_input

from model_presets import TINY, TINY_TRAINING_SPEC

PAST = FUTURE = 5
CONDITIONED = dataclasses.replace(SMALL, prior="rigid_world")
MOVING = dataclasses.replace(CONDITIONED, motion_input=True)
MOTION_CHANNEL = MOVING.motion_channel


def _trained_motion(model: PCPNet, seed: int = 1) -> PCPNet:
    """`model` with random weights on its motion channel (as training gives it)."""
    with torch.no_grad():
        weight = model.input_layer.conv.weight[:, MOTION_CHANNEL]
        weight.copy_(torch.randn(weight.shape, generator=torch.Generator().manual_seed(seed)))
    return model


def test_a_grown_network_computes_what_it_did_without_the_motion() -> None:
    torch.manual_seed(0)
    before = PCPNet(CONDITIONED).eval()
    grown = PCPNet(MOVING).eval()
    grown.load_state_dict(with_motion_input(before.state_dict()))
    assert grown.input_layer.conv.weight.shape[1] == 3
    inputs = sample_input(MOVING)
    with torch.no_grad():
        expected = before(inputs[:, :2])
        for motion in (0.0, 1.3):
            inputs[:, MOTION_CHANNEL] = motion
            got = grown(inputs)
            assert torch.allclose(got[0], expected[0]) and torch.allclose(got[1], expected[1])
        _trained_motion(grown)
        moving = grown(inputs)[0]
        inputs[:, MOTION_CHANNEL] = 0.0
        standing = grown(inputs)[0]
        inputs[:, MOTION_CHANNEL] = MOTION_CENTRE
        centred = grown(inputs)[0]
    assert torch.allclose(centred, expected[0])  # the channel's zero: the network it was
    assert not torch.equal(moving, standing)  # the motion now matters (untrained: a little)
    with torch.no_grad():
        inputs[:, MOTION_CHANNEL] = 0.0
        features = grown.input_layer(grown.normalize(inputs))
        inputs[:, MOTION_CHANNEL] = 1.0
        shift = grown.input_layer(grown.normalize(inputs)) - features
    weight = grown.input_layer.conv.weight[:, MOTION_CHANNEL, 0, 0, 0]
    expected_shift = weight[None, :, None, None, None].expand_as(shift) / MOTION_SCALE
    assert torch.allclose(shift, expected_shift, atol=1e-4)  # one metre, in MOTION_SCALE units
    with pytest.raises(ConfigError, match="motion_input needs a prior"):
        dataclasses.replace(SMALL, motion_input=True)
    with pytest.raises(ValueError, match="the step's motion"):
        grown(inputs[:, :2])


def test_the_export_equals_the_eager_forward_with_the_motion() -> None:
    torch.manual_seed(0)
    model = _trained_motion(PCPNet(MOVING).eval())
    scripted = build_inference_module(model)
    inputs = sample_input(MOVING)
    with torch.no_grad():
        eager = model(inputs)
        exported = scripted(inputs)
    assert torch.allclose(eager[0], exported[0], atol=1e-3)
    assert torch.allclose(eager[1], exported[1], atol=1e-3)


def test_the_runtime_and_the_pipeline_give_the_model_the_window_s_step(
    tmp_path: Path, real_window: EvaluationWindow
) -> None:
    torch.manual_seed(0)
    path = tmp_path / "moving.pt"
    weights = {"source": "random", "trained": False}
    export_model(_trained_motion(PCPNet(MOVING).eval()), weights, path, log=lambda _: None)
    runtime = ModelRuntime(path)
    metadata = runtime.metadata
    assert metadata.motion_input and metadata.input_channels == 3
    past = real_window.past
    predictor = Predictor(runtime, KITTI_HDL64, 0.5, prior_steps=FUTURE, motion_input=True)
    prior = predictor.prior(past)
    step = predictor.motion(past)
    assert prior is not None and step is not None
    assert step == step_motion(past) and 0.3 < step < 3.0  # the sample's car drives
    prediction = predictor.predict_window(past)
    ranges, logits = runtime.predict(past.ranges, prior, step)
    assert np.array_equal(prediction.mask, logits >= 0)
    standing, _ = runtime.predict(past.ranges, prior, 0.0)
    assert not np.array_equal(standing, ranges)
    with pytest.raises(ModelError, match="needs the step's motion"):
        runtime.predict(past.ranges, prior)
    without = ModelRuntime(tmp_path / "moving.pt")  # the same file, a model told no motion
    with pytest.raises(ModelError, match="needs the step's motion"):
        Predictor(without, KITTI_HDL64, 0.5, prior_steps=FUTURE).predict_window(past)
    with pytest.raises(PriorError, match="poses"):
        step_motion(dataclasses.replace(past, poses=None))


def test_the_training_cache_holds_each_window_s_step(tmp_path: Path) -> None:
    spec = "sim:seed=7,scans=11"
    cached = cached_source(spec, KITTI_HDL64, PAST, FUTURE, tmp_path, "rigid_world")
    with open_source(spec) as source:
        windows = list(evaluation_windows(source, PAST, FUTURE, KITTI_HDL64))
    assert cached.motions is not None and len(cached.motions) == len(windows) == 2
    for number, window in enumerate(windows):
        images = cached.window(number, motion=True)
        assert images.shape == (PAST + 2 * FUTURE + 1, *KITTI_HDL64.shape)
        assert np.array_equal(images[: PAST + 2 * FUTURE], cached.window(number))
        assert np.allclose(images[-1], step_motion(window.past))
        assert step_motion(window.past) > 0.1  # the simulated car drives
        inputs = network_input(torch.from_numpy(images)[None], PAST, FUTURE)
        assert inputs.shape == (1, 3, PAST, *KITTI_HDL64.shape)
        assert torch.equal(
            inputs[0, 1], torch.from_numpy(rigid_prior(window.past, FUTURE, KITTI_HDL64))
        )
        assert bool((inputs[0, 2] == float(cached.motions[number])).all())


@pytest.mark.usefixtures("one_torch_thread")
def test_train_init_with_motion_input_grows_the_network(
    tiny_conditioned_checkpoint: tuple[Path, Path], tmp_path: Path
) -> None:
    start, cache = tiny_conditioned_checkpoint
    spec = TINY_TRAINING_SPEC
    arguments = [
        "--train", spec, "--init", str(start), "--motion-input", "--max-steps", "1",
        "--cache", str(cache), "--out", str(tmp_path / "grown"), "--threads", "1",
        "--no-export",
    ]  # fmt: skip
    assert train_cli.main(arguments) == 0
    grown = read_checkpoint(tmp_path / "grown" / "last.ckpt")
    assert grown.config.motion_input and grown.config.channels == TINY.channels
    weight = grown.state_dict[INPUT_LAYER_WEIGHT]
    assert weight.shape[1] == 3
    assert bool((weight[:, MOTION_CHANNEL] != 0).any())  # one step taught it something
    refused = ["--train", spec, "--preset", "small", "--motion-input", "--out", str(tmp_path)]
    assert train_cli.main(refused) == 2  # no prior to go with it


def test_check_inputs_from_npz_carry_the_motion(tmp_path: Path) -> None:
    shape = (PAST, *KITTI_HDL64.shape)
    path = tmp_path / "window.npz"
    np.savez(path, past_range=np.full(shape, 9.0), prior=np.full(shape, 8.0), motion=0.7)
    inputs = npz_input(path, MOVING)
    assert inputs.shape == (1, 3, *shape)
    assert bool((inputs[0, 0] == 9.0).all() and (inputs[0, 1] == 8.0).all())
    assert torch.allclose(inputs[0, 2], torch.full(shape, 0.7))
    assert npz_input(path, CONDITIONED).shape == (1, 2, *shape)
    np.savez(path, past_range=np.full(shape, 9.0), prior=np.full(shape, 8.0))
    with pytest.raises(ModelError, match="cannot read past_range and prior and motion"):
        npz_input(path, MOVING)
