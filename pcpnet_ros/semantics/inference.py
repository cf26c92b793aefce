"""A RangeNet++ (batch norms folded) rewritten for a faster TorchScript export on CPU; each
rewrite is exact up to float rounding, and inference-only (the training network is untouched).

Profiled on the exported SqueezeSegV2 (2 threads, oneDNN graph fusion on), the plain network
spends about a sixth of its time in torch.cat joining the two expand halves of each fire
module, and a tenth in the decoder's transposed convolutions and skip adds, which the oneDNN
fuser leaves out. The rewrites:

- activations stay as their channel groups (Parts) instead of being concatenated; a
  convolution of Parts is one convolution per part, summed (the sums fuse into them), and pools,
  CAM gates and skip adds work part by part;
- where a decoder stage's skip is one tensor (conv1a's output), its expand 1x1 and expand 3x3
  become one 3x3 convolution (the 1x1 kernel at the centre of a zero one), giving one part
  (elsewhere the extra multiply-adds cost more than they save: measured);
- the (1, 4) stride-(1, 2) transposed convolution becomes a (1, 3) convolution giving the even
  and odd output columns as 2C channels, which in channels-last memory already are the 2W-wide
  output (a view), with the ReLU fused;
- the full-resolution skip conv1b (64 channels from the input) is not computed: the head is
  linear, so head(y + conv1b(x)) = head(y) + a 3x3 convolution of [x, 1] by the composed
  kernels.

`benchmark semantics` measures them against the plain export in the same process.
The structure is fixed when built (no branches on Parts at run time): an unprofiled branch makes
the oneDNN fuser fail ("bad optional access"). A 7x7 stride-1 max pool as a (1, 7) then a (7, 1)
pool was measured too: slower in oneDNN (the pools are memory-bound).
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from pcpnet_ros.semantics.rangenet import CAM, Fire, FireUp, RangeNet

__all__ = [
    "InferenceNetwork",
    "Parts",
    "PartsFire",
    "PartsStage",
    "SplitConv",
    "UpsampleConv",
    "merge_expands",
    "skip_head",
    "upsample_conv",
]

Parts = list[torch.Tensor]
"""An activation kept as its channel groups, in order: the tensor it stands for is their
concatenation along the channels, which is never built."""


def _bias(conv: nn.Conv2d | nn.ConvTranspose2d) -> torch.Tensor:
    """The bias of `conv`, zeros where it has none."""
    if conv.bias is None:
        return torch.zeros(conv.out_channels)
    return conv.bias.detach()


def _conv2d(weight: torch.Tensor, bias: torch.Tensor | None, padding: tuple[int, int]) -> nn.Conv2d:
    """A stride-1 Conv2d holding copies of `weight` [out, in, kh, kw] and `bias`."""
    out_channels, in_channels, kh, kw = weight.shape
    conv = nn.Conv2d(in_channels, out_channels, (kh, kw), padding=padding, bias=bias is not None)
    with torch.no_grad():
        conv.weight.copy_(weight)
        if conv.bias is not None and bias is not None:
            conv.bias.copy_(bias)
    return conv


def merge_expands(expand1x1: nn.Conv2d, expand3x3: nn.Conv2d) -> nn.Conv2d:
    """One 3x3 convolution computing cat(expand1x1(x), expand3x3(x)) along the channels."""
    weight = torch.zeros(expand1x1.out_channels, expand1x1.in_channels, 3, 3)
    weight[:, :, 1:2, 1:2] = expand1x1.weight.detach()
    return _conv2d(
        torch.cat((weight, expand3x3.weight.detach())),
        torch.cat((_bias(expand1x1), _bias(expand3x3))),
        (1, 1),
    )


def upsample_conv(upconv: nn.ConvTranspose2d) -> nn.Conv2d:
    """A (1, 3) convolution whose 2C output channels are the even (first C) and odd (last C)
    output columns of `upconv`, a (1, 4) stride-(1, 2) padding-(0, 1) transposed convolution.

    Output column 2j is x[j] k[1] + x[j - 1] k[3]; column 2j + 1 is x[j + 1] k[0] + x[j] k[2]
    (k[t] the transposed kernel's tap t, x zero outside the image)."""
    if (
        upconv.kernel_size != (1, 4)
        or upconv.stride != (1, 2)
        or upconv.padding != (0, 1)
        or upconv.output_padding != (0, 0)
        or upconv.groups != 1
        or upconv.dilation != (1, 1)
    ):
        raise ValueError(f"not a (1, 4) stride-(1, 2) padding-(0, 1) upsampling: {upconv}")
    k = upconv.weight.detach().transpose(0, 1)  # [out, in, 1, 4]
    weight = torch.zeros(2 * k.size(0), k.size(1), 1, 3)
    c = k.size(0)
    weight[:c, ..., 0], weight[:c, ..., 1] = k[..., 3], k[..., 1]
    weight[c:, ..., 1], weight[c:, ..., 2] = k[..., 2], k[..., 0]
    return _conv2d(weight, _bias(upconv).repeat(2), (0, 1))


class UpsampleConv(nn.Module):
    """relu(upconv(x)), [B, C, H, W] -> [B, C, H, 2W], via upsample_conv and a view.

    Channels-last [B, 2C, H, W] with channels (phase, c) lies in memory as [B, H, W, 2, C],
    which is channels-last [B, C, H, 2W]: the view copies nothing (the result is channels-last).
    """

    def __init__(self, upconv: nn.ConvTranspose2d) -> None:
        super().__init__()
        self.conv = upsample_conv(upconv)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.conv(x)).contiguous(memory_format=torch.channels_last)
        b, c2, h, w = y.shape
        return y.permute(0, 2, 3, 1).reshape(b, h, 2 * w, c2 // 2).permute(0, 3, 1, 2)


class SplitConv(nn.Module):
    """conv(cat(parts)) as the sum of one convolution per part (the first has the bias)."""

    def __init__(self, conv: nn.Conv2d, sizes: list[int]) -> None:
        super().__init__()
        if sum(sizes) != conv.in_channels or conv.groups != 1 or conv.stride != (1, 1):
            raise ValueError(f"cannot split {conv} into input groups {sizes}")
        padding = conv.padding
        if not isinstance(padding, tuple):
            raise ValueError(f"cannot split {conv}: padding {padding!r}")
        weights = torch.split(conv.weight.detach(), sizes, dim=1)
        self.convs = nn.ModuleList(
            _conv2d(w, _bias(conv) if i == 0 else None, (padding[0], padding[1]))
            for i, w in enumerate(weights)
        )

    def forward(self, parts: Parts) -> torch.Tensor:
        result = parts[0]
        for i, conv in enumerate(self.convs):
            result = conv(parts[i]) if i == 0 else result + conv(parts[i])
        return result


def _check_folded(module: nn.Module, names: tuple[str, ...]) -> None:
    """ValueError unless every module.<name>_bn is an Identity (batch norm folded away)."""
    if not all(isinstance(getattr(module, f"{name}_bn"), nn.Identity) for name in names):
        raise ValueError("fold the batch norms first (export.fold_batch_norm)")


class PartsFire(nn.Module):
    """A folded Fire / FireUp on Parts: squeeze (a SplitConv), for a FireUp the upsampling,
    then the two expands as they are (two parts out, no concatenation) or, with `merge`, as one
    convolution (one part out)."""

    def __init__(self, fire: Fire | FireUp, sizes: list[int], merge: bool) -> None:
        super().__init__()
        _check_folded(fire, ("squeeze", "expand1x1", "expand3x3"))
        self.squeeze = SplitConv(fire.squeeze, sizes)
        self.upsample: nn.Module = (
            UpsampleConv(fire.upconv) if isinstance(fire, FireUp) else nn.Identity()
        )
        expands = (
            [merge_expands(fire.expand1x1, fire.expand3x3)]
            if merge
            else [copy.deepcopy(fire.expand1x1), copy.deepcopy(fire.expand3x3)]
        )
        self.expands = nn.ModuleList(expands)
        self.sizes = [e.out_channels for e in expands]

    def forward(self, parts: Parts) -> Parts:
        x = self.upsample(torch.relu(self.squeeze(parts)))
        result: Parts = []
        for expand in self.expands:
            result.append(torch.relu(expand(x)))
        return result

    def forward_add(self, parts: Parts, skip: Parts) -> Parts:
        """forward(parts) + skip, part by part (skip has the same channel groups), written as a
        loop over the expands, which TorchScript unrolls, so that each add fuses into its
        convolution."""
        x = self.upsample(torch.relu(self.squeeze(parts)))
        result: Parts = []
        for i, expand in enumerate(self.expands):
            result.append(torch.relu(expand(x)) + skip[i])
        return result


class PartsCAM(nn.Module):
    """A folded CAM on Parts: each part pooled, squeezed together, gated by its own unsqueeze."""

    def __init__(self, cam: CAM, sizes: list[int]) -> None:
        super().__init__()
        _check_folded(cam, ("squeeze", "unsqueeze"))
        self.pools = nn.ModuleList(copy.deepcopy(cam.pool) for _ in sizes)
        self.squeeze = SplitConv(cam.squeeze, sizes)
        weights = torch.split(cam.unsqueeze.weight.detach(), sizes)
        biases = torch.split(_bias(cam.unsqueeze), sizes)
        self.unsqueezes = nn.ModuleList(
            _conv2d(w, b, (0, 0)) for w, b in zip(weights, biases, strict=True)
        )
        self.sizes = sizes

    def forward(self, parts: Parts) -> Parts:
        pooled: Parts = []
        for i, pool in enumerate(self.pools):
            pooled.append(pool(parts[i]))
        y = torch.relu(self.squeeze(pooled))
        result: Parts = []
        for i, unsqueeze in enumerate(self.unsqueezes):
            result.append(parts[i] * torch.sigmoid(unsqueeze(y)))
        return result


class PartsPool(nn.Module):
    """A max pool of each part (one module per part: TorchScript unrolls loops over them)."""

    def __init__(self, pool: nn.MaxPool2d, sizes: list[int]) -> None:
        super().__init__()
        self.pools = nn.ModuleList(copy.deepcopy(pool) for _ in sizes)
        self.sizes = sizes

    def forward(self, parts: Parts) -> Parts:
        result: Parts = []
        for i, pool in enumerate(self.pools):
            result.append(pool(parts[i]))
        return result


class PartsStage(nn.Module):
    """An encoder stage (pools, Fires, CAMs) rebuilt on Parts; `sizes` are its output groups."""

    def __init__(self, stage: nn.Sequential, sizes: list[int]) -> None:
        super().__init__()
        modules: list[PartsFire | PartsCAM | PartsPool] = []
        for module in stage:
            if isinstance(module, Fire):
                modules.append(PartsFire(module, sizes, False))
            elif isinstance(module, CAM):
                modules.append(PartsCAM(module, sizes))
            elif isinstance(module, nn.MaxPool2d):
                modules.append(PartsPool(module, sizes))
            else:
                raise ValueError(f"unexpected module in an encoder stage: {module}")
            sizes = modules[-1].sizes
        self.layers = nn.ModuleList(modules)
        self.sizes = sizes

    def forward(self, parts: Parts) -> Parts:
        for layer in self.layers:
            parts = layer(parts)
        return parts


def _only_conv(module: nn.Module) -> nn.Conv2d:
    """The convolution of `module`: itself, or the only one in a (folded) Sequential."""
    convs = [m for m in module.modules() if isinstance(m, nn.Conv2d)]
    if len(convs) != 1:
        raise ValueError(f"expected one convolution in {module}")
    return convs[0]


def skip_head(head: nn.Conv2d, conv1b: nn.Conv2d) -> nn.Conv2d:
    """head(conv1b(x)) less the head's bias, as a convolution of [x, 1] (x and a channel of ones,
    both zero-padded: at the borders the head sees conv1b's bias only inside the image)."""
    w1 = conv1b.weight.detach()[:, :, 0, 0]  # [64, C_in]
    kernel = head.weight.detach()
    composed = torch.einsum("omyx,mc->ocyx", kernel, w1)
    bias = torch.einsum("omyx,m->oyx", kernel, _bias(conv1b)).unsqueeze(1)
    padding = head.padding
    if not isinstance(padding, tuple):
        raise ValueError(f"cannot compose {head}: padding {padding!r}")
    return _conv2d(torch.cat((composed, bias), dim=1), None, (padding[0], padding[1]))


class InferenceNetwork(nn.Module):
    """A folded RangeNet rewritten as above: normalised input -> logits, as RangeNet.logits."""

    def __init__(self, folded: RangeNet) -> None:
        super().__init__()
        backbone, decoder = folded.backbone, folded.decoder
        self.conv1a = copy.deepcopy(backbone.conv1a).eval()
        self.fire23 = PartsStage(backbone.fire23, [64])
        self.fire45 = PartsStage(backbone.fire45, self.fire23.sizes)
        self.fire6789 = PartsStage(backbone.fire6789, self.fire45.sizes)
        s2, s3, sizes = self.fire23.sizes, self.fire45.sizes, self.fire6789.sizes
        ups = []
        stages = (decoder.firedec10, decoder.firedec11, decoder.firedec12)
        for up, skip in zip(stages, (s3, s2, [64]), strict=True):
            # a stage's parts must be its skip's: merged exactly where the skip is one part
            ups.append(PartsFire(up, sizes, len(skip) == 1))
            sizes = ups[-1].sizes
            if sizes != skip:
                raise ValueError(f"decoder parts {sizes} do not match the skip's {skip}")
        ups.append(PartsFire(decoder.firedec13, sizes, False))
        sizes = ups[-1].sizes
        self.firedec10, self.firedec11, self.firedec12, self.firedec13 = ups
        head = _only_conv(folded.head)
        aux = skip_head(head, _only_conv(backbone.conv1b))
        joint = _conv2d(
            torch.cat((head.weight.detach(), aux.weight.detach()), dim=1), _bias(head), (1, 1)
        )
        self.head = SplitConv(joint, [*sizes, aux.in_channels])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s1 = self.conv1a(x)
        s2 = self.fire23([s1])
        s3 = self.fire45(s2)
        y = self.firedec10.forward_add(self.fire6789(s3), s3)
        y = self.firedec11.forward_add(y, s2)
        y = self.firedec12.forward_add(y, [s1])
        parts = self.firedec13(y)
        parts.append(torch.cat((x, torch.ones_like(x[:, :1])), dim=1))
        logits: torch.Tensor = self.head(parts)
        return logits
