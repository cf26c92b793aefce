"""Safe loading of a lidar-bonnetal (RangeNet++) model directory.

A directory holds arch_cfg.yaml, data_cfg.yaml and three files written by torch.save:
backbone, segmentation_decoder, segmentation_head. lidar-bonnetal saves each part's
`state_dict()` (an OrderedDict of tensors; the published files are the legacy pre-1.6 format,
saved from CUDA), so `torch.load(weights_only=True, map_location="cpu")` reads them and no class
has to be unpickled. A file holding a whole pickled module (some forks save `torch.save(model)`)
is refused, not unpickled: that would import and run the fork's code. Configuration files are
read with yaml.safe_load.
"""

from __future__ import annotations

import pickle
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import yaml

from pcpnet_ros.model_file import sha256_of
from pcpnet_ros.semantics.errors import BonnetalError
from pcpnet_ros.semantics.rangenet import BACKBONES, RangeNet, RangeNetConfig

__all__ = [
    "ARCH_CFG",
    "CHANNELS",
    "DATA_CFG",
    "WEIGHT_FILES",
    "BonnetalModel",
    "load_bonnetal",
    "read_bonnetal",
]

ARCH_CFG = "arch_cfg.yaml"
DATA_CFG = "data_cfg.yaml"
WEIGHT_FILES = ("backbone", "segmentation_decoder", "segmentation_head")
"""The three weight files of a model directory, one per part of the network."""

CHANNELS = ("range", "x", "y", "z", "remission")
"""lidar-bonnetal's projected channels in its order (img_means / img_stds have one each)."""

_DEPTH_KEYS = {"range": (0,), "xyz": (1, 2, 3), "remission": (4,)}
"""arch_cfg.yaml `input_depth` switches -> the channel indices they select."""


@dataclass(frozen=True)
class BonnetalModel:
    """What a lidar-bonnetal directory says: architecture, input channels and their scaling,
    sensor geometry, classes, and the weights of its three parts."""

    path: Path
    config: RangeNetConfig
    channels: tuple[str, ...]
    means: tuple[float, ...]
    stds: tuple[float, ...]
    geometry: dict[str, float | int]
    class_names: tuple[str, ...]
    learning_map_inv: dict[int, int]
    colours_rgb: tuple[tuple[int, int, int], ...]
    parts: dict[str, dict[str, torch.Tensor]]
    sha256: dict[str, str]

    @property
    def channel_indices(self) -> tuple[int, ...]:
        """Indices into CHANNELS of the channels the network reads."""
        return tuple(CHANNELS.index(name) for name in self.channels)

    def build(self) -> RangeNet:
        """The network with these weights, in eval mode."""
        network = RangeNet(self.config)
        network.load_parts(self.parts)
        return network.eval()

    def provenance(self) -> dict[str, Any]:
        """Where the weights came from, for model-file metadata."""
        return {
            "source": "lidar-bonnetal",
            "directory": self.path.name,
            "sha256": dict(self.sha256),
        }


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise BonnetalError(f"{path}: missing (a lidar-bonnetal model directory needs it)")
    try:
        content = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError, OSError) as error:
        raise BonnetalError(f"{path}: not readable YAML: {error}") from None
    if not isinstance(content, dict):
        raise BonnetalError(f"{path}: not a YAML mapping")
    return content


def _get(content: Mapping[str, Any], path: Path, *keys: str) -> Any:
    """content[keys[0]][keys[1]]..., or a BonnetalError naming the file and the missing key."""
    value: Any = content
    for depth, key in enumerate(keys):
        if not isinstance(value, Mapping) or key not in value:
            raise BonnetalError(f"{path}: lacks {'.'.join(keys[: depth + 1])}")
        value = value[key]
    return value


def _check_archive(path: Path) -> None:
    """Refuse empty, foreign and (for zip files) damaged files: torch.load checks no CRCs."""
    with path.open("rb") as stream:
        head = stream.read(2)
    if zipfile.is_zipfile(path):
        try:
            with zipfile.ZipFile(path) as archive:
                bad = archive.testzip()
        except (zipfile.BadZipFile, OSError, EOFError, ValueError) as error:
            raise BonnetalError(f"{path}: corrupt weight file: {error}") from None
        if bad is not None:
            raise BonnetalError(f"{path}: corrupt weight file: checksum mismatch in {bad!r}")
    elif len(head) < 2 or head[0] != 0x80:  # a legacy torch.save file starts with a pickle
        raise BonnetalError(
            f"{path}: not a PyTorch weight file"
            + (" (the file is empty)" if not head else " (neither a zip archive nor a pickle)")
        )


def _load_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """A weight file's state dict, unpickled with torch's weights-only unpickler."""
    if not path.is_file():
        raise BonnetalError(f"{path}: missing (a lidar-bonnetal model directory needs it)")
    _check_archive(path)
    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        lines = [line.strip() for line in str(error).splitlines() if line.strip()]
        reason = next((line for line in lines if "GLOBAL" in line or "Unsupported" in line), "")
        raise BonnetalError(
            f"{path}: refused to unpickle: it holds Python objects other than tensors and plain "
            "containers (a whole pickled module?), which could run code; re-save it as "
            f"module.state_dict() with lidar-bonnetal ({reason or lines[0] if lines else ''})"
        ) from None
    except Exception as error:  # the unpickler fails in many ways on damaged or foreign bytes
        first = str(error).strip().splitlines()
        raise BonnetalError(
            f"{path}: not a readable PyTorch weight file (corrupt or truncated): "
            f"{first[0] if first else type(error).__name__}"
        ) from None
    if not isinstance(content, Mapping) or not all(
        isinstance(value, torch.Tensor) for value in content.values()
    ):
        raise BonnetalError(f"{path}: not a state dict of tensors (a {type(content).__name__})")
    return {str(key): value for key, value in content.items()}


def _check_weights(
    directory: Path, config: RangeNetConfig, parts: dict[str, dict[str, torch.Tensor]]
) -> None:
    """Same keys and shapes as RangeNet(config), or a BonnetalError listing the differences."""
    expected = RangeNet(config).part_state_dicts()
    for name in WEIGHT_FILES:
        want = {key: tuple(value.shape) for key, value in expected[name].items()}
        have = {key: tuple(value.shape) for key, value in parts[name].items()}
        missing = [key for key in want if key not in have]
        unexpected = [key for key in have if key not in want]
        wrong = [
            f"{key} {have[key]} != {want[key]}"
            for key in want
            if have.get(key, want[key]) != want[key]
        ]
        problems = [
            f"{label}: {', '.join(items[:4])}" + (f", ... ({len(items)} in all)" * (len(items) > 4))
            for label, items in (
                ("missing", missing),
                ("unexpected", unexpected),
                ("wrong shape", wrong),
            )
            if items
        ]
        if problems:
            raise BonnetalError(
                f"{directory / name}: does not fit a {config.backbone} with {config.in_channels} "
                f"input channels and {config.n_classes} classes: " + "; ".join(problems)
            )


def _channels(arch: Mapping[str, Any], path: Path) -> tuple[str, ...]:
    depth = _get(arch, path, "backbone", "input_depth")
    if not isinstance(depth, Mapping):
        raise BonnetalError(f"{path}: backbone.input_depth is not a mapping")
    indices = [i for key, idx in _DEPTH_KEYS.items() if depth.get(key) for i in idx]
    if not indices:
        raise BonnetalError(f"{path}: backbone.input_depth selects no input channel")
    return tuple(CHANNELS[i] for i in indices)


def _floats(value: Any, path: Path, key: str, count: int) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != count:
        raise BonnetalError(f"{path}: {key} must be a list of {count} numbers, got {value!r}")
    try:
        return tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise BonnetalError(f"{path}: {key} must be a list of {count} numbers") from None


def read_bonnetal(directory: str | Path) -> BonnetalModel:
    """Read a lidar-bonnetal model directory; BonnetalError naming the file at fault."""
    directory = Path(directory)
    if not directory.is_dir():
        raise BonnetalError(f"{directory}: no such lidar-bonnetal model directory")
    arch_path, data_path = directory / ARCH_CFG, directory / DATA_CFG
    arch = _read_yaml(arch_path)
    data = _read_yaml(data_path)
    backbone = str(_get(arch, arch_path, "backbone", "name"))
    if backbone not in BACKBONES:
        raise BonnetalError(
            f"{arch_path}: backbone {backbone!r} is not supported yet (supported: "
            f"{', '.join(BACKBONES)})"
        )
    decoder = str(_get(arch, arch_path, "decoder", "name"))
    if decoder != backbone:
        raise BonnetalError(
            f"{arch_path}: decoder {decoder!r} does not match backbone {backbone!r}"
        )
    head = str(_get(arch, arch_path, "head", "name"))
    if head != "segmentation":
        raise BonnetalError(f"{arch_path}: head {head!r} is not supported (only 'segmentation')")
    crf = arch.get("post", {}).get("CRF", {}) if isinstance(arch.get("post"), dict) else {}
    if isinstance(crf, dict) and crf.get("use"):
        raise BonnetalError(f"{arch_path}: post.CRF.use is true; the CRF is not supported")
    output_stride = arch["backbone"].get("OS", 16)
    if output_stride != 16:
        raise BonnetalError(f"{arch_path}: backbone.OS {output_stride} is not supported (16)")
    channels = _channels(arch, arch_path)
    sensor = _get(arch, arch_path, "dataset", "sensor")
    means = _floats(_get(sensor, arch_path, "img_means"), arch_path, "img_means", len(CHANNELS))
    stds = _floats(_get(sensor, arch_path, "img_stds"), arch_path, "img_stds", len(CHANNELS))
    if min(stds) <= 0:
        raise BonnetalError(f"{arch_path}: img_stds must be positive, got {list(stds)}")
    try:
        geometry: dict[str, float | int] = {
            "height": int(_get(sensor, arch_path, "img_prop", "height")),
            "width": int(_get(sensor, arch_path, "img_prop", "width")),
            "fov_up_deg": float(_get(sensor, arch_path, "fov_up")),
            "fov_down_deg": float(_get(sensor, arch_path, "fov_down")),
        }
    except (TypeError, ValueError) as error:
        raise BonnetalError(f"{arch_path}: bad dataset.sensor: {error}") from None
    if geometry["width"] % 16 or geometry["height"] <= 0 or geometry["width"] <= 0:
        raise BonnetalError(
            f"{arch_path}: image {geometry['height']} x {geometry['width']}: the width must be a "
            "positive multiple of 16 (output stride 16)"
        )
    labels = _get(data, data_path, "labels")
    inverse = _get(data, data_path, "learning_map_inv")
    colours = _get(data, data_path, "color_map")
    try:
        learning_map_inv = {int(k): int(v) for k, v in inverse.items()}
        if sorted(learning_map_inv) != list(range(len(learning_map_inv))):
            raise ValueError("learning_map_inv keys must be 0..N-1")
        raw_ids = [learning_map_inv[i] for i in range(len(learning_map_inv))]
        names = tuple(str(labels[raw]) for raw in raw_ids)
        bgr = [tuple(int(c) for c in colours[raw]) for raw in raw_ids]
        rgb = tuple((c[2], c[1], c[0]) for c in bgr if len(c) == 3)
        if len(rgb) != len(raw_ids):
            raise ValueError("colours must have 3 components")
    except (AttributeError, KeyError, TypeError, ValueError) as error:
        raise BonnetalError(f"{data_path}: inconsistent class tables: {error!r}") from None
    config = RangeNetConfig(
        backbone=backbone,
        in_channels=len(channels),
        n_classes=len(names),
        dropout=float(arch["backbone"].get("dropout", 0.0)),
        head_dropout=float(arch["head"].get("dropout", 0.0)),
    )
    parts = {name: _load_state_dict(directory / name) for name in WEIGHT_FILES}
    _check_weights(directory, config, parts)
    indices = [CHANNELS.index(name) for name in channels]
    return BonnetalModel(
        path=directory,
        config=config,
        channels=channels,
        means=tuple(means[i] for i in indices),
        stds=tuple(stds[i] for i in indices),
        geometry=geometry,
        class_names=names,
        learning_map_inv=learning_map_inv,
        colours_rgb=rgb,
        parts=parts,
        sha256={name: sha256_of(directory / name) for name in WEIGHT_FILES},
    )


def load_bonnetal(directory: str | Path) -> tuple[RangeNet, BonnetalModel]:
    """The network in eval mode with the directory's weights, and what the directory says."""
    model = read_bonnetal(directory)
    return model.build(), model
