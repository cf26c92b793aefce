"""Reading an exported RangeNet++ TorchScript file: its validated metadata, and the module.

A semantic model file is self-describing: besides the scripted module it carries `semantics.json`
(SemanticMetadata) with the sensor geometry, the input channels and their scaling, the class
names, learning_map_inv and colours, the backbone and where the weights came from. Only torch is
needed to load and run it.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from pcpnet_ros.labels import LEARNING_MAP_INV
from pcpnet_ros.memory import keep_freed_memory
from pcpnet_ros.model_file import load_module, parse_metadata, read_metadata_entry
from pcpnet_ros.range_image import EMPTY
from pcpnet_ros.semantics.bonnetal import CHANNELS
from pcpnet_ros.semantics.errors import SemanticModelError

__all__ = [
    "DEFAULT_SEMANTIC_NAME",
    "FORMAT",
    "METADATA_NAME",
    "SemanticMetadata",
    "SemanticModel",
    "default_semantic_model_path",
    "load_semantic_model",
    "read_semantic_metadata",
    "require_semantic_kitti_classes",
]

METADATA_NAME = "semantics.json"
"""Name of the metadata entry in the TorchScript archive (`_extra_files`)."""

FORMAT = "pcpnet_ros.rangenet_torchscript"
"""Value of the metadata's "format" field."""

FORMAT_VERSION = 1

DEFAULT_SEMANTIC_NAME = "rangenet_default.pt"
"""The segmentation network installed with the package (pcpnet_ros/models/)."""


def default_semantic_model_path() -> Path:
    """Where the installed segmentation network lies (trained on simulated labels)."""
    return Path(str(resources.files("pcpnet_ros") / "models" / DEFAULT_SEMANTIC_NAME))


@dataclass(frozen=True)
class SemanticMetadata:
    """What a semantic model file says about itself (its `semantics.json`)."""

    backbone: str
    geometry: dict[str, float | int]
    channels: tuple[str, ...]
    input_channels: int
    means: tuple[float, ...]
    stds: tuple[float, ...]
    class_names: tuple[str, ...]
    learning_map_inv: dict[int, int]
    colours_rgb: tuple[tuple[int, int, int], ...]
    weights: dict[str, Any]
    export: dict[str, Any] = field(default_factory=dict)

    @property
    def n_classes(self) -> int:
        """Number of output channels."""
        return len(self.class_names)

    def to_json(self) -> str:
        """The JSON text stored in the model file."""
        h, w = self.geometry["height"], self.geometry["width"]
        return json.dumps(
            {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "backbone": self.backbone,
                "geometry": self.geometry,
                "input": {
                    "shape": ["B", self.input_channels, h, w],
                    "dtype": "float32",
                    "channels": list(CHANNELS[: self.input_channels]),
                    "empty": EMPTY,
                    "network_channels": list(self.channels),
                    "means": list(self.means),
                    "stds": list(self.stds),
                },
                "output": {"shape": ["B", self.n_classes, h, w], "kind": "softmax"},
                "class_names": list(self.class_names),
                "learning_map_inv": {str(k): v for k, v in self.learning_map_inv.items()},
                "colours_rgb": [list(c) for c in self.colours_rgb],
                "weights": self.weights,
                "export": self.export,
            },
            indent=2,
        )

    @classmethod
    def from_json(cls, text: str | bytes) -> SemanticMetadata:
        """Parse and validate a model file's metadata; SemanticModelError on anything wrong."""
        values = parse_metadata(text, FORMAT, FORMAT_VERSION, SemanticModelError)
        try:
            spec = values["input"]
            geometry = {
                "height": int(values["geometry"]["height"]),
                "width": int(values["geometry"]["width"]),
                "fov_up_deg": float(values["geometry"]["fov_up_deg"]),
                "fov_down_deg": float(values["geometry"]["fov_down_deg"]),
            }
            metadata = cls(
                backbone=str(values["backbone"]),
                geometry=geometry,
                channels=tuple(str(c) for c in spec["network_channels"]),
                input_channels=int(spec["shape"][1]),
                means=tuple(float(v) for v in spec["means"]),
                stds=tuple(float(v) for v in spec["stds"]),
                class_names=tuple(str(c) for c in values["class_names"]),
                learning_map_inv={int(k): int(v) for k, v in values["learning_map_inv"].items()},
                colours_rgb=tuple((int(c[0]), int(c[1]), int(c[2])) for c in values["colours_rgb"]),
                weights=dict(values["weights"]),
                export=dict(values.get("export", {})),
            )
        except KeyError as error:
            raise SemanticModelError(f"metadata lacks {error.args[0]!r}") from None
        except (AttributeError, IndexError, TypeError, ValueError) as error:
            raise SemanticModelError(f"bad metadata: {error}") from None
        metadata.validate()
        return metadata

    def validate(self) -> None:
        """Consistency of the fields with each other; SemanticModelError naming the first fault."""
        n = self.n_classes
        problems = []
        if self.input_channels not in (1, len(CHANNELS)):
            problems.append(f"input has {self.input_channels} channels (1 or 5)")
        if not set(self.channels) <= set(CHANNELS) or not self.channels:
            problems.append(f"unknown network channels {list(self.channels)}")
        if len(self.means) != len(self.channels) or len(self.stds) != len(self.channels):
            problems.append("means / stds do not match the network channels")
        if sorted(self.learning_map_inv) != list(range(n)) or len(self.colours_rgb) != n:
            problems.append(f"learning_map_inv / colours do not cover the {n} classes")
        if min(self.geometry["height"], self.geometry["width"]) <= 0:
            problems.append("image size must be positive")
        if problems:
            raise SemanticModelError("inconsistent metadata: " + "; ".join(problems))


def require_semantic_kitti_classes(metadata: SemanticMetadata) -> None:
    """SemanticModelError unless the network predicts SemanticKITTI's 20 training classes (those
    of pcpnet_ros.labels, in their order): what scores against labels compare in."""
    if metadata.learning_map_inv != LEARNING_MAP_INV:
        raise SemanticModelError(
            f"its classes are not SemanticKITTI's {len(LEARNING_MAP_INV)} training classes, "
            "which the labels are compared in"
        )


def read_semantic_metadata(path: str | Path) -> SemanticMetadata:
    """The metadata of a semantic model file, validated, without building the module."""
    return read_metadata_entry(
        Path(path), METADATA_NAME, "semantic model", SemanticModelError, SemanticMetadata.from_json
    )


@dataclass
class SemanticModel:
    """A loaded semantic model file: its module (eval, CPU) and validated metadata."""

    path: Path
    module: torch.jit.ScriptModule
    metadata: SemanticMetadata
    onednn_fusion: bool = False

    def __call__(self, channels: torch.Tensor) -> torch.Tensor:
        """Class probabilities [B, classes, H, W] (channels-last memory, as the export returns
        them) from raw channels [B, 1 or 5, H, W]."""
        with torch.inference_mode(), _onednn_fusion(self.onednn_fusion):
            result: torch.Tensor = self.module(channels.to(torch.float32))
        return result


@contextmanager
def _onednn_fusion(enabled: bool) -> Iterator[None]:
    """TorchScript's oneDNN fuser set to `enabled` inside the block, restored after: the flag is
    process-wide, and a PCPNet file profiled with it on fails ("bad optional access")."""
    before = torch.jit.onednn_fusion_enabled()  # type: ignore[no-untyped-call]
    torch.jit.enable_onednn_fusion(enabled)
    try:
        yield
    finally:
        torch.jit.enable_onednn_fusion(before)


def load_semantic_model(path: str | Path, onednn_fusion: bool = True) -> SemanticModel:
    """Load an exported semantic model, validate its metadata and check it runs (warm-up).

    `onednn_fusion` runs the network with TorchScript's oneDNN graph fuser (fused convolution +
    ReLU + add) where this torch build has oneDNN; only during its own calls.
    """
    path = Path(path)
    fused = onednn_fusion and bool(torch.backends.mkldnn.is_available())  # type: ignore[no-untyped-call]
    metadata = read_semantic_metadata(path)
    keep_freed_memory()  # each forward pass reuses the last one's pages
    module = load_module(path, torch.device("cpu"), SemanticModelError)
    loaded = SemanticModel(path, module.eval(), metadata, fused)
    h, w = metadata.geometry["height"], metadata.geometry["width"]
    probe = torch.full((1, metadata.input_channels, int(h), int(w)), EMPTY)
    probe[:, 0] = 10.0
    try:
        for _ in range(2):  # TorchScript profiles the first run and optimises on the second
            output = loaded(probe)
    except RuntimeError as error:
        raise SemanticModelError(f"{path}: warm-up failed: {error}") from None
    if tuple(output.shape) != (1, metadata.n_classes, int(h), int(w)):
        raise SemanticModelError(
            f"{path}: output {tuple(output.shape)} does not match the metadata's "
            f"{(1, metadata.n_classes, h, w)}"
        )
    return loaded
