"""TorchScript export of a RangeNet++: raw channels in, class probabilities out, with metadata.

The exported module takes what the projection gives (metres and reflectance, -1 where a pixel is
empty), applies lidar-bonnetal's input scaling itself ((x - img_mean) / img_std per channel, 0 at
empty pixels, emptiness read from the range channel) and returns the softmax over the classes,
shape [B, C, H, W] in channels-last memory (strides of [B, H, W, C]), as the network computes it:
converting it to NCHW cost as much as the softmax itself, and its users want each pixel's classes
together (a 32FC<C> image is [H, W, C]; the arg-max reduces over them).
Rewrites for speed, none changing the function: batch norm folded into the preceding
convolution; the network restructured by inference.py (no concatenations, transposed
convolutions as convolutions, the full-resolution skip folded into the head); weights and
activations channels-last, the layout oneDNN's convolutions and pools are fastest in; the module
scripted and frozen (weights become constants, dropouts vanish), so that the loader's oneDNN graph
fuser (runtime.py) can fuse convolution + ReLU + add chains. `semantics.json` in the archive
describes the file: sensor geometry, input channels and their scaling, class names,
learning_map_inv, colours, backbone, provenance.
"""

import copy
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from pcpnet_ros import __version__
from pcpnet_ros.model_file import save_checked
from pcpnet_ros.range_image import EMPTY
from pcpnet_ros.semantics.bonnetal import CHANNELS, BonnetalModel
from pcpnet_ros.semantics.errors import SemanticModelError
from pcpnet_ros.semantics.inference import InferenceNetwork
from pcpnet_ros.semantics.rangenet import CAM, Fire, FireUp, RangeNet
from pcpnet_ros.semantics.runtime import METADATA_NAME, SemanticMetadata

__all__ = [
    "PARITY_TOLERANCE",
    "REWRITES",
    "InferenceRangeNet",
    "SemanticExportResult",
    "build_inference_module",
    "export_semantic_model",
    "fold_batch_norm",
    "normalise",
    "sample_channels",
]

PARITY_TOLERANCE = 1e-4
"""Max-abs difference of probabilities between the exported and the eager model accepted."""

REWRITES = (
    "input scaling inside (x - mean) / std, 0 where the range is empty",
    "batch norm folded into convolutions",
    "fire expands kept apart instead of concatenated (convolutions split by input part)",
    "transposed convolutions as (1, 3) convolutions and a view",
    "skip conv1b folded into the head",
    "channels-last weights and activations",
    "softmax over the contiguous class axis, probabilities returned channels-last",
    "scripted and frozen (weights constant, dropouts removed)",
)
"""What build_inference_module changes, as recorded in the metadata."""


def _fold_pair(module: nn.Module, conv_name: str, bn_name: str) -> None:
    """Fold module.<bn_name> (a BatchNorm2d) into module.<conv_name>, leaving an Identity."""
    conv, bn = getattr(module, conv_name), getattr(module, bn_name)
    if isinstance(bn, nn.BatchNorm2d):
        setattr(module, conv_name, fuse_conv_bn_eval(conv, bn))
        setattr(module, bn_name, nn.Identity())


def fold_batch_norm(network: RangeNet) -> RangeNet:
    """A copy of `network` (eval mode) with every batch norm folded into its convolution."""
    folded = copy.deepcopy(network).eval().float().cpu()
    with torch.no_grad():
        for module in folded.modules():
            if isinstance(module, Fire | FireUp):
                for name in ("squeeze", "expand1x1", "expand3x3"):
                    _fold_pair(module, name, f"{name}_bn")
            elif isinstance(module, CAM):
                _fold_pair(module, "squeeze", "squeeze_bn")
                _fold_pair(module, "unsqueeze", "unsqueeze_bn")
            elif isinstance(module, nn.Sequential):
                children = list(module)
                for i in range(len(children) - 1):
                    if isinstance(children[i], nn.Conv2d) and isinstance(
                        children[i + 1], nn.BatchNorm2d
                    ):
                        _fold_pair(module, str(i), str(i + 1))
    return folded


class InferenceRangeNet(nn.Module):
    """forward(channels [B, 1 or 5, H, W], raw, -1 empty) -> probabilities [B, classes, H, W]
    (channels-last memory).

    A range-only network takes [B, 1, H, W] ranges; any other takes all five projected channels
    (range, x, y, z, remission) and reads the ones it was trained on.
    """

    means: torch.Tensor
    stds: torch.Tensor

    def __init__(self, network: RangeNet, model: BonnetalModel) -> None:
        super().__init__()
        self.network = InferenceNetwork(fold_batch_norm(network)).to(
            memory_format=torch.channels_last  # type: ignore[call-overload]
        )
        indices = list(model.channel_indices)
        self.range_only = list(model.channels) == ["range"]
        self.input_channels = 1 if self.range_only else len(CHANNELS)
        self.indices = [0] if self.range_only else indices
        self.height = int(model.geometry["height"])
        self.width = int(model.geometry["width"])
        self.register_buffer("means", torch.tensor(model.means).view(1, -1, 1, 1))
        self.register_buffer("stds", torch.tensor(model.stds).view(1, -1, 1, 1))

    def forward(self, channels: torch.Tensor) -> torch.Tensor:
        if channels.dim() != 4 or channels.size(1) != self.input_channels:
            raise ValueError(
                f"this RangeNet wants [B, {self.input_channels}, H, W] raw channels, got "
                f"{list(channels.shape)}"
            )
        if channels.size(2) != self.height or channels.size(3) != self.width:
            raise ValueError(
                f"this RangeNet wants H, W = {[self.height, self.width]}, got "
                f"{[channels.size(2), channels.size(3)]}"
            )
        x = channels.to(torch.float32)
        valid = x[:, 0:1] > 0.0  # -1 marks an empty pixel; no real return has range <= 0
        selected = x if self.range_only else x[:, self.indices]
        normalised = ((selected - self.means) / self.stds) * valid
        normalised = normalised.contiguous(memory_format=torch.channels_last)
        # over the last axis of the contiguous [B, H, W, C] view: softmax(dim=1) would convert
        logits = self.network(normalised).permute(0, 2, 3, 1)
        return torch.softmax(logits, dim=-1).permute(0, 3, 1, 2)


def build_inference_module(network: RangeNet, model: BonnetalModel) -> torch.jit.ScriptModule:
    """The scripted, frozen inference rewrite of `network` (its weights are copied)."""
    with torch.no_grad():
        inference = InferenceRangeNet(network, model).eval()
        frozen: torch.jit.ScriptModule = torch.jit.freeze(torch.jit.script(inference))
        return frozen


def sample_channels(model: BonnetalModel, batch: int = 1, seed: int = 0) -> torch.Tensor:
    """A deterministic stand-in input: ranges 2-60 m, plausible x, y, z, remission, 10% empty."""
    generator = torch.Generator().manual_seed(seed)
    height, width = int(model.geometry["height"]), int(model.geometry["width"])
    shape = (batch, 1, height, width)
    ranges = 2.0 + 58.0 * torch.rand(shape, generator=generator)
    empty = torch.rand(shape, generator=generator) < 0.1
    if list(model.channels) == ["range"]:
        return torch.where(empty, torch.full_like(ranges, EMPTY), ranges)
    yaw = torch.linspace(torch.pi, -torch.pi, width).view(1, 1, 1, width)
    pitch = torch.linspace(0.05, -0.43, height).view(1, 1, height, 1)
    x = ranges * torch.cos(pitch) * torch.cos(yaw)
    y = ranges * torch.cos(pitch) * torch.sin(yaw)
    z = ranges * torch.sin(pitch)
    remission = torch.rand(shape, generator=generator)
    stacked = torch.cat((ranges, x, y, z, remission), dim=1)
    return torch.where(empty, torch.full_like(stacked, EMPTY), stacked)


def _max_abs(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max())


@dataclass(frozen=True)
class SemanticExportResult:
    """The written file, its metadata and the parity of the export against the eager model."""

    path: Path
    metadata: SemanticMetadata
    max_abs_probability: float


def normalise(channels: torch.Tensor, model: BonnetalModel) -> torch.Tensor:
    """lidar-bonnetal's input scaling in eager code: raw channels -> the network's input."""
    x = channels.float()
    valid = (x[:, 0:1] > 0).float()
    if x.size(1) != 1:
        x = x[:, list(model.channel_indices)]
    means = torch.tensor(model.means).view(1, -1, 1, 1)
    stds = torch.tensor(model.stds).view(1, -1, 1, 1)
    return (x - means) / stds * valid


def export_semantic_model(
    network: RangeNet,
    model: BonnetalModel,
    out: str | Path,
    check_input: torch.Tensor | None = None,
    log: Callable[[str], None] = print,
) -> SemanticExportResult:
    """Export `network` (with `model`'s description) to a TorchScript file, after checking it.

    `check_input` (raw channels [B, 1 or 5, H, W], default sample_channels) is what the parity
    self-check runs on. Raises SemanticModelError, leaving no file, when the export's
    probabilities differ from the eager network's by more than PARITY_TOLERANCE, or when the
    saved file does not reproduce them.
    """
    out = Path(out)
    inputs = sample_channels(model) if check_input is None else check_input.float()
    log("[1/4] rewriting for inference: " + "; ".join(REWRITES))
    scripted = build_inference_module(network, model)
    log(f"[2/4] checking against the eager model on an input of shape {list(inputs.shape)}")
    with torch.inference_mode():
        eager = copy.deepcopy(network).eval().float().cpu()(normalise(inputs, model))
        try:
            exported = scripted(inputs)
        except RuntimeError as failure:
            raise SemanticModelError(
                f"the exported module fails on the check input: {failure}"
            ) from None
    error = _max_abs(exported, eager)
    if not error <= PARITY_TOLERANCE:
        raise SemanticModelError(
            f"export does not match the eager model: max |probability diff| {error:.3g} > "
            f"{PARITY_TOLERANCE}"
        )
    metadata = SemanticMetadata(
        backbone=model.config.backbone,
        geometry=dict(model.geometry),
        channels=model.channels,
        input_channels=1 if list(model.channels) == ["range"] else len(CHANNELS),
        means=model.means,
        stds=model.stds,
        class_names=model.class_names,
        learning_map_inv=dict(model.learning_map_inv),
        colours_rgb=model.colours_rgb,
        weights=model.provenance(),
        export={
            "pcpnet_ros_version": __version__,
            "torch_version": torch.__version__.split("+")[0],
            "rewrites": list(REWRITES),
            "parity": {"input_shape": list(inputs.shape), "max_abs_probability": error},
        },
    )
    metadata.validate()
    log("[3/4] serialising with its metadata and checking the saved module reproduces it")
    log(f"[4/4] writing {out} (atomically)")
    save_checked(
        scripted,
        inputs,
        exported,
        {METADATA_NAME: metadata.to_json()},
        out,
        SemanticModelError,
        tolerance=PARITY_TOLERANCE / 10,
    )
    return SemanticExportResult(out, metadata, error)
