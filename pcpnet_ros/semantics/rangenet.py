"""RangeNet++ networks with a SqueezeSeg or SqueezeSegV2 backbone, as lidar-bonnetal builds them.

Module names and shapes are lidar-bonnetal's, so its three state dicts (backbone,
segmentation_decoder, segmentation_head) load unchanged. The encoder halves the width four times
(output stride 16, height kept); the input of every halving stage is kept as the skip its
decoder stage adds back. SqueezeSegV2 has batch norm after every convolution and CAM attention
in the first two stages; SqueezeSeg (version 1) has neither. Dropouts exist only for the names:
they are inactive in eval mode.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

__all__ = [
    "BACKBONES",
    "CAM",
    "Fire",
    "FireUp",
    "RangeNet",
    "RangeNetConfig",
    "SqueezeSegBackbone",
    "SqueezeSegDecoder",
]

BACKBONES = ("squeezeseg", "squeezesegV2")
"""Backbone names (arch_cfg.yaml `backbone.name`) this module builds."""


@dataclass(frozen=True)
class RangeNetConfig:
    """What the architecture depends on: backbone, input channels, classes, dropouts."""

    backbone: str = "squeezesegV2"
    in_channels: int = 1
    n_classes: int = 20
    dropout: float = 0.01
    head_dropout: float = 0.01

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(
                f"backbone {self.backbone!r} is not supported yet (supported: "
                f"{', '.join(BACKBONES)})"
            )
        if not 1 <= self.in_channels <= 5 or self.n_classes < 1:
            raise ValueError(
                f"need 1..5 input channels and at least one class, got {self.in_channels} and "
                f"{self.n_classes}"
            )

    @property
    def batch_norm(self) -> bool:
        """True for SqueezeSegV2 (batch norm and CAM), False for SqueezeSeg."""
        return self.backbone == "squeezesegV2"


def _bn(channels: int, enabled: bool) -> nn.Module:
    """BatchNorm2d, or nothing where the architecture (SqueezeSeg) has none."""
    return nn.BatchNorm2d(channels) if enabled else nn.Identity()


class CAM(nn.Module):
    """Context aggregation: x * sigmoid(BN(1x1(ReLU(BN(1x1(maxpool7(x))))))), c -> c/16 -> c."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.pool = nn.MaxPool2d(7, 1, 3)
        self.squeeze = nn.Conv2d(channels, channels // 16, 1)
        self.squeeze_bn = nn.BatchNorm2d(channels // 16)
        self.unsqueeze = nn.Conv2d(channels // 16, channels, 1)
        self.unsqueeze_bn = nn.BatchNorm2d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.squeeze_bn(self.squeeze(self.pool(x))))
        return x * torch.sigmoid(self.unsqueeze_bn(self.unsqueeze(y)))


class Fire(nn.Module):
    """SqueezeNet fire module: squeeze 1x1, then cat(expand 1x1, expand 3x3), each + BN + ReLU."""

    def __init__(
        self, inplanes: int, squeeze: int, expand1x1: int, expand3x3: int, batch_norm: bool
    ) -> None:
        super().__init__()
        self.squeeze = nn.Conv2d(inplanes, squeeze, 1)
        self.squeeze_bn = _bn(squeeze, batch_norm)
        self.expand1x1 = nn.Conv2d(squeeze, expand1x1, 1)
        self.expand1x1_bn = _bn(expand1x1, batch_norm)
        self.expand3x3 = nn.Conv2d(squeeze, expand3x3, 3, padding=1)
        self.expand3x3_bn = _bn(expand3x3, batch_norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.squeeze_bn(self.squeeze(x)))
        return torch.cat(
            (
                torch.relu(self.expand1x1_bn(self.expand1x1(x))),
                torch.relu(self.expand3x3_bn(self.expand3x3(x))),
            ),
            dim=1,
        )


class FireUp(nn.Module):
    """Decoder fire module: squeeze, a transposed conv doubling the width (+ ReLU), expands."""

    def __init__(
        self, inplanes: int, squeeze: int, expand1x1: int, expand3x3: int, batch_norm: bool
    ) -> None:
        super().__init__()
        self.squeeze = nn.Conv2d(inplanes, squeeze, 1)
        self.squeeze_bn = _bn(squeeze, batch_norm)
        self.upconv = nn.ConvTranspose2d(squeeze, squeeze, (1, 4), (1, 2), (0, 1))
        self.expand1x1 = nn.Conv2d(squeeze, expand1x1, 1)
        self.expand1x1_bn = _bn(expand1x1, batch_norm)
        self.expand3x3 = nn.Conv2d(squeeze, expand3x3, 3, padding=1)
        self.expand3x3_bn = _bn(expand3x3, batch_norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.squeeze_bn(self.squeeze(x)))
        x = torch.relu(self.upconv(x))
        return torch.cat(
            (
                torch.relu(self.expand1x1_bn(self.expand1x1(x))),
                torch.relu(self.expand3x3_bn(self.expand3x3(x))),
            ),
            dim=1,
        )


def _pool() -> nn.MaxPool2d:
    """The 3x3 max pool that halves the width (stride (1, 2)) at the start of a stage."""
    return nn.MaxPool2d(3, (1, 2), 1)


class SqueezeSegBackbone(nn.Module):
    """Encoder: (features [B, 512, H, W/16], skips at W, W/2, W/4, W/8) from normalised input."""

    def __init__(self, config: RangeNetConfig) -> None:
        super().__init__()
        bn = config.batch_norm
        cin = config.in_channels
        if bn:
            self.conv1a: nn.Module = nn.Sequential(
                nn.Conv2d(cin, 64, 3, (1, 2), 1), nn.BatchNorm2d(64), nn.ReLU(), CAM(64)
            )
            self.conv1b: nn.Module = nn.Sequential(nn.Conv2d(cin, 64, 1), nn.BatchNorm2d(64))
            self.fire23 = nn.Sequential(
                _pool(), Fire(64, 16, 64, 64, bn), CAM(128), Fire(128, 16, 64, 64, bn), CAM(128)
            )
        else:
            self.conv1a = nn.Sequential(nn.Conv2d(cin, 64, 3, (1, 2), 1), nn.ReLU())
            self.conv1b = nn.Conv2d(cin, 64, 1)
            self.fire23 = nn.Sequential(
                _pool(), Fire(64, 16, 64, 64, bn), Fire(128, 16, 64, 64, bn)
            )
        self.fire45 = nn.Sequential(
            _pool(), Fire(128, 32, 128, 128, bn), Fire(256, 32, 128, 128, bn)
        )
        self.fire6789 = nn.Sequential(
            _pool(),
            Fire(256, 48, 192, 192, bn),
            Fire(384, 48, 192, 192, bn),
            Fire(384, 64, 256, 256, bn),
            Fire(512, 64, 256, 256, bn),
        )
        self.dropout = nn.Dropout2d(config.dropout)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        skips = [self.conv1b(x)]
        x = self.conv1a(x)
        skips.append(x)
        x = self.dropout(self.fire23(x))
        skips.append(x)
        x = self.dropout(self.fire45(x))
        skips.append(x)
        return self.dropout(self.fire6789(x)), skips


class SqueezeSegDecoder(nn.Module):
    """Decoder: four FireUp stages back to full width, each plus the skip of its resolution."""

    def __init__(self, config: RangeNetConfig) -> None:
        super().__init__()
        bn = config.batch_norm
        self.firedec10 = FireUp(512, 64, 128, 128, bn)
        self.firedec11 = FireUp(256, 32, 64, 64, bn)
        self.firedec12 = FireUp(128, 16, 32, 32, bn)
        self.firedec13 = FireUp(64, 16, 32, 32, bn)
        self.dropout = nn.Dropout2d(config.dropout)

    def forward(self, x: torch.Tensor, skips: list[torch.Tensor]) -> torch.Tensor:
        x = self.firedec10(x) + skips[3]
        x = self.firedec11(x) + skips[2]
        x = self.firedec12(x) + skips[1]
        x = self.firedec13(x) + skips[0]
        result: torch.Tensor = self.dropout(x)
        return result


class RangeNet(nn.Module):
    """RangeNet++: normalised channels [B, C_in, H, W] -> class probabilities [B, classes, H, W].

    H must be what the weights were trained on only for good results; W must be a multiple of 16.
    """

    def __init__(self, config: RangeNetConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = SqueezeSegBackbone(config)
        self.decoder = SqueezeSegDecoder(config)
        self.head = nn.Sequential(
            nn.Dropout2d(config.head_dropout), nn.Conv2d(64, config.n_classes, 3, padding=1)
        )

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """The head's output before the softmax."""
        features, skips = self.backbone(x)
        result: torch.Tensor = self.head(self.decoder(features, skips))
        return result

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.logits(x), dim=1)

    def part_state_dicts(self) -> dict[str, dict[str, torch.Tensor]]:
        """The three state dicts under lidar-bonnetal's file names."""
        return {
            "backbone": self.backbone.state_dict(),
            "segmentation_decoder": self.decoder.state_dict(),
            "segmentation_head": self.head.state_dict(),
        }

    def load_parts(self, parts: dict[str, dict[str, torch.Tensor]]) -> None:
        """Load lidar-bonnetal's three state dicts (strict: every key and shape must match)."""
        self.backbone.load_state_dict(parts["backbone"])
        self.decoder.load_state_dict(parts["segmentation_decoder"])
        self.head.load_state_dict(parts["segmentation_head"])
