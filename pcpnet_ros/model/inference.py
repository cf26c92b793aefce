"""PCPNet rewritten for inference (the modules export.py scripts), from the same weights.

InferencePCPNet computes what PCPNet computes, from its weights, rewritten for speed:
- batch norm folded into the preceding convolution (and 1x1 Conv1d + BatchNorm1d into a linear);
- activations stored [B, T, H, W, C] (channels innermost, "NTHWC"): convolutions see them as
  channels-last [B, C, T, H, W] views, the layout oneDNN is fastest in, and the 1x1x1 and
  transposed convolutions become plain matmuls on them;
- on CPU, convolutions call oneDNN directly (`torch.mkldnn_convolution`): for a batch of one,
  PyTorch's conv3d picks its slow reference kernel (its 2-D heuristic reads N*C*T*H as N*C*H*W);
  on other devices they are ordinary conv3d;
- memory passes merged: each ECA gate is applied by its consumer while that builds its input
  (gating, skip concatenation and circular padding in one write), the (1, sH, sW) transposed
  convolutions (kernel = stride, no overlap) as one matmul with the bias folded in, whose pixel
  shuffle, gating and padding are again one write, the gate of the last block folded into the
  output layer's weights, activations and gating in place, channel means over contiguous axes;
- the input's standardisation folded into the 1x1x1 input convolution (an empty pixel filled
  with the range mean contributes nothing, as the standardised 0 does), which runs as one
  matmul per input channel straight on the [B, C, P, H, W] input: the grouped columns of one
  channel are already its matmul rows, so neither standardised nor space-to-depth copies exist;
- batch-first attention through scaled_dot_product_attention.
Nothing device- or dtype-specific is baked in: the module is scripted, not traced, branches on
the input's device at run time, and computes in the dtype of its `body`, so a runtime can move
it anywhere and run the body in bf16/fp16 while the input scaling and the output layer stay fp32.
Only aten operators are used, so any torch build can load the file.
"""

from typing import cast

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from pcpnet_ros.model.axial_transformer import AxialTransformer
from pcpnet_ros.model.layers import ECA, NEGATIVE_SLOPE, DownBlock, Norm3d, PaddedConv3d, UpBlock
from pcpnet_ros.model.pcpnet import (
    MOTION_CENTRE,
    MOTION_SCALE,
    PCPNet,
    prior_outputs,
    residual_outputs,
)
from pcpnet_ros.range_image import EMPTY

__all__ = [
    "REWRITES",
    "ECAGate",
    "FusedConv",
    "FusedUpsample",
    "InferenceAxial",
    "InferenceBody",
    "InferenceDown",
    "InferenceEncoderLayer",
    "InferencePCPNet",
    "InferenceUp",
]


def _fold(
    weight: torch.Tensor, bias: torch.Tensor | None, bn: nn.Module, out_dim: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of a convolution followed by an eval-mode batch norm over `out_dim`."""
    assert isinstance(bn, nn.modules.batchnorm._BatchNorm)
    assert bn.running_var is not None and bn.running_mean is not None
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    shape = [1] * weight.dim()
    shape[out_dim] = -1
    folded_bias = bn.bias - bn.running_mean * scale
    if bias is not None:
        folded_bias = folded_bias + bias * scale
    return (weight * scale.view(shape)).detach().clone(), folded_bias.detach().clone()


def _conv(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    stride: list[int],
    padding: list[int],
    slope: float,
    onednn: bool,
) -> torch.Tensor:
    """conv3d + LeakyReLU on NTHWC activations (already padded along W where circular)."""
    x = x.permute(0, 4, 1, 2, 3)  # a channels-last [B, C, T, H, W] view
    if onednn and x.device.type == "cpu":  # conv3d would pick its slow kernel at batch 1
        y = torch.mkldnn_convolution(x, weight, bias, padding, stride, [1, 1, 1], 1)
    else:
        y = F.conv3d(x, weight, bias, stride, padding)
    return F.leaky_relu_(y, slope).permute(0, 2, 3, 4, 1)


def _channel_mean(x: torch.Tensor, batch: int, steps: int, channels: int) -> torch.Tensor:
    """Mean over all positions per (batch, step, channel) of a tensor laid out [B, T, ..., C]
    -> [B, T, C]. Reduced over a contiguous middle axis (over the strided H, W axes of a
    channels-last tensor it is far slower); in reduced precision as a matmul, which is faster
    still there but, summing 10^5 terms in one fp32 chain, not accurate enough for fp32."""
    flat = x.reshape(batch * steps, -1, channels)
    if flat.dtype == torch.float32:
        return flat.mean(dim=1).view(batch, steps, -1)
    weights = torch.full(
        [1, 1, flat.size(1)], 1.0 / flat.size(1), dtype=flat.dtype, device=flat.device
    )
    return torch.matmul(weights, flat).view(batch, steps, -1)


def _gate_(x: torch.Tensor, gate: torch.Tensor) -> torch.Tensor:
    """x [B, T, H, W, C] times its ECA gate [B, T, C], in place (x is not needed ungated): a
    fresh output would cost as much again in page faults as the multiplication itself."""
    return x.mul_(gate[:, :, None, None, :])


def _padded(parts: list[torch.Tensor], gates: list[torch.Tensor | None], pad: int) -> torch.Tensor:
    """The input of a 3x3x3 conv in one write: parts gated, concatenated along C, W padded
    circularly by `pad` columns."""
    first = parts[0]
    b, t, h, w = first.size(0), first.size(1), first.size(2), first.size(3)
    channels = 0
    for part in parts:
        channels += part.size(4)
    out = torch.empty([b, t, h, w + 2 * pad, channels], dtype=first.dtype, device=first.device)
    start = 0
    for i in range(len(parts)):
        part = parts[i]
        gate = gates[i]
        c = part.size(4)
        target = out[:, :, :, pad : pad + w, start : start + c]
        if gate is None:
            target.copy_(part)
        else:
            torch.mul(part, gate[:, :, None, None, :], out=target)
        start += c
    _wrap(out, pad)
    return out


def _padded_one(x: torch.Tensor, gate: torch.Tensor | None, pad: int) -> torch.Tensor:
    """_padded for a single gated part."""
    gates: list[torch.Tensor | None] = [gate]
    return _padded([x], gates, pad)


def _wrap(out: torch.Tensor, pad: int) -> None:
    """Fill the `pad` outer columns of out [B, T, H, W + 2 pad, C] circularly from its inside."""
    if pad > 0:
        w = out.size(3) - 2 * pad
        out[:, :, :, :pad].copy_(out[:, :, :, w : w + pad])
        out[:, :, :, w + pad :].copy_(out[:, :, :, pad : 2 * pad])


class ECAGate(nn.Module):
    """ECA's gate sigmoid(conv1d over channels of the per-step means): [B, T, C] -> [B, T, C]."""

    weight: torch.Tensor

    def __init__(self, eca: ECA) -> None:
        super().__init__()
        self.register_buffer("weight", eca.conv.weight.detach()[:, :, :, 0].clone())  # [1, 1, k]
        self.padding = eca.conv.padding[0]

    def forward(self, mean: torch.Tensor) -> torch.Tensor:
        b, t, c = mean.shape
        y = F.conv1d(mean.reshape(b * t, 1, c), self.weight, None, 1, self.padding)
        return torch.sigmoid(y).view(b, t, c)


class FusedConv(nn.Module):
    """PaddedConv3d + batch norm + LeakyReLU; its ECA gate is computed here, applied later."""

    weight: torch.Tensor
    bias: torch.Tensor

    def __init__(self, conv: PaddedConv3d, norm: Norm3d, eca: ECA) -> None:
        super().__init__()
        weight, bias = _fold(conv.conv.weight, conv.conv.bias, norm.norm, 0)
        self.register_buffer("weight", weight.contiguous(memory_format=torch.channels_last_3d))
        self.register_buffer("bias", bias)
        self.stride = list(conv.conv.stride)
        # zero padding of T, H (and of W where not circular)
        self.padding = [int(p) for p in conv.conv.padding]
        self.slope = NEGATIVE_SLOPE
        self.onednn = True  # a runtime on a torch build without oneDNN switches it off
        self.eca = ECAGate(eca)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(activation, pending gate) from a padded NTHWC input."""
        y = _conv(x, self.weight, self.bias, self.stride, self.padding, self.slope, self.onednn)
        return y, self.eca(_channel_mean(y, y.size(0), y.size(1), y.size(4)))


class FusedUpsample(nn.Module):
    """ConvTranspose3d with kernel = stride (1, sH, sW) + batch norm + LeakyReLU + ECA, writing
    the gated, circularly padded input of the next 3x3x3 conv.

    One matmul [.., C + 1] x [C + 1, sH * sW * O]: the input gets a ones channel, the weight the
    bias as its last row (a separate bias add over the large output costs as much as the matmul).
    """

    weight: torch.Tensor

    def __init__(self, conv: nn.ConvTranspose3d, norm: Norm3d, eca: ECA) -> None:
        super().__init__()
        weight, bias = _fold(conv.weight, None, norm.norm, 1)  # [C, O, 1, sH, sW]
        c, o, _, sh, sw = weight.shape
        # columns ordered (sH, sW, O): the pixel shuffle below keeps O innermost
        columns = weight[:, :, 0].permute(0, 2, 3, 1).reshape(c, -1)
        self.register_buffer("weight", torch.cat((columns, bias.repeat(sh * sw)[None]), dim=0))
        self.out_channels = o
        self.stride_h = sh
        self.stride_w = sw
        self.slope = NEGATIVE_SLOPE
        self.eca = ECAGate(eca)

    def forward(self, x: torch.Tensor, gate: torch.Tensor | None, pad: int) -> torch.Tensor:
        b, t, h, w, c = x.shape
        o, sh, sw = self.out_channels, self.stride_h, self.stride_w
        augmented = torch.empty([b, t, h, w, c + 1], dtype=x.dtype, device=x.device)
        if gate is None:
            augmented[..., :c].copy_(x)
        else:
            torch.mul(x, gate[:, :, None, None, :], out=augmented[..., :c])
        augmented[..., c].fill_(1.0)
        y = torch.mm(augmented.view(-1, c + 1), self.weight)  # [B*T*H*W, sH*sW*O]
        y = F.leaky_relu_(y, self.slope)
        gate = self.eca(_channel_mean(y, b, t, o))
        out = torch.empty([b, t, h * sh, w * sw + 2 * pad, o], dtype=y.dtype, device=y.device)
        target = out[:, :, :, pad : pad + w * sw].view(b, t, h, sh, w, sw, o)
        source = y.view(b, t, h, w, sh, sw, o).permute(0, 1, 2, 4, 3, 5, 6)
        torch.mul(source, gate.view(b, t, 1, 1, 1, 1, o), out=target)
        _wrap(out, pad)
        return out


class InferenceDown(nn.Module):
    """DownBlock: fused 3x3x3 conv, then the strided conv on the gated result."""

    def __init__(self, block: DownBlock) -> None:
        super().__init__()
        self.conv0 = FusedConv(block.conv0, block.norm0, block.channel_attention_0)
        self.conv1 = FusedConv(block.conv1, block.norm1, block.channel_attention_1)

    def forward(self, padded: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x, gate = self.conv0(padded)
        result: tuple[torch.Tensor, torch.Tensor] = self.conv1(_gate_(x, gate))
        return result


class InferenceUp(nn.Module):
    """UpBlock: optional skip fusion, fused upsampling, fused 3x3x3 conv, computing in the dtype
    of `dtype_marker` (a runtime keeps the full-resolution block fp32 in reduced precision)."""

    dtype_marker: torch.Tensor

    def __init__(self, block: UpBlock, pad: int) -> None:
        super().__init__()
        self.pad = pad
        self.register_buffer("dtype_marker", torch.zeros(0))
        if block.skip:
            self.skip_conv = FusedConv(
                block.conv_skip, block.norm_skip, block.channel_attention_skip
            )
        self.up = FusedUpsample(block.conv0, block.norm0, block.channel_attention_0)
        self.conv1 = FusedConv(block.conv1, block.norm1, block.channel_attention_1)

    def forward(
        self,
        x: torch.Tensor,
        gate: torch.Tensor | None,
        skip: torch.Tensor | None,
        skip_gate: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        dtype = self.dtype_marker.dtype
        x = x.to(dtype)
        if gate is not None:
            gate = gate.to(dtype)
        if skip is not None:
            skip = skip.to(dtype)
        if skip_gate is not None:
            skip_gate = skip_gate.to(dtype)
        if hasattr(self, "skip_conv") and skip is not None:
            x, fused_gate = self.skip_conv(_padded([x, skip], [gate, skip_gate], self.pad))
            gate = fused_gate
        result: tuple[torch.Tensor, torch.Tensor] = self.conv1(self.up(x, gate, self.pad))
        return result


class InferenceEncoderLayer(nn.Module):
    """Post-norm transformer encoder layer on batch-first tokens [B, N, C] (eval: no dropout)."""

    in_weight: torch.Tensor
    in_bias: torch.Tensor
    out_weight: torch.Tensor
    out_bias: torch.Tensor
    ff1_weight: torch.Tensor
    ff1_bias: torch.Tensor
    ff2_weight: torch.Tensor
    ff2_bias: torch.Tensor
    norm1_weight: torch.Tensor
    norm1_bias: torch.Tensor
    norm2_weight: torch.Tensor
    norm2_bias: torch.Tensor

    def __init__(self, layer: nn.TransformerEncoderLayer) -> None:
        super().__init__()
        attention = layer.self_attn
        self.heads = attention.num_heads
        for name, tensor in (
            ("in_weight", attention.in_proj_weight),
            ("in_bias", attention.in_proj_bias),
            ("out_weight", attention.out_proj.weight),
            ("out_bias", attention.out_proj.bias),
            ("ff1_weight", layer.linear1.weight),
            ("ff1_bias", layer.linear1.bias),
            ("ff2_weight", layer.linear2.weight),
            ("ff2_bias", layer.linear2.bias),
            ("norm1_weight", layer.norm1.weight),
            ("norm1_bias", layer.norm1.bias),
            ("norm2_weight", layer.norm2.weight),
            ("norm2_bias", layer.norm2.bias),
        ):
            self.register_buffer(name, tensor.detach().clone())
        self.eps1 = layer.norm1.eps
        self.eps2 = layer.norm2.eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = F.linear(x, self.in_weight, self.in_bias).view(b, n, 3, self.heads, c // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each [B, heads, N, C / heads]
        attended = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, c)
        x = x + F.linear(attended, self.out_weight, self.out_bias)
        x = F.layer_norm(x, [c], self.norm1_weight, self.norm1_bias, self.eps1)
        hidden = torch.relu(F.linear(x, self.ff1_weight, self.ff1_bias))
        x = x + F.linear(hidden, self.ff2_weight, self.ff2_bias)
        return F.layer_norm(x, [c], self.norm2_weight, self.norm2_bias, self.eps2)


class InferenceAxial(nn.Module):
    """AxialTransformer: fused down/up blocks, batch-first attention on NTHWC tokens."""

    local_weight: torch.Tensor
    local_bias: torch.Tensor
    mix_weight: torch.Tensor
    mix_bias: torch.Tensor

    def __init__(self, branch: AxialTransformer, pad: int) -> None:
        super().__init__()
        self.pad = pad
        self.downs = nn.ModuleList(InferenceDown(block) for block in branch.downs())
        self.ups = nn.ModuleList(InferenceUp(block, pad) for block in branch.ups())
        local_weight, local_bias = _fold(branch.convLast1.weight, None, branch.bnLast1, 0)
        mix_weight, mix_bias = _fold(branch.convLast2.weight, None, branch.bnLast2, 0)
        self.register_buffer("local_weight", local_weight[..., 0])
        self.register_buffer("local_bias", local_bias)
        self.register_buffer("mix_weight", mix_weight[..., 0])
        self.register_buffer("mix_bias", mix_bias)
        self.layers = nn.ModuleList(
            InferenceEncoderLayer(layer) for layer in branch.transformer_encoder.layers
        )

    def forward(self, padded: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        skips: list[tuple[torch.Tensor, torch.Tensor]] = []
        x = padded
        gate = torch.empty(0)
        for i, block in enumerate(self.downs):
            x, gate = block(x if i == 0 else _padded_one(x, gate, self.pad))
            skips.append((x, gate))
        # x is [B, T, 1, L, C] or [B, T, L, 1, C]: a time-major sentence of T * L tokens
        b, c = x.size(0), x.size(4)
        tokens = (x * gate[:, :, None, None, :]).reshape(b, -1, c)  # x is also a skip
        local = torch.relu(F.linear(tokens, self.local_weight, self.local_bias))
        attended = tokens
        for layer in self.layers:
            attended = layer(attended)
        mixed = F.linear(torch.cat((local, attended), -1), self.mix_weight, self.mix_bias)
        y = torch.relu_(mixed).view(x.shape)
        y_gate: torch.Tensor | None = None
        for block in self.ups:
            skip, skip_gate = skips.pop()
            y, up_gate = block(y, y_gate, skip, skip_gate)
            y_gate = up_gate
        assert y_gate is not None
        return y, y_gate


class InferenceBody(nn.Module):
    """Everything between the input and the output layer, on NTHWC activations: the part a
    runtime may run in reduced precision (it computes in the dtype of `dtype_marker`)."""

    dtype_marker: torch.Tensor
    mid_weight: torch.Tensor
    mid_bias: torch.Tensor

    def __init__(self, model: PCPNet) -> None:
        super().__init__()
        self.pad = 1 if model.config.circular_padding else 0
        self.register_buffer("dtype_marker", torch.zeros(0))
        self.downs = nn.ModuleList(
            InferenceDown(cast(DownBlock, block)) for block in model.DownLayers
        )
        self.down_skips = list(model.skip_flags)
        self.branch_h = InferenceAxial(model.Transformer_H, self.pad)
        self.branch_w = InferenceAxial(model.Transformer_W, self.pad)
        self.eca = ECAGate(model.channel_attention)
        mid = model.mid_layer.conv
        assert mid.bias is not None
        self.register_buffer("mid_weight", mid.weight.detach()[:, :, 0, 0, 0].t().clone())
        self.register_buffer("mid_bias", mid.bias.detach().clone())
        up_blocks = [cast(UpBlock, block) for block in model.UpLayers]
        self.ups = nn.ModuleList(InferenceUp(block, self.pad) for block in up_blocks)
        self.up_skips = [block.skip for block in up_blocks]

    def forward(self, padded: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(activation [B, T, H, W, C], its pending gate or None) from the padded input-layer
        output."""
        skips: list[tuple[torch.Tensor, torch.Tensor]] = []
        for i, block in enumerate(self.downs):
            x, gate = block(padded)
            if self.down_skips[i]:
                skips.append((x, gate))
            padded = _padded_one(x, gate, self.pad)
        x_h, gate_h = self.branch_h(padded)
        x_w, gate_w = self.branch_w(padded)
        x = torch.cat((_gate_(x_h, gate_h), _gate_(x_w, gate_w)), dim=-1)
        b, t, h, w, c = x.shape
        x = _gate_(x, self.eca(_channel_mean(x, b, t, c)))
        x = torch.addmm(self.mid_bias, x.reshape(-1, c), self.mid_weight).view(b, t, h, w, -1)
        out_gate: torch.Tensor | None = None
        for i, block in enumerate(self.ups):
            if self.up_skips[i]:
                skip, skip_gate = skips.pop()
                x, up_gate = block(x, out_gate, skip, skip_gate)
            else:
                x, up_gate = block(x, out_gate, None, None)
            out_gate = up_gate
        return x, out_gate


class InferencePCPNet(nn.Module):
    """The exported network: forward(past_range [B, C, P, H, W] metres, -1 empty, oldest first;
    C = 2 with a prior: the prior's F images second) -> (range [B, F, H, W] metres, mask_logits
    [B, F, H, W]), fp32 in and out."""

    range_mean: torch.Tensor
    range_std: torch.Tensor
    input_weight: torch.Tensor
    input_bias: torch.Tensor
    output_weight: torch.Tensor
    output_bias: torch.Tensor

    def __init__(self, model: PCPNet) -> None:
        super().__init__()
        config = model.config
        self.past_steps = config.past_steps
        self.height = config.geometry.height
        self.width = config.geometry.width
        self.empty = EMPTY
        self.min_range = config.min_range
        self.range_span = config.max_range - config.min_range
        self.pad = 1 if config.circular_padding else 0
        self.residual = config.residual
        self.conditioned = bool(config.prior)
        self.input_channels = config.input_channels
        self.range_channels = config.range_channels
        self.column_group = config.column_group
        self.register_buffer("range_mean", model.mean[0].detach().clone())
        self.register_buffer("range_std", model.std[0].detach().clone())
        conv = model.input_layer.conv
        assert conv.bias is not None
        # [C_in, group, C_out]: the 1x1x1 input conv's weight of each input channel's grouped
        # columns, the standardisation (x - centre) / scale folded in
        group, channels = config.column_group, config.input_channels
        centre = torch.tensor(
            [
                float(model.mean[0]) if c < self.range_channels else MOTION_CENTRE
                for c in range(channels)
            ]
        )
        scale = torch.tensor(
            [
                float(model.std[0]) if c < self.range_channels else MOTION_SCALE
                for c in range(channels)
            ]
        )
        weight = (
            conv.weight.detach().flatten(1).t().reshape(channels, group, -1) / scale[:, None, None]
        )
        bias = conv.bias.detach() - (centre[:, None, None] * weight).sum((0, 1))
        self.register_buffer("input_weight", weight.clone())
        self.register_buffer("input_bias", bias.clone())
        self.body = InferenceBody(model)
        conv = model.output_layer.conv
        assert conv.bias is not None
        # output channel k * group + j (k: range change, mask logit; j: column in the group)
        # reordered to j * 2 + k, so that the output viewed [.., W / group, group * 2] is
        # [.., W, 2] without a copy
        group = self.column_group
        weight = conv.weight.detach()[:, :, 0, 0, 0]
        weight = weight.view(2, group, -1).transpose(0, 1).reshape(2 * group, -1)
        self.register_buffer("output_weight", weight.t().clone())
        bias = conv.bias.detach().view(2, group).t().reshape(-1)
        self.register_buffer("output_bias", bias.clone())

    def forward(self, past_range: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if past_range.dim() != 5 or past_range.size(1) != self.input_channels:
            raise ValueError(
                f"PCPNet wants [B, {self.input_channels}, P, H, W] inputs, got "
                f"{list(past_range.shape)}"
            )
        b, t, h, w = past_range.size(0), past_range.size(2), past_range.size(3), past_range.size(4)
        if [t, h, w] != [self.past_steps, self.height, self.width]:
            raise ValueError(
                f"this PCPNet model wants P, H, W = {[self.past_steps, self.height, self.width]}, "
                f"got {[t, h, w]}"
            )
        group = self.column_group
        w = w // group
        rows = b * t * h * w
        x = past_range.to(torch.float32)
        ranges = x[:, : self.range_channels]
        filled = ranges.masked_fill(ranges == self.empty, self.range_mean)
        out = torch.addmm(self.input_bias, filled[:, 0].reshape(rows, group), self.input_weight[0])
        for channel in range(1, self.input_channels):
            source = filled[:, channel] if channel < self.range_channels else x[:, channel]
            out.addmm_(source.reshape(rows, group), self.input_weight[channel])
        pad = self.pad
        padded = torch.empty(
            [b, t, h, w + 2 * pad, out.size(1)], dtype=self.body.dtype_marker.dtype, device=x.device
        )
        padded[:, :, :, pad : pad + w].copy_(out.view(b, t, h, w, -1))
        _wrap(padded, pad)
        y, gate = self.body(padded)
        c = y.size(4)
        y = y.to(torch.float32).reshape(b * t, h * w, c)
        if gate is None:
            weight = self.output_weight.expand(b * t, c, self.output_weight.size(1))
        else:  # the last ECA gate folded into the output layer's weights, per (batch, step)
            weight = self.output_weight[None] * gate.to(torch.float32).reshape(b * t, c, 1)
        out = torch.baddbmm(self.output_bias, y, weight).view(b, t, h, w * self.column_group, 2)
        if self.conditioned:
            return prior_outputs(
                out[..., 0],
                out[..., 1],
                past_range[:, 1].to(torch.float32),
                self.range_mean,
                self.range_std,
                self.min_range,
            )
        if self.residual:
            return residual_outputs(
                out[..., 0],
                out[..., 1],
                past_range,
                self.range_mean,
                self.range_std,
                self.min_range,
            )
        predicted = self.min_range + torch.sigmoid(out[..., 0]) * self.range_span
        return predicted, out[..., 1].contiguous()


REWRITES = (
    "batch norm folded into convolutions",
    "channels-last (NTHWC) activations",
    "oneDNN convolutions on CPU",
    "input standardisation folded into the input convolution",
    "transposed and 1x1x1 convolutions as matmuls",
    "ECA gating, skip concatenation and circular padding merged into single writes",
    "batch-first scaled-dot-product attention",
)
"""What InferencePCPNet changes, as export records in the metadata."""
