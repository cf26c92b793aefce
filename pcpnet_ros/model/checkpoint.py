"""Safe loading of the authors' PyTorch Lightning checkpoints, without pytorch_lightning.

Lightning 1.5 pickles the hyper_parameters as a `pytorch_lightning.utilities.parsing
.AttributeDict`, which `torch.load(weights_only=True)` refuses and `weights_only=False` would
import and run. Here the weights-only unpickler allows exactly that one name and builds a plain
dict for it; anything else that is not a tensor or plain container is refused, so a malicious
pickle cannot execute code.
"""

from __future__ import annotations

import pickle
import re
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from pcpnet_ros.model.config import PCPNetConfig
from pcpnet_ros.model.errors import CheckpointError, ConfigError
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.model_file import sha256_of

__all__ = [
    "INPUT_LAYER_WEIGHT",
    "LIGHTNING_ATTRIBUTE_DICT",
    "Checkpoint",
    "CheckpointError",
    "load_model",
    "read_checkpoint",
    "with_aligned_input",
    "with_column_group",
    "with_motion_input",
]

LIGHTNING_ATTRIBUTE_DICT = "pytorch_lightning.utilities.parsing.AttributeDict"
"""The one non-standard class in a Lightning checkpoint; unpickled as a plain dict."""

IGNORED_PREFIXES = ("loss.",)
"""state_dict entries that are not PCPNet's (the frozen semantic network of the loss)."""


@dataclass(frozen=True)
class Checkpoint:
    """A PCPNet checkpoint's configuration, weights and provenance."""

    path: Path
    config: PCPNetConfig
    state_dict: dict[str, torch.Tensor]
    hyper_parameters: dict[str, Any]
    epoch: int | None
    global_step: int | None
    lightning_version: str | None
    sha256: str

    def provenance(self) -> dict[str, Any]:
        """Where the weights came from, for model-file metadata."""
        return {
            "source": "checkpoint",
            "file": self.path.name,
            "sha256": self.sha256,
            "epoch": self.epoch,
            "global_step": self.global_step,
            "lightning_version": self.lightning_version,
            "trained": True,
        }


def _unreadable(path: Path, error: BaseException) -> CheckpointError:
    lines = str(error).strip().splitlines()
    detail = re.sub(r"^\[enforce fail at [^\]]*\]\s*\.?\s*", "", lines[0]) if lines else ""
    detail = detail.split(". ")[0]  # torch appends paragraphs of advice
    if not detail or isinstance(error, KeyError):
        detail = type(error).__name__
    return CheckpointError(
        f"{path}: not a readable PyTorch checkpoint (corrupt, truncated or foreign): {detail}"
    )


def _check_archive(path: Path) -> None:
    """Verify the CRC of every member of a zip checkpoint: torch.load itself does not, and would
    return silently damaged tensors."""
    if not zipfile.is_zipfile(path):
        with path.open("rb") as stream:
            head = stream.read(2)
        if len(head) < 2 or head[0] != 0x80:  # a legacy (pre-1.6) file starts with a pickle
            raise CheckpointError(
                f"{path}: not a PyTorch checkpoint, or a truncated one: no zip directory, no pickle"
                + (" (the file is empty)" if not head else "")
            )
        return
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as error:
        raise _unreadable(path, error) from None
    if bad is not None:
        raise CheckpointError(f"{path}: corrupt checkpoint: checksum mismatch in {bad!r}")


def _weights_only_refusal(message: str) -> str | None:
    """The reason torch's weights-only unpickler gave, without its boilerplate, or None."""
    if not message.startswith("Weights only load failed"):
        return None
    lines = [line.strip() for line in message.splitlines()[1:] if line.strip()]
    reasons = [
        line for line in lines if not line.startswith(("Check the documentation", "Please file"))
    ]
    reason = reasons[0] if reasons else "no reason given"
    return reason.removeprefix("WeightsUnpickler error:").strip()


def _torch_load(path: Path) -> Any:
    """torch.load with weights_only=True and only Lightning's AttributeDict allowed."""
    _check_archive(path)
    try:
        with torch.serialization.safe_globals([(dict, LIGHTNING_ATTRIBUTE_DICT)]):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        refusal = _weights_only_refusal(str(error))
        if refusal is None:
            raise _unreadable(path, error) from None
        if "GLOBAL" in refusal or "function" in refusal:
            raise CheckpointError(
                f"{path}: refused to unpickle: it holds objects other than tensors, plain "
                f"containers and Lightning's AttributeDict, which could run code ({refusal})"
            ) from None
        raise CheckpointError(f"{path}: refused by the weights-only unpickler: {refusal}") from None
    except Exception as error:  # the unpickler fails in many ways on damaged or foreign bytes
        raise _unreadable(path, error) from None


INPUT_LAYER_WEIGHT = "input_layer.conv.weight"
"""The input layer's weights: the state_dict entry motion_input, aligned_input and column_group
grow."""


def read_checkpoint(path: str | Path, config: PCPNetConfig | None = None) -> Checkpoint:
    """Read a Lightning checkpoint (or a dict with a "state_dict") safely.

    The configuration comes from its hyper_parameters; `config` overrides it and is needed for
    files without them. Raises CheckpointError naming the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    content = _torch_load(path)
    if not isinstance(content, Mapping) or not isinstance(content.get("state_dict"), Mapping):
        kind = type(content).__name__
        raise CheckpointError(
            f"{path}: not a PCPNet Lightning checkpoint (a {kind} without a 'state_dict' entry)"
        )
    hyper_parameters = content.get("hyper_parameters")
    hyper_parameters = dict(hyper_parameters) if isinstance(hyper_parameters, Mapping) else {}
    if config is None:
        if not hyper_parameters:
            raise CheckpointError(
                f"{path}: has no hyper_parameters, so its PCPNet configuration is unknown; "
                "give the configuration explicitly"
            )
        try:
            config = PCPNetConfig.from_hyper_parameters(hyper_parameters)
        except ConfigError as error:
            raise CheckpointError(f"{path}: {error}") from None
    state_dict = {
        str(key): value
        for key, value in content["state_dict"].items()
        if not str(key).startswith(IGNORED_PREFIXES)
    }
    if not all(isinstance(value, torch.Tensor) for value in state_dict.values()):
        raise CheckpointError(f"{path}: its state_dict holds entries that are not tensors")
    _check_state_dict(path, config, state_dict)

    def _int(key: str) -> int | None:
        value = content.get(key)
        return value if isinstance(value, int) else None

    version = content.get("pytorch-lightning_version")
    return Checkpoint(
        path=path,
        config=config,
        state_dict=state_dict,
        hyper_parameters=hyper_parameters,
        epoch=_int("epoch"),
        global_step=_int("global_step"),
        lightning_version=version if isinstance(version, str) else None,
        sha256=sha256_of(path),
    )


def _state_shapes(config: PCPNetConfig) -> dict[str, tuple[int, ...]]:
    """The state_dict keys of PCPNet(config) and the shapes of their tensors."""
    return {key: tuple(value.shape) for key, value in PCPNet(config).state_dict().items()}


def _check_state_dict(
    path: Path, config: PCPNetConfig, state_dict: dict[str, torch.Tensor]
) -> None:
    """Same keys and shapes as PCPNet(config), or a CheckpointError listing the differences."""
    expected = _state_shapes(config)
    missing = [key for key in expected if key not in state_dict]
    unexpected = [key for key in state_dict if key not in expected]
    wrong = [
        f"{key} {tuple(state_dict[key].shape)} != {shape}"
        for key, shape in expected.items()
        if key in state_dict and tuple(state_dict[key].shape) != shape
    ]
    problems = []
    for label, items in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
        if items:
            shown = ", ".join(items[:5]) + (
                f", ... ({len(items)} in all)" if len(items) > 5 else ""
            )
            problems.append(f"{label}: {shown}")
    if problems:
        raise CheckpointError(
            f"{path}: its weights do not fit the PCPNet configuration {list(config.channels)}: "
            + "; ".join(problems)
        )


def with_motion_input(
    state_dict: Mapping[str, torch.Tensor], column_group: int = 1
) -> dict[str, torch.Tensor]:
    """The weights of a network with a prior, grown by the motion_input channel (its
    column_group input channels): the input layer's weights for it are zero, so the grown
    network computes what it did."""
    grown = dict(state_dict)
    weight = grown[INPUT_LAYER_WEIGHT]
    zeros = weight.new_zeros((weight.size(0), column_group, *weight.shape[2:]))
    grown[INPUT_LAYER_WEIGHT] = torch.cat((weight, zeros), dim=1)
    return grown


def with_aligned_input(
    state_dict: Mapping[str, torch.Tensor], config: PCPNetConfig
) -> dict[str, torch.Tensor]:
    """The weights of `config`'s network without aligned_input, grown by that channel (its
    column_group input channels, before the step's motion): their weights are zero, so the
    grown network computes what it did."""
    grown = dict(state_dict)
    weight = grown[INPUT_LAYER_WEIGHT]
    at = config.aligned_channel * config.column_group
    zeros = weight.new_zeros((weight.size(0), config.column_group, *weight.shape[2:]))
    grown[INPUT_LAYER_WEIGHT] = torch.cat((weight[:, :at], zeros, weight[:, at:]), dim=1)
    return grown


def with_column_group(
    state_dict: Mapping[str, torch.Tensor], config: PCPNetConfig
) -> dict[str, torch.Tensor]:
    """The weights of an ungrouped network (column_group 1) as a starting point for `config`,
    the same network with its columns in groups: the input layer reads each group's mean, the
    output layer writes its outputs to every column of the group, and the strided (1, 1, sW)
    kernels of the H branch, which collapse fewer columns now, sum (convolutions) or average
    (transposed convolutions) runs of their taps. Not the same function: a start to fine-tune."""
    group = config.column_group
    expected = _state_shapes(config)
    grown: dict[str, torch.Tensor] = {}
    for key, weight in state_dict.items():
        shape = expected.get(key)
        if shape is None or weight.shape == shape:
            grown[key] = weight
        elif key == INPUT_LAYER_WEIGHT:
            grown[key] = weight.repeat_interleave(group, dim=1) / group
        elif key.startswith("output_layer."):
            grown[key] = weight.repeat_interleave(group, dim=0)
        elif weight.shape[:-1] == shape[:-1] and weight.shape[-1] % shape[-1] == 0:
            runs = weight.reshape(*shape, weight.shape[-1] // shape[-1])
            transposed = key.endswith("_up.conv0.weight")
            grown[key] = runs.mean(dim=-1) if transposed else runs.sum(dim=-1)
        else:
            raise CheckpointError(
                f"weights {key} {tuple(weight.shape)} do not map onto {shape} "
                f"(column_group {group})"
            )
    return grown


def load_model(path: str | Path, config: PCPNetConfig | None = None) -> tuple[PCPNet, Checkpoint]:
    """PCPNet in eval mode with the checkpoint's weights, and the checkpoint it came from."""
    checkpoint = read_checkpoint(path, config)
    model = PCPNet(checkpoint.config)
    model.load_state_dict(checkpoint.state_dict)
    return model.eval(), checkpoint
