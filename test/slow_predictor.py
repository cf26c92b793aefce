"""The predictor with a network that sleeps SLOW_S before every forward pass: a model slower than
a 10 Hz stream, in a process of its own (`python test/slow_predictor.py --ros-args ...`), for the
tests of a busy node. A test double of the network only: the node, DDS and KISS-ICP are real."""

from __future__ import annotations

import time

import torch

from pcpnet_ros.model.runtime import ModelRuntime
from pcpnet_ros.ros import predictor_node

SLOW_S = 0.3
_forward = ModelRuntime.forward


def _slow_forward(
    self: ModelRuntime, past_range: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    time.sleep(SLOW_S)
    return _forward(self, past_range)


ModelRuntime.forward = _slow_forward  # type: ignore[method-assign]

if __name__ == "__main__":
    raise SystemExit(predictor_node.main())
