"""PCPNet's axial transformer: one class for both branches (the reference's Transformer_H and
Transformer_W), parametrised by the axis its attention runs along.

A branch downsamples the other axis to 1 with DownBlocks (keeping every output as a skip), reads
the remaining [T, L] grid as a time-major sentence of T * L tokens, mixes a 1x1-conv path with a
transformer encoder, and mirrors the downsampling with skip-fused UpBlocks. The DownBlocks'
strides follow the size of the input (branch_strides); at the published 16 x 128 they are the
reference's, so its checkpoints load unchanged.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from pcpnet_ros.model.config import BRANCH_COLLAPSE
from pcpnet_ros.model.layers import DownBlock, UpBlock

__all__ = ["WIDTHS", "AxialTransformer", "Axis", "branch_strides", "split_stride"]

Axis = Literal["H", "W"]

WIDTHS: dict[str, tuple[int, ...]] = {"H": (2, 2, 4), "W": (2, 4)}
"""Per branch, the output channels of its DownBlocks in multiples of c (the reference's)."""


def _prime_factors(number: int) -> list[int]:
    """Prime factors of number >= 1, ascending, with repetition (1 -> [])."""
    factors, divisor = [], 2
    while divisor * divisor <= number:
        while number % divisor == 0:
            factors.append(divisor)
            number //= divisor
        divisor += 1
    return factors + ([number] if number > 1 else [])


def split_stride(total: int, stages: int) -> tuple[int, ...]:
    """`stages` strides, ascending, whose product is `total` (>= 1), as even as its prime factors
    allow: 16 -> (4, 4) and 128 -> (4, 4, 8) as in the reference, 8 -> (2, 4), 64 -> (4, 4, 4)."""
    strides = [1] * stages
    for factor in reversed(_prime_factors(total)):
        strides[strides.index(min(strides))] *= factor
    return tuple(sorted(strides))


def branch_strides(axis: Axis, size: tuple[int, int]) -> tuple[tuple[int, int], ...]:
    """(sH, sW) of each DownBlock of the `axis` branch on an input of (H, W) = size: together
    they collapse the other axis to 1 (the H branch all W columns, the W branch all H rows)."""
    stages = len(WIDTHS[axis])
    if axis == "H":
        return tuple((1, s) for s in split_stride(size[1], stages))
    return tuple((s, 1) for s in split_stride(size[0], stages))


class AxialTransformer(nn.Module):
    """Transformer branch on [B, c, T, H, W] with (H, W) = size, attending along `axis` (the
    other axis collapsed)."""

    def __init__(
        self,
        channels: int,
        axis: Axis,
        layers: int,
        heads: int = 4,
        feedforward: int = 1024,
        dropout: float = 0.1,
        circular: bool = True,
        size: tuple[int, int] = BRANCH_COLLAPSE,
    ) -> None:
        super().__init__()
        self.axis = axis
        self.collapsed_dim = 4 if axis == "H" else 3
        strides = branch_strides(axis, size)
        widths = [channels] + [m * channels for m in WIDTHS[axis]]
        self.depth = len(strides)
        # Registration order = state_dict order of the reference: downs, 1x1 path, encoder, ups.
        for i, stride in enumerate(strides):
            block = DownBlock(widths[i], widths[i + 1], stride, circular)
            self.add_module(f"conv{i + 1}", block)
        width = widths[-1]
        self.convLast1 = nn.Conv1d(width, width, kernel_size=1, bias=False)
        self.bnLast1 = nn.BatchNorm1d(width)
        layer = nn.TransformerEncoderLayer(
            d_model=width,
            nhead=heads,
            dim_feedforward=feedforward,
            dropout=dropout,
            activation="relu",
        )
        self.transformer_encoder = nn.TransformerEncoder(
            layer, num_layers=layers, enable_nested_tensor=False
        )
        self.convLast2 = nn.Conv1d(2 * width, width, kernel_size=1, bias=False)
        self.bnLast2 = nn.BatchNorm1d(width)
        for j, i in enumerate(reversed(range(self.depth))):
            up = UpBlock(widths[i + 1], widths[i], strides[i], skip=True, circular=circular)
            self.add_module(f"conv{j + 1}_up", up)

    def downs(self) -> list[DownBlock]:
        """The DownBlocks conv1, conv2, ... in order."""
        return [getattr(self, f"conv{i + 1}") for i in range(self.depth)]

    def ups(self) -> list[UpBlock]:
        """The UpBlocks conv1_up, conv2_up, ... in order."""
        return [getattr(self, f"conv{i + 1}_up") for i in range(self.depth)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skips = []
        for block in self.downs():
            x = block(x)
            skips.append(x)
        x = x.squeeze(self.collapsed_dim)  # [B, C, T, L]
        b, c, t, length = x.shape
        x = x.reshape(b, c, t * length)  # time-major sentence
        local = torch.relu(self.bnLast1(self.convLast1(x)))
        attended = self.transformer_encoder(x.permute(2, 0, 1)).permute(1, 2, 0)
        x = torch.relu(self.bnLast2(self.convLast2(torch.cat((local, attended), dim=1))))
        x = x.reshape(b, c, t, length).unsqueeze(self.collapsed_dim)
        for up in self.ups():
            x = up(x, skips.pop())
        return x
