"""Running an exported PCPNet TorchScript file: its metadata, device and precision choice, warm-up.

A model file is self-describing: besides the scripted module it carries `pcpnet.json`
(ModelMetadata) with the sensor geometry, P, F, range limits, mask threshold, the network
configuration and where the weights came from, so that the file alone tells a consumer how to
project its input. Only torch is needed to load and run it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from pcpnet_ros.memory import keep_freed_memory
from pcpnet_ros.model.errors import ModelError
from pcpnet_ros.model_file import check_device, load_module, parse_metadata, read_metadata_entry
from pcpnet_ros.precision import DTYPES, PRECISIONS, has_onednn, unavailable_reason
from pcpnet_ros.range_image import RangeImageError, SensorGeometry

__all__ = [
    "FORMAT",
    "METADATA_NAME",
    "REDUCED_AGREEMENT_LIMIT",
    "REDUCED_MEDIAN_LIMIT",
    "ModelError",
    "ModelMetadata",
    "ModelRuntime",
    "default_model_path",
    "read_metadata",
    "stack_input",
    "verdict_refusal",
]

METADATA_NAME = "pcpnet.json"
"""Name of the metadata entry in the TorchScript archive (`_extra_files`)."""

FORMAT = "pcpnet_ros.pcpnet_torchscript"
"""Value of the metadata's "format" field."""

FORMAT_VERSION = 1

DEFAULT_NAME = "pcpnet_default.pt"
"""The packaged trained model (see the README's "The default model" for how it was trained)."""

REDUCED_MEDIAN_LIMIT = 0.02
"""Metres: the largest median |range difference| from fp32 at which bf16 is run."""

REDUCED_AGREEMENT_LIMIT = 0.995
"""The smallest mask agreement with fp32 at which bf16 is run."""


@dataclass(frozen=True)
class ModelMetadata:
    """What a model file says about itself (its `pcpnet.json`)."""

    geometry: SensorGeometry
    past_steps: int
    future_steps: int
    mask_threshold: float
    config: dict[str, Any]
    weights: dict[str, Any]
    export: dict[str, Any] = field(default_factory=dict)

    @property
    def prior(self) -> str:
        """The prior a conditioned model predicts around ("" for the paper's model, which sees
        only the range images): such a model needs the window's ego-motion (its poses)."""
        return str(self.config.get("prior", ""))

    @property
    def motion_input(self) -> bool:
        """True when the network also takes the step's motion (the distance the sensor moved in
        the window's last step) as an input channel."""
        return bool(self.config.get("motion_input", False))

    @property
    def aligned_input(self) -> bool:
        """True when the network also takes the past scans rendered into the newest scan's
        frame (prior.aligned_past) as an input channel."""
        return bool(self.config.get("aligned_input", False))

    @property
    def input_channels(self) -> int:
        """Channels of the network's input: the past ranges, then the prior's F images, the
        aligned past, the step's motion."""
        return 1 + bool(self.prior) + self.aligned_input + self.motion_input

    @property
    def ego_motion(self) -> bool:
        """True when the model needs the poses of the window's scans (a conditioned model)."""
        return bool(self.prior)

    @property
    def is_placeholder(self) -> bool:
        """True for untrained weights (the packaged placeholder): predictions are meaningless."""
        return self.weights.get("trained") is False

    def to_json(self) -> str:
        """The JSON text stored in the model file."""
        output = ["B", self.future_steps, self.geometry.height, self.geometry.width]
        return json.dumps(
            {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "geometry": self.geometry.to_dict(),
                "past_steps": self.past_steps,
                "future_steps": self.future_steps,
                "min_range": self.geometry.min_range,
                "max_range": self.geometry.max_range,
                "mask_threshold": self.mask_threshold,
                "input": {
                    "shape": [
                        "B",
                        self.input_channels,
                        self.past_steps,
                        self.geometry.height,
                        self.geometry.width,
                    ],
                    "dtype": "float32",
                    "unit": "m",
                    "empty": -1.0,
                    "order": "oldest first",
                    "channels": [
                        "past range",
                        *([f"{self.prior} prior"] if self.prior else []),
                        *(["past in the newest frame"] if self.aligned_input else []),
                        *(["step motion (m, every pixel)"] if self.motion_input else []),
                    ],
                },
                "outputs": {"range": output, "mask_logits": output},
                "config": self.config,
                "weights": self.weights,
                "export": self.export,
            },
            indent=2,
            sort_keys=False,
        )

    @classmethod
    def from_json(cls, text: str | bytes) -> ModelMetadata:
        """Parse a model file's metadata; ModelError on anything malformed."""
        values = parse_metadata(text, FORMAT, FORMAT_VERSION, ModelError)
        try:
            return cls(
                geometry=SensorGeometry.from_dict(values["geometry"]),
                past_steps=int(values["past_steps"]),
                future_steps=int(values["future_steps"]),
                mask_threshold=float(values["mask_threshold"]),
                config=dict(values["config"]),
                weights=dict(values["weights"]),
                export=dict(values.get("export", {})),
            )
        except KeyError as error:
            raise ModelError(f"model metadata lacks {error.args[0]!r}") from None
        except (RangeImageError, TypeError, ValueError) as error:
            raise ModelError(f"bad model metadata: {error}") from None


def read_metadata(path: str | Path) -> ModelMetadata:
    """The metadata of a model file, read from the archive without loading the weights."""
    return read_metadata_entry(
        Path(path), METADATA_NAME, "model", ModelError, ModelMetadata.from_json
    )


def stack_input(
    past_range: npt.NDArray[np.float32],
    prior: npt.NDArray[np.float32] | None = None,
    motion: float | None = None,
    aligned: npt.NDArray[np.float32] | None = None,
) -> npt.NDArray[np.float32]:
    """The network's input [C, P, H, W] of one window: its past ranges [P, H, W], then the
    prior's images [F, H, W], the aligned past [P, H, W] and an image of the step's motion
    (metres) where given."""
    channels = [np.asarray(past_range, dtype=np.float32)]
    if prior is not None:
        channels.append(np.asarray(prior, dtype=np.float32))
    if aligned is not None:
        channels.append(np.asarray(aligned, dtype=np.float32))
    if motion is not None:
        channels.append(np.full_like(channels[0], motion))
    return np.stack(channels)


def default_model_path() -> Path:
    """The packaged trained model (KITTI geometry), used wherever no model path is given."""
    return Path(str(resources.files("pcpnet_ros") / "models" / DEFAULT_NAME))


def _full_resolution_in_fp32(module: torch.jit.ScriptModule) -> None:
    """Keep the body's last decoder block fp32 (files exported before it could be are left as
    they are)."""
    ups = list(module.body.ups.children())
    if ups and hasattr(ups[-1], "dtype_marker"):
        ups[-1].to(torch.float32)


def _check_precision(precision: str, device: torch.device) -> torch.dtype:
    """The body's dtype for `precision`; ModelError where the name is unknown or `device`
    cannot run it."""
    if precision not in PRECISIONS:
        raise ModelError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
    reason = unavailable_reason(precision, device)
    if reason is not None:
        raise ModelError(reason)
    return DTYPES[precision]


def verdict_refusal(metadata: ModelMetadata, precision: str) -> str | None:
    """Why ModelRuntime refuses `precision` for this model: the export measured it outside the
    limits; None where it was accepted or not measured (files exported before verdicts were, on
    a machine that could not run it, or fp32)."""
    verdict = metadata.export.get("reduced_precision", {}).get(precision)
    if verdict is None or not verdict.get("measured", True) or verdict["accepted"]:
        return None
    return (
        f"precision {precision!r} is refused for this model: at export it differed from fp32 by "
        f"{verdict['median_abs_range']:.3f} m in median range (limit {REDUCED_MEDIAN_LIMIT} m) "
        f"and agreed on {100 * verdict['mask_agreement']:.2f} % of the mask (limit "
        f"{100 * REDUCED_AGREEMENT_LIMIT:g} %); use 'fp32'"
    )


class ModelRuntime:
    """A loaded, warmed-up model file on a device, in a precision.

    precision "bf16"/"fp16" runs the network body in that dtype; the input scaling, the last
    (full-resolution) decoder block, the output layer and the range scaling stay fp32 (bf16 has
    a 0.25 m step at 50 m, and trained weights amplify the rounding of the last block).
    """

    def __init__(self, path: str | Path, device: str = "cpu", precision: str = "fp32") -> None:
        self.path = Path(path)
        torch_device = check_device(device, ModelError)
        dtype = _check_precision(precision, torch_device)
        self.metadata = read_metadata(self.path)
        keep_freed_memory()  # each forward pass reuses the last one's pages
        refusal = verdict_refusal(self.metadata, precision)
        if refusal is not None:
            raise ModelError(f"{self.path}: {refusal}")
        self.device = str(torch_device)
        self.precision = precision
        module = load_module(self.path, torch_device, ModelError)
        if not hasattr(module, "body"):
            raise ModelError(f"{self.path}: the TorchScript module is not a pcpnet_ros export")
        if not has_onednn():  # then every convolution takes the plain conv3d path
            for submodule in module.modules():
                if hasattr(submodule, "onednn"):
                    setattr(submodule, "onednn", False)  # noqa: B010 (a TorchScript attribute)
        module.body.to(dtype)
        if dtype != torch.float32:
            _full_resolution_in_fp32(module)
        self.module = module.eval()
        self._warm_up()

    @property
    def input_shape(self) -> tuple[int, int, int]:
        """(P, H, W) that predict() expects."""
        return (self.metadata.past_steps, *self.metadata.geometry.shape)

    def _warm_up(self) -> None:
        """Run twice (TorchScript profiles the first run and optimises on the second), so that
        the first real prediction is not a slow one; checks the output shapes."""
        channels = self.metadata.input_channels
        past = torch.full((1, channels, *self.input_shape), 10.0, device=self.device)
        try:
            self.forward(past)
            predicted, mask_logits = self.forward(past)
        except RuntimeError as error:
            raise ModelError(f"{self.path}: warm-up on {self.device} failed: {error}") from None
        want = (1, self.metadata.future_steps, *self.metadata.geometry.shape)
        if tuple(predicted.shape) != want or tuple(mask_logits.shape) != want:
            raise ModelError(
                f"{self.path}: outputs {tuple(predicted.shape)} / {tuple(mask_logits.shape)} do "
                f"not match the metadata's {want}"
            )

    def forward(self, past_range: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Batched prediction on self.device: [B, C, P, H, W] -> (range, mask_logits) [B, F, H, W]
        float32 (C: metadata.input_channels)."""
        with torch.inference_mode():
            predicted, mask_logits = self.module(past_range.to(self.device, torch.float32))
        return predicted.float(), mask_logits.float()

    def _check_given(self, given: bool, wanted: bool, needs: str, refuses: str) -> None:
        """ModelError "this model <needs>" for an input it wants and was not given, "this model
        <refuses>" for one it was given and does not take."""
        if given != wanted:
            raise ModelError(f"{self.path}: this model {refuses if given else needs}")

    def predict(
        self,
        past_range: npt.NDArray[np.float32],
        prior: npt.NDArray[np.float32] | None = None,
        motion: float | None = None,
        aligned: npt.NDArray[np.float32] | None = None,
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """One window [P, H, W] (metres, -1 empty, oldest first), with the prior's images
        [F, H, W] for a model that has a prior (metadata.prior), the step's motion (metres)
        for one with metadata.motion_input and the aligned past [P, H, W] for one with
        metadata.aligned_input -> (range [F, H, W] metres, mask_logits [F, H, W]), float32
        numpy arrays on the CPU."""
        window = np.asarray(past_range, dtype=np.float32)
        if window.shape != self.input_shape:
            raise ModelError(
                f"predict wants past ranges of shape {self.input_shape} (P, H, W), got "
                f"{window.shape}"
            )
        poses = "(ego-motion: the poses of the window's scans)"
        metadata = self.metadata
        self._check_given(
            prior is not None,
            bool(metadata.prior),
            f"predicts around a {metadata.prior} prior and needs its images {poses}",
            "has no prior (it sees the past ranges only)",
        )
        self._check_given(
            motion is not None,
            metadata.motion_input,
            f"needs the step's motion {poses}",
            "does not take the step's motion",
        )
        self._check_given(
            aligned is not None,
            metadata.aligned_input,
            f"needs the past scans in the newest scan's frame {poses}",
            "does not take the aligned past",
        )
        if prior is not None and np.shape(prior) != window.shape:
            raise ModelError(f"prior images must be {window.shape}, got {np.shape(prior)}")
        if aligned is not None and np.shape(aligned) != window.shape:
            raise ModelError(f"aligned past images must be {window.shape}, got {np.shape(aligned)}")
        tensor = torch.from_numpy(stack_input(window, prior, motion, aligned))[None]
        predicted, mask_logits = self.forward(tensor)
        return predicted[0].cpu().numpy(), mask_logits[0].cpu().numpy()
