"""PCPNet's building blocks on [B, C, T, H, W] tensors, with the reference's state_dict names.

Attribute names (conv, norm, conv0, norm0, channel_attention_0, ...) are the ones the authors'
checkpoints use, so their state_dicts load without any key mapping.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

__all__ = ["ECA", "DownBlock", "Norm3d", "PaddedConv3d", "UpBlock", "eca_kernel_size"]

Triple = tuple[int, int, int]

NEGATIVE_SLOPE = 0.01
"""LeakyReLU slope of the reference (PyTorch's default)."""


def _triple(value: int | Triple) -> Triple:
    return (value, value, value) if isinstance(value, int) else value


def eca_kernel_size(channels: int) -> int:
    """k = int(|(log2(c) + 1) / 2|), made odd: the ECA rule with b = 1, gamma = 2."""
    k = int(abs((math.log2(channels) + 1) / 2))
    return k if k % 2 else k + 1


class PaddedConv3d(nn.Module):
    """Conv3d padding W circularly (the azimuth wraps around) and T, H with zeros.

    The reference's CustomConv3d: with circular padding off, all three axes are zero-padded.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Triple,
        stride: int | Triple = 1,
        padding: int | Triple = 0,
        bias: bool = False,
        circular: bool = True,
    ) -> None:
        super().__init__()
        padding = _triple(padding)
        self.circular_width = padding[2] if circular else 0
        zero_padding = (padding[0], padding[1], 0) if circular else padding
        self.conv = nn.Conv3d(
            in_channels, out_channels, kernel_size, stride=stride, padding=zero_padding, bias=bias
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.circular_width:
            pad = self.circular_width
            x = F.pad(x, (pad, pad, 0, 0, 0, 0), mode="circular")
        y: torch.Tensor = self.conv(x)
        return y


class Norm3d(nn.Module):
    """Batch norm over C of [B, C, T, H, W] (the reference's Normalization, NORM: batch)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.norm = nn.BatchNorm3d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y: torch.Tensor = self.norm(x)
        return y


class ECA(nn.Module):
    """Efficient channel attention per time step: a 1-D conv across channels of the (H, W) means
    gates each channel of each step."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        k = eca_kernel_size(channels)
        self.conv = nn.Conv2d(1, 1, kernel_size=(k, 1), padding=((k - 1) // 2, 0), bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, t = x.shape[:3]
        y = x.mean(dim=(3, 4)).view(b, 1, c, t)
        y = torch.sigmoid(self.conv(y)).view(b, c, t, 1, 1)
        return x * y


class DownBlock(nn.Module):
    """3x3x3 conv, then a strided (1, sH, sW) conv that downsamples; each + BN, LeakyReLU, ECA."""

    def __init__(
        self, in_channels: int, out_channels: int, stride: tuple[int, int], circular: bool = True
    ) -> None:
        super().__init__()
        self.conv0 = PaddedConv3d(in_channels, in_channels, 3, padding=1, circular=circular)
        self.norm0 = Norm3d(in_channels)
        self.channel_attention_0 = ECA(in_channels)
        kernel = (1, *stride)
        self.conv1 = PaddedConv3d(
            in_channels, out_channels, kernel, stride=kernel, circular=circular
        )
        self.norm1 = Norm3d(out_channels)
        self.channel_attention_1 = ECA(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.channel_attention_0(F.leaky_relu(self.norm0(self.conv0(x)), NEGATIVE_SLOPE))
        y: torch.Tensor = self.channel_attention_1(
            F.leaky_relu(self.norm1(self.conv1(x)), NEGATIVE_SLOPE)
        )
        return y


class UpBlock(nn.Module):
    """Optional skip fusion (cat + 3x3x3 conv), a transposed (1, sH, sW) conv that upsamples and
    a 3x3x3 conv; each with BN, LeakyReLU, ECA."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        stride: tuple[int, int],
        skip: bool,
        circular: bool = True,
    ) -> None:
        super().__init__()
        self.skip = skip
        if skip:
            self.conv_skip = PaddedConv3d(
                2 * in_channels, in_channels, 3, padding=1, circular=circular
            )
            self.norm_skip = Norm3d(in_channels)
            self.channel_attention_skip = ECA(in_channels)
        kernel = (1, *stride)
        self.conv0 = nn.ConvTranspose3d(in_channels, in_channels, kernel, stride=kernel, bias=False)
        self.norm0 = Norm3d(in_channels)
        self.channel_attention_0 = ECA(in_channels)
        self.conv1 = PaddedConv3d(in_channels, out_channels, 3, padding=1, circular=circular)
        self.norm1 = Norm3d(out_channels)
        self.channel_attention_1 = ECA(out_channels)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:
        if self.skip:
            if skip is None:
                raise ValueError("this UpBlock fuses a skip connection but got none")
            x = torch.cat((x, skip), dim=1)
            x = F.leaky_relu(self.norm_skip(self.conv_skip(x)), NEGATIVE_SLOPE)
            x = self.channel_attention_skip(x)
        x = self.channel_attention_0(F.leaky_relu(self.norm0(self.conv0(x)), NEGATIVE_SLOPE))
        y: torch.Tensor = self.channel_attention_1(
            F.leaky_relu(self.norm1(self.conv1(x)), NEGATIVE_SLOPE)
        )
        return y
