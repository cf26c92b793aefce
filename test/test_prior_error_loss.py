"""L_W, the loss on the pixels where the rigid-world prior is wrong: which pixels those are (a
frozen mover, a mover's new place, one side empty), what it adds to the loss on a hand-made
case, and a `train` step with it from a conditioned network, refused for one without a prior."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from pcpnet_ros.cli import train as train_cli
from pcpnet_ros.range_image import KITTI_HDL64
from pcpnet_ros.training.pcpnet.loss import (
    PRIOR_ERROR,
    prior_error_loss,
    prior_wrong,
    training_loss,
)

from model_presets import TINY_TRAINING_SPEC


def _scene() -> tuple[torch.Tensor, torch.Tensor]:
    """(prior, truth) [1, 1, 1, 5]: a wall at 20 m; the prior freezes a car at 8 m in pixel 1
    the truth sees the wall behind, the car now in pixel 2 the prior shows as wall, pixel 3
    right within PRIOR_ERROR, pixel 4 seen by the truth only."""
    truth = torch.tensor([20.0, 20.0, 8.0, 20.0, 20.0]).view(1, 1, 1, 5)
    prior = torch.tensor([20.0, 8.0, 20.0, 20.0 + 0.5 * PRIOR_ERROR, -1.0]).view(1, 1, 1, 5)
    return prior, truth


def test_the_prior_is_wrong_on_a_frozen_mover_its_new_place_and_an_empty_side():
    prior, truth = _scene()
    assert prior_wrong(prior, truth).view(-1).tolist() == [False, True, True, False, True]
    truth_empty = truth.clone()
    truth_empty[..., 0] = -1.0  # the truth sees nothing where the prior has the wall
    assert bool(prior_wrong(prior, truth_empty)[..., 0])


def test_the_loss_is_the_range_and_mask_error_on_the_wrong_pixels_alone():
    prior, truth = _scene()
    predicted = prior.clone()  # an untrained conditioned network: its prior
    predicted[..., 0] = 26.0  # 6 m off where the prior is right: not L_W's
    predicted[..., 4] = 17.0  # 3 m off where the truth alone sees the wall
    logits = torch.zeros_like(truth)  # mask 0.5 everywhere
    # wrong pixels 1, 2, 4: range errors 12, 12, 3 m; BCE log 2 on each
    expected = (12.0 + 12.0 + 3.0) / 3 + math.log(2.0)
    assert float(prior_error_loss(predicted, logits, truth, prior)) == pytest.approx(expected)
    assert float(prior_error_loss(truth, logits, truth, truth)) == 0.0  # a right prior
    plain = training_loss(predicted, logits, truth, 0.0, KITTI_HDL64, 0.5, 8, [0])
    weighted = training_loss(
        predicted, logits, truth, 0.0, KITTI_HDL64, 0.5, 8, [0], prior=prior, prior_error_weight=2
    )
    assert plain.prior_error is None and weighted.prior_error is not None
    assert float(weighted.total - plain.total) == pytest.approx(2 * expected)


@pytest.mark.usefixtures("one_torch_thread")
def test_train_with_the_prior_error_loss_from_a_conditioned_network(
    tiny_conditioned_checkpoint: tuple[Path, Path], tmp_path: Path
) -> None:
    start, cache = tiny_conditioned_checkpoint
    arguments = [
        "--train", TINY_TRAINING_SPEC, "--init", str(start), "--prior-error-weight", "1",
        "--max-steps", "1", "--cache", str(cache), "--out", str(tmp_path / "run"),
        "--threads", "1", "--no-export",
    ]  # fmt: skip
    assert train_cli.main(arguments) == 0
    log = (tmp_path / "run" / "training.csv").read_text().splitlines()
    header, row = log[0].split(","), log[-1].split(",")
    assert float(row[header.index("prior_error_loss")]) > 0  # the drive's wrong pixels were scored
    refused = ["--train", TINY_TRAINING_SPEC, "--prior-error-weight", "1", "--out", str(tmp_path)]
    assert train_cli.main(refused) == 2  # the default network has no prior
    negative = [*refused[:2], "--prior-error-weight", "-1", "--out", str(tmp_path)]
    assert train_cli.main(negative) == 2
