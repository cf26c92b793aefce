"""PCPNet's axial transformer: one class for both branches (the reference's Transformer_H and
Transformer_W), parametrised by the axis its attention runs along.

A branch downsamples the other axis to 1 with DownBlocks (keeping every output as a skip), reads
the remaining [T, L] grid as a time-major sentence of T * L tokens, mixes a 1x1-conv path with a
transformer encoder, and mirrors the downsampling with skip-fused UpBlocks.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from pcpnet_ros.model.layers import DownBlock, UpBlock

__all__ = ["BRANCHES", "AxialTransformer", "Axis"]

Axis = Literal["H", "W"]

BRANCHES: dict[str, tuple[tuple[int, tuple[int, int]], ...]] = {
    # attention along H: W is collapsed by strides 4, 4, 8 (128 columns)
    "H": ((2, (1, 4)), (2, (1, 4)), (4, (1, 8))),
    # attention along W: H is collapsed by strides 4, 4 (16 rows)
    "W": ((2, (4, 1)), (4, (4, 1))),
}
"""Per branch, its DownBlocks as (output channels in multiples of c, (sH, sW)) - the reference's."""


class AxialTransformer(nn.Module):
    """Transformer branch on [B, c, T, H, W] attending along `axis` (the other axis collapsed)."""

    def __init__(
        self,
        channels: int,
        axis: Axis,
        layers: int,
        heads: int = 4,
        feedforward: int = 1024,
        dropout: float = 0.1,
        circular: bool = True,
    ) -> None:
        super().__init__()
        self.axis = axis
        self.collapsed_dim = 4 if axis == "H" else 3
        stages = BRANCHES[axis]
        widths = [channels] + [m * channels for m, _ in stages]
        self.depth = len(stages)
        # Registration order = state_dict order of the reference: downs, 1x1 path, encoder, ups.
        for i, (_, stride) in enumerate(stages):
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
            up = UpBlock(widths[i + 1], widths[i], stages[i][1], skip=True, circular=circular)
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
