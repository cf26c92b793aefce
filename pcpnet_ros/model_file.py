"""What every pcpnet_ros TorchScript model file shares, whichever network it holds (PCPNet in
`model/`, RangeNet++ in `semantics/`): a JSON metadata entry inside the archive, read without
building the module; safe loading onto a checked device; saving with a reload check, written
atomically. Each kind passes its own error type, so that messages and exceptions stay its own."""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch

from pcpnet_ros.errors import PcpnetError

__all__ = [
    "check_device",
    "load_module",
    "parse_metadata",
    "read_metadata_entry",
    "save_checked",
    "save_module",
    "sha256_of",
    "write_atomically",
]

ErrorType = type[PcpnetError]
T = TypeVar("T")


def check_device(device: str, error: ErrorType) -> torch.device:
    """'cpu', 'cuda' or 'cuda:N' as a torch.device that exists here, else `error`."""
    if device == "cpu":
        return torch.device("cpu")
    match = re.fullmatch(r"cuda(?::(\d+))?", device)
    if match is None:
        raise error(f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}")
    if not torch.cuda.is_available():
        raise error(f"device {device!r} asked for, but CUDA is not available here")
    index = int(match.group(1) or 0)
    if index >= torch.cuda.device_count():
        raise error(
            f"device {device!r} asked for, but only {torch.cuda.device_count()} CUDA devices exist"
        )
    return torch.device("cuda", index)


def sha256_of(path: Path) -> str:
    """The SHA-256 of a file's bytes (hex), read in 1 MiB blocks: provenance in model metadata."""
    digest = hashlib.sha256()
    with path.open("rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def read_metadata_entry(
    path: Path, name: str, kind: str, error: ErrorType, parse: Callable[[bytes], T]
) -> T:
    """`parse` of the `_extra_files` entry `name` of the model file at `path`, read from the zip
    archive without loading any weights; `error` naming the file when it is missing, not `kind`
    or its entry does not parse."""
    if not path.is_file():
        raise error(f"{path}: no such {kind} file")
    try:
        with zipfile.ZipFile(path) as archive:
            names = [n for n in archive.namelist() if n.endswith(f"/extra/{name}")]
            if not names:
                raise error(f"{path}: has no {name} metadata: not a pcpnet_ros {kind} export")
            text = archive.read(names[0])
    except (zipfile.BadZipFile, OSError, EOFError) as failure:
        raise error(
            f"{path}: not a TorchScript model file (corrupt or truncated?): {failure}"
        ) from None
    try:
        return parse(text)
    except error as failure:
        raise error(f"{path}: {failure}") from None


def parse_metadata(
    text: str | bytes, format_name: str, version: int, error: ErrorType
) -> dict[str, Any]:
    """The JSON object of a metadata entry, checked to be `format_name` of at most `version`."""
    try:
        values = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as failure:
        raise error(f"model metadata is not valid JSON: {failure}") from None
    if not isinstance(values, dict) or values.get("format") != format_name:
        raise error(f"model metadata is not {format_name!r} metadata")
    if values.get("format_version", 0) > version:
        raise error(
            f"model metadata format version {values.get('format_version')} is newer than this "
            f"pcpnet_ros understands ({version})"
        )
    return values


def load_module(path: Path, device: torch.device, error: ErrorType) -> torch.jit.ScriptModule:
    """The scripted module of a model file on `device` (TorchScript archives hold no pickled
    Python objects: nothing but tensors and TorchScript code is loaded)."""
    try:
        module: torch.jit.ScriptModule = torch.jit.load(  # type: ignore[no-untyped-call]
            str(path), map_location=device
        )
    except (RuntimeError, ValueError, OSError) as failure:
        first = str(failure).strip().splitlines()
        raise error(
            f"{path}: cannot load the TorchScript module: {first[0] if first else failure}"
        ) from None
    return module


def write_atomically(path: Path, data: bytes) -> None:
    """`data` into a temporary file beside `path`, flushed to disk, then renamed over `path`:
    a reader never sees half a file, and a crash leaves the old one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with temporary.open("wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        temporary.replace(path)
    finally:
        temporary.unlink(missing_ok=True)


def _same(first: Any, second: Any, tolerance: float) -> bool:
    """Tensors (or tuples / lists of them) equal to within `tolerance` (0: bit for bit)."""
    if isinstance(first, torch.Tensor):
        if not isinstance(second, torch.Tensor) or first.shape != second.shape:
            return False
        if tolerance == 0.0:
            return torch.equal(first, second)
        return bool((first - second).abs().max() <= tolerance)
    return len(first) == len(second) and all(
        _same(a, b, tolerance) for a, b in zip(first, second, strict=True)
    )


def save_module(scripted: torch.jit.ScriptModule, extra_files: dict[str, str], out: Path) -> None:
    """Serialise `scripted` with its metadata and write `out` atomically (for a module that
    save_checked has already checked)."""
    buffer = io.BytesIO()
    torch.jit.save(scripted, buffer, _extra_files=extra_files)
    write_atomically(out, buffer.getvalue())


def save_checked(
    scripted: torch.jit.ScriptModule,
    inputs: torch.Tensor,
    expected: Any,
    extra_files: dict[str, str],
    out: Path,
    error: ErrorType,
    tolerance: float = 0.0,
) -> None:
    """Serialise `scripted` with its metadata, check that the reloaded module's first run on
    `inputs` reproduces `expected` (the scripted module's first run; to within `tolerance`, 0
    meaning bit for bit), then write `out` atomically."""
    buffer = io.BytesIO()
    torch.jit.save(scripted, buffer, _extra_files=extra_files)
    buffer.seek(0)
    reloaded = torch.jit.load(buffer, map_location="cpu")  # type: ignore[no-untyped-call]
    with torch.inference_mode():
        if not _same(reloaded(inputs), expected, tolerance):
            raise error("the saved TorchScript module does not reproduce the exported one")
    write_atomically(out, buffer.getvalue())
