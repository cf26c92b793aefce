"""TorchScript export of PCPNet: the inference rewrite (inference.py) scripted, checked against
the eager module, and saved with its JSON metadata, including how each reduced precision
compares with fp32 on this model (or, where this machine cannot run one, why it was not measured).
"""

import copy
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pcpnet_ros import __version__
from pcpnet_ros.model.config import PCPNetConfig
from pcpnet_ros.model.errors import ModelError
from pcpnet_ros.model.inference import REWRITES, InferencePCPNet
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.model.runtime import (
    METADATA_NAME,
    REDUCED_AGREEMENT_LIMIT,
    REDUCED_MEDIAN_LIMIT,
    ModelMetadata,
    ModelRuntime,
)
from pcpnet_ros.model_file import save_checked, save_module
from pcpnet_ros.precision import REDUCED_PRECISIONS, unavailable_reason
from pcpnet_ros.range_image import EMPTY

__all__ = [
    "PARITY_TOLERANCE",
    "ROUNDING_MARGIN",
    "VERDICT_DEVICES",
    "ExportResult",
    "build_inference_module",
    "export_model",
    "npz_input",
    "sample_input",
]

PARITY_TOLERANCE = 1e-4
"""Max-abs difference between the exported and the eager model (fp32) accepted outright."""

ROUNDING_MARGIN = 2.0
"""Beyond PARITY_TOLERANCE, how many times the eager fp32 model's own error (both against a
float64 evaluation) the export may have: the fp32 rounding noise of a network with trained-like
activations, scaled by the 84 m output range, can itself exceed 1e-4 m."""


def _parity_against_float64(
    model: PCPNet,
    inputs: torch.Tensor,
    eager: tuple[torch.Tensor, torch.Tensor],
    exported: tuple[torch.Tensor, torch.Tensor],
) -> dict[str, float]:
    """Errors of the eager fp32 and the exported outputs against a float64 evaluation."""
    with torch.inference_mode():
        truth = copy.deepcopy(model).eval().cpu().double()(inputs.double())
    return {
        "eager_range": _max_abs(eager[0].double(), truth[0]),
        "eager_mask_logits": _max_abs(eager[1].double(), truth[1]),
        "exported_range": _max_abs(exported[0].double(), truth[0]),
        "exported_mask_logits": _max_abs(exported[1].double(), truth[1]),
    }


def build_inference_module(model: PCPNet) -> torch.jit.ScriptModule:
    """The scripted inference rewrite of `model` (its weights are copied; `model` is unchanged)."""
    with torch.no_grad():
        inference = InferencePCPNet(copy.deepcopy(model).eval().float().cpu())
    return torch.jit.script(inference.eval())


SAMPLE_MOTION = 0.8
"""The step motion (metres, about 29 km/h at 10 Hz) of sample_input."""


def sample_input(config: PCPNetConfig, seed: int = 0) -> torch.Tensor:
    """A deterministic stand-in input [1, C, P, H, W]: ranges of 2-60 m, a tenth of them empty
    (and with motion_input a step of SAMPLE_MOTION metres)."""
    generator = torch.Generator().manual_seed(seed)
    shape = (1, config.input_channels, config.past_steps, *config.geometry.shape)
    ranges = 2.0 + 58.0 * torch.rand(shape, generator=generator)
    empty = torch.rand(shape, generator=generator) < 0.1
    sample = torch.where(empty, torch.full_like(ranges, EMPTY), ranges)
    if config.motion_input:
        sample[:, config.motion_channel] = SAMPLE_MOTION
    return sample


def npz_input(path: Path, config: PCPNetConfig) -> torch.Tensor:
    """The network's input [1, C, P, H, W] of an npz holding past_range [P, H, W] (and prior
    [F, H, W] for a network with a prior, aligned [P, H, W] for one with aligned_input, motion
    in metres for one with motion_input) or the input itself as past_range [B, C, P, H, W];
    ModelError naming what is missing."""
    names: tuple[str, ...] = ("past_range", "prior") if config.prior else ("past_range",)
    names += ("aligned",) if config.aligned_input else ()
    wanted = " and ".join(names + (("motion",) if config.motion_input else ()))
    try:
        with np.load(path) as archive:
            images = [np.asarray(archive[name], dtype=np.float32) for name in names[:1]]
            if images[0].ndim != 3:  # already the network's input [B, C, P, H, W]
                return torch.from_numpy(images[0])
            images += [np.asarray(archive[name], dtype=np.float32) for name in names[1:]]
            if config.motion_input:
                images.append(np.full_like(images[0], float(archive["motion"])))
    except (OSError, KeyError, ValueError, TypeError) as error:
        raise ModelError(f"{path}: cannot read {wanted} from it: {error}") from None
    return torch.from_numpy(np.stack(images))[None]


@dataclass(frozen=True)
class ExportResult:
    """The written file, its metadata and the parity of the export against the eager model."""

    path: Path
    metadata: ModelMetadata
    max_abs_range: float
    max_abs_mask_logits: float


def _max_abs(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max())


VERDICT_DEVICES = {"bf16": "cpu", "fp16": "cuda"}
"""Where export measures each of REDUCED_PRECISIONS against fp32: on the device it is for."""


def _unmeasurable(precision: str, device: str) -> str | None:
    """Why this machine cannot measure `precision` on `device`; None where it can."""
    if device == "cuda" and not torch.cuda.is_available():
        return f"precision {precision!r} runs on CUDA and this machine had no CUDA device"
    return unavailable_reason(precision, torch.device(device))


def _verdict(
    path: Path, inputs: torch.Tensor, precision: str, device: str, exported: Any
) -> dict[str, Any]:
    """`precision` against fp32 on `device` on the check input: median |range difference|,
    mask agreement, and whether both are within the limits. On the CPU the fp32 reference is
    `exported`, the exported module's own output on that input."""
    reference = exported if device == "cpu" else ModelRuntime(path, device=device).forward(inputs)
    reduced = ModelRuntime(path, device=device, precision=precision).forward(inputs)
    median = float((reduced[0] - reference[0]).abs().median())
    agreement = float(((reduced[1] >= 0) == (reference[1] >= 0)).float().mean())
    accepted = median <= REDUCED_MEDIAN_LIMIT and agreement >= REDUCED_AGREEMENT_LIMIT
    limits = {"median_abs_range": REDUCED_MEDIAN_LIMIT, "mask_agreement": REDUCED_AGREEMENT_LIMIT}
    return {
        "measured": True,
        "device": device,
        "median_abs_range": median,
        "mask_agreement": agreement,
        "accepted": accepted,
        "limits": limits,
    }


NOT_ASKED = "not measured: exported without precision verdicts (a test fixture)"
"""The reason an export made with `verdicts=False` records."""


def _reduced_precision_verdicts(
    path: Path, inputs: torch.Tensor, exported: Any, measure: bool
) -> dict[str, dict[str, Any]]:
    """Per reduced precision, its verdict, or where this machine cannot run it (or `measure`
    is off), why not."""
    verdicts = {}
    for precision in REDUCED_PRECISIONS:
        device = VERDICT_DEVICES[precision]
        reason = _unmeasurable(precision, device) if measure else NOT_ASKED
        if reason is None:
            verdicts[precision] = _verdict(path, inputs, precision, device, exported)
        else:
            verdicts[precision] = {"measured": False, "reason": reason}
    return verdicts


def _verdict_line(precision: str, verdict: dict[str, Any]) -> str:
    """The export log's line for one verdict."""
    if not verdict["measured"]:
        return f"      {precision} not measured: {verdict['reason']}"
    return (
        f"      {precision} on the check input ({verdict['device']}): median |range diff| "
        f"{verdict['median_abs_range']:.4f} m, mask agreement "
        f"{100 * verdict['mask_agreement']:.2f} %: "
        + ("accepted" if verdict["accepted"] else "REFUSED (the runtime will not run it)")
    )


def export_model(
    model: PCPNet,
    weights: dict[str, Any],
    out: str | Path,
    check_input: torch.Tensor | None = None,
    log: Callable[[str], None] = print,
    verdicts: bool = True,
) -> ExportResult:
    """Export `model` to a TorchScript file with its metadata, after checking the rewrite.

    `weights` says where the weights came from (stored as metadata "weights"); `check_input`
    ([B, C, P, H, W], default sample_input) is what the parity self-check and the reduced
    precision verdicts run on (`verdicts=False` records them as not measured). Raises
    ModelError, leaving no file, when the export differs from the eager model by more than
    PARITY_TOLERANCE and, against a float64 evaluation, by more than ROUNDING_MARGIN times the
    eager model's own error; or when it does not survive a save/load round trip.
    """
    out = Path(out)
    config = model.config
    inputs = sample_input(config) if check_input is None else check_input.float()
    log("[1/4] rewriting for inference: " + "; ".join(REWRITES))
    scripted = build_inference_module(model)
    log(f"[2/4] checking against the eager model on an input of shape {list(inputs.shape)}")
    with torch.inference_mode():
        eager = copy.deepcopy(model).eval().float().cpu()(inputs)
        exported = scripted(inputs)
    range_error = _max_abs(exported[0], eager[0])
    mask_error = _max_abs(exported[1], eager[1])
    parity: dict[str, Any] = {
        "input_shape": list(inputs.shape),
        "max_abs_range": range_error,
        "max_abs_mask_logits": mask_error,
    }
    if not max(range_error, mask_error) <= PARITY_TOLERANCE:
        log(
            f"      max |range diff| {range_error:.3g} m > {PARITY_TOLERANCE}: comparing both "
            "with a float64 evaluation of the eager model"
        )
        errors = _parity_against_float64(model, inputs, eager, exported)
        parity["float64"] = errors
        log(
            "      error vs float64: eager fp32 range {eager_range:.3g} m, mask logits "
            "{eager_mask_logits:.3g}; exported range {exported_range:.3g} m, mask logits "
            "{exported_mask_logits:.3g}".format(**errors)
        )
        for output in ("range", "mask_logits"):
            allowed = ROUNDING_MARGIN * errors[f"eager_{output}"] + 1e-6
            if not errors[f"exported_{output}"] <= allowed:
                raise ModelError(
                    f"export does not match the eager model: max |range diff| "
                    f"{range_error:.3g} m, max |mask_logit diff| {mask_error:.3g} (tolerance "
                    f"{PARITY_TOLERANCE}), and its {output} error against float64 is more than "
                    f"{ROUNDING_MARGIN:g} times the eager model's"
                )
    metadata = ModelMetadata(
        geometry=config.geometry,
        past_steps=config.past_steps,
        future_steps=config.future_steps,
        mask_threshold=config.mask_threshold,
        config=config.to_dict(),
        weights=dict(weights),
        export={
            "pcpnet_ros_version": __version__,
            "torch_version": torch.__version__.split("+")[0],
            "rewrites": list(REWRITES),
            "parity": parity,
        },
    )
    log("[3/4] serialising with its metadata and checking the saved module reproduces it")
    log(f"[4/4] writing {out} (atomically)")
    save_checked(scripted, inputs, exported, {METADATA_NAME: metadata.to_json()}, out, ModelError)
    measured = _reduced_precision_verdicts(out, inputs, exported, verdicts)
    for name, verdict in measured.items():
        log(_verdict_line(name, verdict))
    metadata = replace(metadata, export={**metadata.export, "reduced_precision": measured})
    save_module(scripted, {METADATA_NAME: metadata.to_json()}, out)  # the module checked above
    return ExportResult(out, metadata, range_error, mask_error)
