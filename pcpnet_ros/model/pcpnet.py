"""PCPNet (Luo et al., RA-L 2023): predicts the next F range images of a LiDAR from the last P.

This is the module that trains and that exports; its state_dict keys and shapes are those of the
authors' Lightning checkpoints (see ../shared/reference/PCPNET_FACTS.md), so their weights load
directly. Inference-only rewrites (fused batch norm, other layouts) live in export.py.
"""

from __future__ import annotations

import itertools

import torch
from torch import nn

from pcpnet_ros.model.axial_transformer import AxialTransformer
from pcpnet_ros.model.config import ENCODER_STRIDE, PCPNetConfig
from pcpnet_ros.model.layers import ECA, DownBlock, PaddedConv3d, UpBlock
from pcpnet_ros.range_image import EMPTY

__all__ = [
    "MASK_PRIOR",
    "MOTION_CENTRE",
    "MOTION_SCALE",
    "PRIOR_OUTPUT_SCALE",
    "PCPNet",
    "check_input",
    "group_columns",
    "normalize_input",
    "prior_outputs",
    "residual_outputs",
    "ungroup_columns",
]

MOTION_CENTRE, MOTION_SCALE = 0.5, 0.1
"""The motion channel is (metres - MOTION_CENTRE) / MOTION_SCALE. Centred near the training
drives' mean step (0.59 m), so a standing window is far from zero and its error reaches the
channel's weights (a standing car's 0 m gave them no gradient); scaled, because the
zero-initialised weights move by about the learning rate each Adam step (in plain metres they
were 0.01 after 150 steps, against the ranges' 0.3-0.6)."""

MASK_PRIOR = 3.0
"""Mask logit a residual network adds where the newest past pixel is hit (minus where empty)."""

PRIOR_OUTPUT_SCALE = 0.01
"""The output layer of a network with a prior starts at this fraction of its usual initial
weights: the untrained network predicts the prior within centimetres, and, unlike a zero layer
(which stalled the residual network's learning), every layer below gets gradients at once."""


def prior_outputs(
    change: torch.Tensor,
    logits: torch.Tensor,
    base: torch.Tensor,
    range_mean: torch.Tensor,
    range_std: torch.Tensor,
    min_range: float,
    empty: float = EMPTY,
    prior: float = MASK_PRIOR,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(range, mask logits) [B, F, H, W] around base images [B, F or 1, H, W] (-1 empty): the
    base (the mean where empty) plus change * std, at least min_range (no upper bound: the scans
    hold points beyond max_range), and logits plus the prior where the base is hit."""
    hit = base != empty
    predicted = torch.clamp(torch.where(hit, base, range_mean) + change * range_std, min=min_range)
    return predicted, logits + torch.where(hit, prior, -prior)


def residual_outputs(
    change: torch.Tensor,
    logits: torch.Tensor,
    past_range: torch.Tensor,
    range_mean: torch.Tensor,
    range_std: torch.Tensor,
    min_range: float,
    empty: float = EMPTY,
    prior: float = MASK_PRIOR,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(range, mask logits) [B, F, H, W] of a residual network from its raw outputs: the newest
    past range (the mean where empty) plus change * std, at least min_range (no upper bound:
    the scans hold points beyond max_range), and logits plus the hit prior."""
    newest = past_range[:, 0, -1:].to(torch.float32)
    return prior_outputs(change, logits, newest, range_mean, range_std, min_range, empty, prior)


def normalize_input(
    x: torch.Tensor,
    mean: torch.Tensor,
    std: torch.Tensor,
    ranges: int,
    empty: float = EMPTY,
    motion_centre: float = MOTION_CENTRE,
    motion_scale: float = MOTION_SCALE,
) -> torch.Tensor:
    """The input [B, C, P, H, W] standardised: its first `ranges` channels (the past ranges and
    prior images) as ranges, 0 where empty; the rest (the step's motion) centred and scaled."""
    scaled = (x[:, :ranges] - mean) / std * (x[:, :ranges] != empty)
    if ranges == x.size(1):
        return scaled
    return torch.cat((scaled, (x[:, ranges:] - motion_centre) / motion_scale), dim=1)


def group_columns(x: torch.Tensor, group: int) -> torch.Tensor:
    """[B, C, T, H, W] -> [B, C * group, T, H, W / group]: each run of `group` adjacent columns
    as channels, channel c * group + j holding column j of each run (space-to-depth along W)."""
    if group == 1:
        return x
    b, c, t, h, w = x.shape
    grouped = x.reshape(b, c, t, h, w // group, group).permute(0, 1, 5, 2, 3, 4)
    return grouped.reshape(b, c * group, t, h, w // group)


def ungroup_columns(x: torch.Tensor, group: int) -> torch.Tensor:
    """Inverse of group_columns: [B, C * group, T, H, W] -> [B, C, T, H, W * group]."""
    if group == 1:
        return x
    b, cg, t, h, w = x.shape
    spread = x.reshape(b, cg // group, group, t, h, w).permute(0, 1, 3, 4, 5, 2)
    return spread.reshape(b, cg // group, t, h, w * group)


def check_input(past_range: torch.Tensor, channels: int) -> None:
    """ValueError unless past_range is [B, channels, P, H, W]."""
    if past_range.dim() != 5 or past_range.shape[1] != channels:
        what = {1: "ranges", 2: "ranges and prior images"}.get(
            channels, "ranges, prior images and the aligned past or the step's motion"
        )
        raise ValueError(
            f"PCPNet wants [B, {channels}, P, H, W] {what}, got {tuple(past_range.shape)}"
        )


class PCPNet(nn.Module):
    """Range-image sequence predictor: [B, C, P, H, W] metres -> (range, mask_logits), each
    [B, F, H, W]; C is 1 (the past ranges) or, with a prior, 2 (then the prior's F images), one
    more with aligned_input (the aligned past) and one more with motion_input (the step's
    motion): config.input_channels. Its layers see the columns in groups of
    config.column_group (group_columns)."""

    def __init__(self, config: PCPNetConfig) -> None:
        super().__init__()
        self.config = config
        # Only the range entries (index 0) are used; all five are kept as in the checkpoints.
        self.register_buffer("mean", torch.tensor(config.mean, dtype=torch.float32))
        self.register_buffer("std", torch.tensor(config.std, dtype=torch.float32))
        self.mean: torch.Tensor
        self.std: torch.Tensor
        channels, circular, group = config.channels, config.circular_padding, config.column_group
        self.input_layer = PaddedConv3d(
            config.input_channels * group, channels[0], 1, bias=True, circular=circular
        )
        self.DownLayers = nn.ModuleList(
            DownBlock(cin, cout, ENCODER_STRIDE, circular)
            for cin, cout in itertools.pairwise(channels)
        )
        self.skip_flags = [c in config.skip_if_channel_size for c in channels[1:]]
        c = channels[-1]
        branch = (
            config.heads,
            config.feedforward,
            config.dropout,
            circular,
            config.bottleneck_shape,
        )
        self.Transformer_H = AxialTransformer(c, "H", config.transformer_h_layers, *branch)
        self.Transformer_W = AxialTransformer(c, "W", config.transformer_w_layers, *branch)
        self.channel_attention = ECA(2 * c)
        self.mid_layer = PaddedConv3d(2 * c, c, 1, bias=True, circular=circular)
        self.UpLayers = nn.ModuleList(
            UpBlock(channels[i + 1], channels[i], ENCODER_STRIDE, self.skip_flags[i], circular)
            for i in reversed(range(config.downsamplings))
        )
        self.output_layer = PaddedConv3d(channels[0], 2 * group, 1, bias=True, circular=circular)
        if config.prior:
            with torch.no_grad():
                self.output_layer.conv.weight.mul_(PRIOR_OUTPUT_SCALE)
                assert self.output_layer.conv.bias is not None
                self.output_layer.conv.bias.zero_()
                # the network without them, until it learns to use them
                for channel, grown in (
                    (config.aligned_channel, config.aligned_input),
                    (config.motion_channel, config.motion_input),
                ):
                    if grown:
                        weight = self.input_layer.conv.weight
                        weight[:, channel * group : (channel + 1) * group].zero_()

    def normalize(self, past_range: torch.Tensor) -> torch.Tensor:
        """Standardised input (`normalize_input`): ranges 0 where the pixel is empty (EMPTY)."""
        ranges = self.config.range_channels
        return normalize_input(past_range, self.mean[0], self.std[0], ranges)

    def forward(self, past_range: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(range in metres, mask logits), each [B, F, H, W], from raw ranges [B, C, P, H, W]."""
        check_input(past_range, self.config.input_channels)
        group = self.config.column_group
        x = self.input_layer(group_columns(self.normalize(past_range), group))
        skips = []
        for layer, keep in zip(self.DownLayers, self.skip_flags, strict=True):
            x = layer(x)
            if keep:
                skips.append(x)
        x = torch.cat((self.Transformer_H(x), self.Transformer_W(x)), dim=1)
        x = self.mid_layer(self.channel_attention(x))
        for layer in self.UpLayers:
            x = layer(x, skips.pop() if layer.skip else None)
        x = ungroup_columns(self.output_layer(x), group)
        return self.outputs(x[:, 0], x[:, 1], past_range)

    def outputs(
        self, first: torch.Tensor, second: torch.Tensor, past_range: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(range in metres, mask logits) from the output layer's two channels [B, F, H, W]."""
        config = self.config
        if config.prior:
            base = past_range[:, 1].to(torch.float32)
            return prior_outputs(first, second, base, self.mean[0], self.std[0], config.min_range)
        if config.residual:
            return residual_outputs(
                first,
                second,
                past_range,
                self.mean[0],
                self.std[0],
                config.min_range,
            )
        span = config.max_range - config.min_range
        return config.min_range + torch.sigmoid(first) * span, second
