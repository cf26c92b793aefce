"""PCPNet with its columns in groups (column_group): the layers run at 1/N of the width, each
pixel keeping its own input and output; the eager, training and exported forwards agree; an
ungrouped network's weights regroup as a start; `train --init --column-group`."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from pcpnet_ros.cli import train as train_cli
from pcpnet_ros.model.checkpoint import (
    INPUT_LAYER_WEIGHT,
    CheckpointError,
    read_checkpoint,
    with_column_group,
)
from pcpnet_ros.model.config import SMALL, PCPNetConfig
from pcpnet_ros.model.errors import ConfigError
from pcpnet_ros.model.export import build_inference_module, sample_input
from pcpnet_ros.model.fast_training import fast_training_module
from pcpnet_ros.model.pcpnet import PCPNet, group_columns, ungroup_columns
from pcpnet_ros.range_image import KITTI_HDL64
from pcpnet_ros.training.pcpnet.lightning import hyper_parameters

from model_presets import TINY, TINY_TRAINING_SPEC

CONDITIONED = dataclasses.replace(SMALL, prior="rigid_world")


def _perturbed(model: PCPNet, seed: int = 0) -> PCPNet:
    """`model` with noise on every weight, so that its outputs move well away from the prior."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.05 * torch.randn(parameter.shape, generator=generator))
    return model


def test_groups_hold_adjacent_columns_and_ungroup_back() -> None:
    x = torch.arange(2 * 3 * 2 * 2 * 8, dtype=torch.float32).view(2, 3, 2, 2, 8)
    grouped = group_columns(x, 4)
    assert grouped.shape == (2, 12, 2, 2, 2)
    # channel c * 4 + j, column w: the image column 4 w + j of channel c
    assert torch.equal(grouped[:, 1 * 4 + 3, :, :, 1], x[:, 1, :, :, 7])
    assert torch.equal(grouped[:, 2 * 4 + 0, :, :, 0], x[:, 2, :, :, 0])
    assert torch.equal(ungroup_columns(grouped, 4), x)
    assert group_columns(x, 1) is x


@pytest.mark.parametrize("group", [2, 4])
def test_eager_training_and_exported_forwards_agree(group: int) -> None:
    config = dataclasses.replace(CONDITIONED, column_group=group)
    torch.manual_seed(group)
    model = _perturbed(PCPNet(config).eval())
    assert model.input_layer.conv.in_channels == 2 * group
    assert model.output_layer.conv.out_channels == 2 * group
    inputs = sample_input(config)
    with torch.no_grad():
        eager = model(inputs)
        fast = fast_training_module(model).eval()(inputs)
        exported = build_inference_module(model)(inputs)
    prior = inputs[:, 1]
    assert eager[0].shape == prior.shape
    assert (eager[0] - prior).abs()[prior > 0].median() > 0.05  # not just the prior
    for other in (fast, exported):
        assert torch.allclose(eager[0], other[0], atol=1e-3)
        assert torch.allclose(eager[1], other[1], atol=1e-3)
    # each pixel its own output: neighbours in a group differ
    assert not torch.equal(eager[1][..., 0::group], eager[1][..., 1::group])


def test_config_checks_the_grouped_width_and_records_the_group() -> None:
    grouped = dataclasses.replace(CONDITIONED, column_group=4)
    assert grouped.layer_width == 512 and grouped.bottleneck_shape == (16, 32)
    with pytest.raises(ConfigError, match="column_group must be at least 1"):
        dataclasses.replace(CONDITIONED, column_group=0)
    narrow = dataclasses.replace(KITTI_HDL64, width=64)
    with pytest.raises(ConfigError, match="after column groups of 8 need H a multiple of 4 and W"):
        dataclasses.replace(CONDITIONED, geometry=narrow, column_group=8)
    assert PCPNetConfig.from_dict(grouped.to_dict()) == grouped
    training = {"lr": 1e-3, "gamma": 0.99, "epochs": 1, "batch_size": 1, "accumulate": 1}
    hyper = hyper_parameters(grouped, {**training, "chamfer_weight": 0.0})
    assert PCPNetConfig.from_hyper_parameters(hyper) == grouped
    old = grouped.to_dict()
    del old["column_group"]  # model files from before the field: ungrouped
    assert PCPNetConfig.from_dict(old).column_group == 1


def test_regrouped_weights_read_group_means_and_write_every_column() -> None:
    torch.manual_seed(0)
    ungrouped = _perturbed(PCPNet(CONDITIONED).eval())
    config = dataclasses.replace(CONDITIONED, column_group=4)
    regrouped = PCPNet(config).eval()
    state = with_column_group(ungrouped.state_dict(), config)
    regrouped.load_state_dict(state)
    inputs = sample_input(CONDITIONED)
    with torch.no_grad():
        normalized = ungrouped.normalize(inputs)
        means = normalized.view(*normalized.shape[:-1], -1, 4).mean(dim=-1)
        expected = ungrouped.input_layer(means)
        got = regrouped.input_layer(group_columns(normalized, 4))
    assert torch.allclose(got, expected, atol=1e-5)
    output = state["output_layer.conv.weight"]
    assert torch.equal(output[1 * 4 + 2], ungrouped.output_layer.conv.weight[1])
    # the H branch's first strided kernel collapses 128 / 4 columns in (2, 4, 4): taps summed
    key = "Transformer_H.conv1.conv1.conv.weight"
    before = ungrouped.state_dict()[key]
    assert before.shape[-1] == 4 and state[key].shape[-1] == 2
    assert torch.allclose(state[key][..., 0], before[..., 0] + before[..., 1])
    broken = dict(ungrouped.state_dict())
    broken[INPUT_LAYER_WEIGHT] = broken[INPUT_LAYER_WEIGHT][:, :1]
    broken["Transformer_H.conv1.conv1.conv.weight"] = before[..., :3]
    with pytest.raises(CheckpointError, match="do not map onto"):
        with_column_group(broken, config)


@pytest.mark.usefixtures("one_torch_thread")
def test_train_init_with_column_group_regroups_the_network(
    tiny_conditioned_checkpoint: tuple[Path, Path], tmp_path: Path
) -> None:
    start, cache = tiny_conditioned_checkpoint
    common = ["--train", TINY_TRAINING_SPEC, "--max-steps", "1", "--cache", str(cache),
              "--threads", "1", "--no-export"]  # fmt: skip
    arguments = [*common, "--init", str(start), "--column-group", "2", "--out", str(tmp_path / "g")]
    assert train_cli.main(arguments) == 0
    grouped = read_checkpoint(tmp_path / "g" / "last.ckpt")
    assert grouped.config.column_group == 2 and grouped.config.channels == TINY.channels
    assert grouped.state_dict[INPUT_LAYER_WEIGHT].shape[1] == 4
    again = [*common, "--init", str(tmp_path / "g" / "last.ckpt"), "--column-group", "4",
             "--out", str(tmp_path / "again")]  # fmt: skip
    assert train_cli.main(again) == 2  # already grouped: its weights do not regroup
