"""A faster training forward of PCPNet: the same modules and parameters, another computation.

FastTrainingPCPNet(model) holds the very submodules (and so the parameter and buffer tensors) of
`model` under the same names, so optimizers, state_dicts and checkpoints see the authors' keys,
and training either module trains both. Its forward computes what PCPNet.forward computes,
differentiably, rewritten for the CPU (PyTorch's conv3d takes its slow reference kernel for fp32
at batch 1, and its oneDNN bf16 backward crashes on the small-channel full-resolution layers):
- activations are stored [B, T, C, H, W], so that the B * T frames are [N, C, H, W] views;
- every conv3d is one oneDNN conv2d over the frames (channels-last), its kT time taps stacked
  as output channels and then shifted along T and summed; 1x1x1 convolutions are matmuls, the
  (1, sH, sW) transposed convolutions conv_transpose2d over the frames;
- batch norms see [B * T, C, 1, H, W]: the statistics of [B, C, T, H, W], PyTorch's contiguous
  kernel (its channels-last one is slower at few channels, far slower on some shapes);
- ECA's 1-D channel convolution is k shifted multiply-adds of the channel means;
- the batch norms, dropout and transformer encoders are PCPNet's own modules, so running
  statistics update as in PCPNet and dropout draws the same masks from the same seed.
"""

from __future__ import annotations

from typing import Any, cast

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from pcpnet_ros.model.axial_transformer import AxialTransformer
from pcpnet_ros.model.layers import ECA, NEGATIVE_SLOPE, DownBlock, Norm3d, PaddedConv3d, UpBlock
from pcpnet_ros.model.pcpnet import PCPNet, check_input, group_columns, ungroup_columns

__all__ = ["FastTrainingPCPNet", "fast_training_module"]


def _check_conv(conv: nn.Conv3d | nn.ConvTranspose3d) -> None:
    """Raise ValueError for a convolution the rewrite does not cover."""
    if conv.groups != 1 or conv.dilation != (1, 1, 1) or conv.stride[0] != 1:
        raise ValueError(f"fast training does not cover {conv}")
    if isinstance(conv, nn.ConvTranspose3d) and (conv.kernel_size[0], conv.padding[0]) != (1, 0):
        raise ValueError(f"fast training does not cover {conv}")
    if isinstance(conv, nn.Conv3d) and conv.padding_mode != "zeros":
        raise ValueError(f"fast training does not cover {conv}")


class _TapSum(torch.autograd.Function):
    """The time taps of a conv3d, computed per frame and stacked along the channels of z
    [B, T, taps * C_out, H, W] (channels-last frames), shifted along T and summed into a
    contiguous y [B, T', C_out, H, W]: y[:, s] = sum over k of z[:, s + k - pad, tap k] (zero
    outside). The backward writes each tap's gradient once, channels-last as the convolution
    wants it, without the zero-filled full-size gradients that slicing z would cost."""

    @staticmethod
    def forward(ctx: Any, z: torch.Tensor, taps: int, pad: int) -> torch.Tensor:
        ctx.steps, ctx.taps, ctx.pad = z.size(1), taps, pad
        steps, out = z.size(1) + 2 * pad - taps + 1, z.size(2) // taps
        y = z.new_empty(z.size(0), steps, out, z.size(3), z.size(4))
        ranges = _tap_ranges(z.size(1), steps, taps, pad)
        first = max(range(taps), key=lambda k: ranges[k][2])  # written, not added: one pass less
        a, b, n = ranges[first]
        y[:, a : a + n] = z[:, b : b + n, first * out : (first + 1) * out]
        y[:, :a] = 0
        y[:, a + n :] = 0
        for k, (a, b, n) in enumerate(ranges):
            if k != first:
                y[:, a : a + n] += z[:, b : b + n, k * out : (k + 1) * out]
        return y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        steps, taps, pad = ctx.steps, ctx.taps, ctx.pad
        batch, out, h, w = grad.size(0), grad.size(2), grad.size(3), grad.size(4)
        frames = torch.empty(
            batch * steps,
            taps * out,
            h,
            w,
            dtype=grad.dtype,
            device=grad.device,
            memory_format=torch.channels_last,
        )
        grad_z = frames.view(batch, steps, taps * out, h, w)
        for k, (a, b, n) in enumerate(_tap_ranges(steps, grad.size(1), taps, pad)):
            channels = slice(k * out, (k + 1) * out)
            grad_z[:, b : b + n, channels] = grad[:, a : a + n]
            grad_z[:, :b, channels] = 0
            grad_z[:, b + n :, channels] = 0
        return grad_z, None, None


def _tap_ranges(steps_in: int, steps_out: int, taps: int, pad: int) -> list[tuple[int, int, int]]:
    """Per tap k: (first output step, first input step, count) of output step s reading input
    step s + k - pad."""
    ranges = []
    for k in range(taps):
        a = max(pad - k, 0)
        b = a + k - pad
        ranges.append((a, b, max(min(steps_out - a, steps_in - b), 0)))
    return ranges


def _frames(x: torch.Tensor) -> torch.Tensor:
    """[B, T, C, H, W] -> its B * T frames [B * T, C, H, W], channels-last for oneDNN."""
    return x.flatten(0, 1).contiguous(memory_format=torch.channels_last)


def _conv(x: torch.Tensor, layer: PaddedConv3d) -> torch.Tensor:
    """PaddedConv3d on [B, T, C, H, W]."""
    conv = layer.conv
    weight = conv.weight
    b, t = x.size(0), x.size(1)
    if conv.kernel_size == (1, 1, 1) and conv.padding == (0, 0, 0) and conv.stride == (1, 1, 1):
        mixed = torch.matmul(weight.flatten(1), x.flatten(3))
        if conv.bias is not None:
            mixed = mixed + conv.bias[:, None]
        return mixed.view(b, t, -1, x.size(3), x.size(4))
    if layer.circular_width:
        pad = layer.circular_width
        x = torch.cat((x[..., -pad:], x, x[..., :pad]), dim=4)
    taps, pad_t = conv.kernel_size[0], conv.padding[0]
    out = weight.size(0)
    stacked = weight.permute(2, 0, 1, 3, 4).reshape(taps * out, weight.size(1), *weight.shape[3:])
    z = F.conv2d(
        _frames(x),
        stacked.contiguous(memory_format=torch.channels_last),
        None,
        conv.stride[1:],
        conv.padding[1:],
    )
    z = z.view(b, t, *z.shape[1:])
    y: torch.Tensor = _TapSum.apply(z, taps, pad_t)  # type: ignore[no-untyped-call]
    return y if conv.bias is None else y + conv.bias[:, None, None]


def _conv_transpose(x: torch.Tensor, conv: nn.ConvTranspose3d) -> torch.Tensor:
    """A (1, kH, kW) ConvTranspose3d on [B, T, C, H, W], frame by frame."""
    weight = conv.weight[:, :, 0].contiguous(memory_format=torch.channels_last)
    padding = cast(tuple[int, int, int], conv.padding)
    y = F.conv_transpose2d(
        _frames(x),
        weight,
        conv.bias,
        conv.stride[1:],
        padding[1:],
        conv.output_padding[1:],
    ).contiguous()
    return y.view(x.size(0), x.size(1), *y.shape[1:])


def _norm(x: torch.Tensor, norm: Norm3d) -> torch.Tensor:
    """The module's batch norm on [B, T, C, H, W], as [B * T, C, 1, H, W] (same statistics)."""
    y: torch.Tensor = norm(x.flatten(0, 1).unsqueeze(2))
    return y.view(x.shape)


def _eca(x: torch.Tensor, eca: ECA) -> torch.Tensor:
    """x [B, T, C, H, W] gated per (batch, step, channel) by its ECA."""
    c = x.size(2)
    means = x.mean(dim=(3, 4))
    taps = eca.conv.weight.reshape(-1)
    pad = (taps.numel() - 1) // 2
    padded = F.pad(means, (pad, pad))
    logits = padded[..., :c] * taps[0]
    for j in range(1, taps.numel()):
        logits = logits + padded[..., j : j + c] * taps[j]
    return x * torch.sigmoid(logits)[..., None, None]


def _activate(y: torch.Tensor, norm: Norm3d, eca: ECA) -> torch.Tensor:
    """Batch norm, LeakyReLU and ECA gating of a convolution's output [B, T, C, H, W]."""
    return _eca(F.leaky_relu_(_norm(y, norm), NEGATIVE_SLOPE), eca)


def _down(x: torch.Tensor, block: DownBlock) -> torch.Tensor:
    """DownBlock on [B, T, C, H, W]."""
    x = _activate(_conv(x, block.conv0), block.norm0, block.channel_attention_0)
    return _activate(_conv(x, block.conv1), block.norm1, block.channel_attention_1)


def _up(x: torch.Tensor, block: UpBlock, skip: torch.Tensor | None) -> torch.Tensor:
    """UpBlock on [B, T, C, H, W], fusing `skip` first where the block has a skip connection."""
    if block.skip:
        if skip is None:
            raise ValueError("this UpBlock fuses a skip connection but got none")
        x = torch.cat((x, skip), dim=2)
        x = _activate(_conv(x, block.conv_skip), block.norm_skip, block.channel_attention_skip)
    x = _activate(_conv_transpose(x, block.conv0), block.norm0, block.channel_attention_0)
    return _activate(_conv(x, block.conv1), block.norm1, block.channel_attention_1)


def _token_norm(tokens: torch.Tensor, norm: nn.BatchNorm1d) -> torch.Tensor:
    """The module's BatchNorm1d on tokens [B, N, C], run on a contiguous [B, C, N] copy."""
    y: torch.Tensor = norm(tokens.transpose(1, 2).contiguous())
    return y.transpose(1, 2)


def _axial(x: torch.Tensor, branch: AxialTransformer) -> torch.Tensor:
    """AxialTransformer on [B, T, C, H, W]."""
    skips = []
    for block in branch.downs():
        x = _down(x, block)
        skips.append(x)
    collapsed = branch.collapsed_dim  # W (4) or H (3), of size 1 now
    b, t, c = x.size(0), x.size(1), x.size(2)
    grid = x.squeeze(collapsed)  # [B, T, C, L]
    tokens = grid.transpose(2, 3).reshape(b, -1, c)  # a time-major sentence of T * L tokens
    weight = branch.convLast1.weight[..., 0]
    local = torch.relu(_token_norm(F.linear(tokens, weight), branch.bnLast1))
    attended = branch.transformer_encoder(tokens.transpose(0, 1)).transpose(0, 1)
    mixed = F.linear(torch.cat((local, attended), dim=2), branch.convLast2.weight[..., 0])
    mixed = torch.relu(_token_norm(mixed, branch.bnLast2))
    x = mixed.reshape(b, t, -1, c).transpose(2, 3).unsqueeze(collapsed)
    for up in branch.ups():
        x = _up(x, up, skips.pop())
    return x


class FastTrainingPCPNet(PCPNet):
    """PCPNet sharing the submodules of `model` (same names, same tensors), with a forward
    rewritten for training speed on the CPU."""

    def __init__(self, model: PCPNet) -> None:
        nn.Module.__init__(self)
        self.config = model.config
        self.skip_flags = list(model.skip_flags)
        for name, buffer in model.named_buffers(recurse=False):
            persistent = name not in model._non_persistent_buffers_set
            self.register_buffer(name, buffer, persistent=persistent)
        for name, parameter in model.named_parameters(recurse=False):
            self.register_parameter(name, parameter)
        for name, child in model.named_children():
            self.add_module(name, child)
        for module in self.modules():
            if isinstance(module, nn.Conv3d | nn.ConvTranspose3d):
                _check_conv(module)
        self.train(model.training)

    def forward(self, past_range: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(range in metres, mask logits), each [B, F, H, W], from raw ranges [B, C, P, H, W]."""
        check_input(past_range, self.config.input_channels)
        group = self.config.column_group
        grouped = group_columns(self.normalize(past_range), group)
        x = _conv(grouped.transpose(1, 2), self.input_layer)
        skips = []
        for layer, keep in zip(self.DownLayers, self.skip_flags, strict=True):
            x = _down(x, cast(DownBlock, layer))
            if keep:
                skips.append(x)
        x = torch.cat((_axial(x, self.Transformer_H), _axial(x, self.Transformer_W)), dim=2)
        x = _conv(_eca(x, self.channel_attention), self.mid_layer)
        for layer in self.UpLayers:
            up = cast(UpBlock, layer)
            x = _up(x, up, skips.pop() if up.skip else None)
        x = ungroup_columns(_conv(x, self.output_layer).transpose(1, 2), group)
        return self.outputs(x[:, 0], x[:, 1], past_range)


def fast_training_module(model: PCPNet) -> FastTrainingPCPNet:
    """`model` with the fast training forward: same parameters, buffers and state_dict keys."""
    return FastTrainingPCPNet(model)
