"""FastTrainingPCPNet: the eager module's parameters, outputs, gradients and Adam step, faster."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from pcpnet_ros.benchmarks.train import train_step, train_timings
from pcpnet_ros.model.config import REALTIME, SMALL, PCPNetConfig
from pcpnet_ros.model.fast_training import fast_training_module
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.range_image import KITTI_HDL64

NARROW = dataclasses.replace(KITTI_HDL64, width=512)
"""A quarter of the scans' columns: the same layers and kernels at a quarter of the cost (the H
branch collapses 32 columns instead of 128, through the same strided paths)."""


@pytest.fixture(scope="module")
def past_range(shared_dir: Path) -> torch.Tensor:
    """The five real scans of the fixture, [1, 1, 5, 64, 2048] metres (-1 empty)."""
    data = np.load(shared_dir / "fixtures" / "pcpnet_official_small_io.npz")
    return torch.from_numpy(data["past_range"])[None, None]


@pytest.fixture(scope="module")
def narrow_range(past_range: torch.Tensor) -> torch.Tensor:
    """Their first NARROW.width columns, [1, 1, 5, 64, 512]."""
    return past_range[..., : NARROW.width].contiguous()


def _backward(model: PCPNet, past_range: torch.Tensor, precision: str = "fp32") -> Any:
    """Outputs and flattened parameter gradients (float64) of one L1 + BCE loss, seed 1."""
    torch.manual_seed(1)
    with torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16"):
        predicted, mask_logits = model(past_range)
    target = past_range[:, 0]
    valid = target > 0
    loss = F.l1_loss(predicted.to(target.dtype) * valid, target * valid)
    loss = loss + F.binary_cross_entropy_with_logits(mask_logits.to(target.dtype), valid.double())
    loss.backward()  # type: ignore[no-untyped-call]
    grads = torch.cat([p.grad.flatten().double() for p in model.parameters()])  # type: ignore[union-attr]
    return (predicted.detach(), mask_logits.detach()), grads


def _pair(config: PCPNetConfig) -> tuple[PCPNet, PCPNet]:
    """A seeded training-mode PCPNet and a fast module over a deep copy of it."""
    torch.manual_seed(0)
    eager = PCPNet(config).train()
    return eager, fast_training_module(copy.deepcopy(eager))


def test_fast_module_shares_parameters_buffers_and_state_dict_keys() -> None:
    model = PCPNet(SMALL)
    fast = fast_training_module(model)
    assert list(fast.state_dict()) == list(model.state_dict())
    for (name, ours), theirs in zip(
        fast.state_dict().items(), model.state_dict().values(), strict=True
    ):
        assert ours.data_ptr() == theirs.data_ptr(), name
    assert [id(p) for p in fast.parameters()] == [id(p) for p in model.parameters()]
    fast.eval()
    assert not fast.training and not model.Transformer_H.training  # the modules are shared


@pytest.fixture(scope="module")
def float64_runs(narrow_range: torch.Tensor) -> dict[str, Any]:
    """Both modules in float64, training mode with dropout, batch 2: outputs, gradients, then
    the batch-norm buffers and the weights after one Adam step."""
    eager, fast = _pair(dataclasses.replace(REALTIME, geometry=NARROW))
    inputs = torch.cat((narrow_range, narrow_range.flip(-1))).double()
    runs: dict[str, Any] = {}
    for name, model in (("eager", eager.double()), ("fast", fast.double())):
        outputs, grads = _backward(model, inputs)
        torch.optim.Adam(model.parameters(), lr=1e-3).step()
        runs[name] = (outputs, grads, copy.deepcopy(model.state_dict()))
    return runs


def test_float64_outputs_equal(float64_runs: dict[str, Any]) -> None:
    for ours, theirs in zip(float64_runs["fast"][0], float64_runs["eager"][0], strict=True):
        assert ours.shape == theirs.shape
        torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-9)


def test_float64_gradients_equal_with_the_same_dropout(float64_runs: dict[str, Any]) -> None:
    ours, theirs = float64_runs["fast"][1], float64_runs["eager"][1]
    torch.testing.assert_close(ours, theirs, rtol=1e-9, atol=1e-12 * float(theirs.abs().max()))


def test_adam_step_gives_equal_weights_and_batch_norm_statistics(
    float64_runs: dict[str, Any],
) -> None:
    ours, theirs = float64_runs["fast"][2], float64_runs["eager"][2]
    for name, value in theirs.items():
        torch.testing.assert_close(ours[name], value, rtol=1e-9, atol=1e-12, msg=name)


@pytest.fixture(scope="module")
def small_runs(narrow_range: torch.Tensor) -> dict[str, Any]:
    """SMALL without dropout: gradients of eager fp32, fast fp32 and fast bf16 autocast, and
    of eager float64 as the truth."""
    eager, fast = _pair(dataclasses.replace(SMALL, dropout=0.0, geometry=NARROW))
    inputs = narrow_range
    return {
        "float64": _backward(copy.deepcopy(eager).double(), inputs.double()),
        "eager": _backward(eager, inputs),
        "fast": _backward(fast, inputs),
        "fast_bf16": _backward(fast_training_module(copy.deepcopy(eager)), inputs, "bf16"),
    }


def test_fp32_outputs_and_gradients_within_fp32_rounding(small_runs: dict[str, Any]) -> None:
    """Against float64, the fast module errs no more than a few times what eager fp32 does."""
    (truth_range, truth_mask), truth = small_runs["float64"]
    errors = {}
    for name in ("eager", "fast"):
        (predicted, mask_logits), grads = small_runs[name]
        errors[name] = (
            float((predicted.double() - truth_range).abs().max()),
            float((mask_logits.double() - truth_mask).abs().max()),
            float((grads - truth).norm() / truth.norm()),
        )
    for ours, theirs in zip(errors["fast"], errors["eager"], strict=True):
        assert ours <= 3 * theirs + 1e-7, errors
    assert errors["fast"][2] < 1e-3


def test_bf16_autocast_gradients_follow_float64(small_runs: dict[str, Any]) -> None:
    truth = small_runs["float64"][1]
    grads = small_runs["fast_bf16"][1]
    assert torch.isfinite(grads).all()
    assert float(F.cosine_similarity(grads, truth, dim=0)) > 0.99


def test_train_step_runs_the_fast_module(past_range: torch.Tensor) -> None:
    model = fast_training_module(PCPNet(REALTIME))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in model.parameters()]
    loss = train_step(model, optimizer, past_range, "fp32")
    assert np.isfinite(loss)
    assert any(not torch.equal(a, p) for a, p in zip(before, model.parameters(), strict=True))


def test_train_timings_prints_rows(narrow_range: torch.Tensor) -> None:
    lines = train_timings(
        ("realtime",), (1,), ("fp32", "bf16"), 1, past_range=narrow_range, geometry=NARROW
    )
    print("\n".join(lines))
    rows = [line.split() for line in lines[2:-1]]
    assert [row[:4] for row in rows] == [
        ["realtime", "eager", "fp32", "1"],
        ["realtime", "eager", "bf16", "1"],
        ["realtime", "fast", "fp32", "1"],
        ["realtime", "fast", "bf16", "1"],
    ]
    fast = rows[2]
    assert float(fast[4]) > 0 and fast[6].endswith("x")
