"""Safe loading of the authors' Lightning checkpoints, and clear errors for anything else."""

from __future__ import annotations

import os
import pickle
import sys
import types
import zipfile
from pathlib import Path

import pytest
import torch

from pcpnet_ros.model.checkpoint import LIGHTNING_ATTRIBUTE_DICT, load_model, read_checkpoint
from pcpnet_ros.model.config import SMALL, PCPNetConfig
from pcpnet_ros.model.errors import CheckpointError
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.range_image import SensorGeometry

TINY = PCPNetConfig(
    channels=(4,),
    skip_if_channel_size=(),
    transformer_h_layers=1,
    transformer_w_layers=1,
    geometry=SensorGeometry(16, 128, 3.0, -25.0, 1.0, 85.0),
)
"""What TINY_HYPER_PARAMETERS describe (no encoder DownBlocks, 16 x 128 images)."""

TINY_HYPER_PARAMETERS = {
    "MODEL": {
        "N_PAST_STEPS": 5,
        "N_FUTURE_STEPS": 5,
        "MASK_THRESHOLD": 0.5,
        "CHANNELS": [4],
        "SKIP_IF_CHANNEL_SIZE": [],
        "TRANSFORMER_H_LAYERS": 1,
        "TRANSFORMER_W_LAYERS": 1,
        "CIRCULAR_PADDING": True,
        "NORM": "batch",
        "USE": {"XYZ": False, "INTENSITY": False},
    },
    "DATA_CONFIG": {
        "HEIGHT": 16,
        "WIDTH": 128,
        "FOV_UP": 3.0,
        "FOV_DOWN": -25.0,
        "MIN_RANGE": 1.0,
        "MAX_RANGE": 85.0,
    },
}


class _Payload:
    """Unpickling this runs os.system: a checkpoint carrying it must be refused, not run."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture
def lightning_checkpoint(tmp_path: Path) -> Path:
    """A Lightning-style file (hyper_parameters pickled as the AttributeDict class), written
    with stand-in pytorch_lightning modules that are removed again before loading."""
    module_name, class_name = LIGHTNING_ATTRIBUTE_DICT.rsplit(".", 1)
    parts = module_name.split(".")
    packages = [".".join(parts[: i + 1]) for i in range(len(parts))]
    assert not any(name in sys.modules for name in packages)
    attribute_dict = type(class_name, (dict,), {"__module__": module_name})
    for name in packages:
        sys.modules[name] = types.ModuleType(name)
    sys.modules[module_name].__dict__[class_name] = attribute_dict
    torch.manual_seed(0)
    content = {
        "epoch": 3,
        "global_step": 42,
        "pytorch-lightning_version": "1.5.0",
        "state_dict": PCPNet(TINY).state_dict(),
        "hyper_parameters": attribute_dict(TINY_HYPER_PARAMETERS),
    }
    path = tmp_path / "tiny.ckpt"
    try:
        torch.save(content, path)
    finally:
        for name in packages:
            del sys.modules[name]
    return path


def test_reads_official_fixture(shared_dir: Path) -> None:
    path = shared_dir / "fixtures/pcpnet_official_small.ckpt"
    checkpoint = read_checkpoint(path)
    assert checkpoint.config == SMALL
    assert (checkpoint.epoch, checkpoint.lightning_version) == (49, "1.5.0")
    assert checkpoint.hyper_parameters["MODEL"]["CHANNELS"] == [4, 8, 16]
    provenance = checkpoint.provenance()
    assert provenance["source"] == "checkpoint"
    assert len(provenance["sha256"]) == 64
    model, _ = load_model(path)
    assert not model.training
    for key, value in model.state_dict().items():
        assert torch.equal(value, checkpoint.state_dict[key]), key
    assert "pytorch_lightning" not in sys.modules


def test_reads_lightning_checkpoint_without_lightning(lightning_checkpoint: Path) -> None:
    assert "pytorch_lightning" not in sys.modules
    with zipfile.ZipFile(lightning_checkpoint) as archive:
        pickled = next(name for name in archive.namelist() if name.endswith("data.pkl"))
        assert b"AttributeDict" in archive.read(pickled)
    with pytest.raises(pickle.UnpicklingError):  # plain weights-only loading refuses it
        torch.load(lightning_checkpoint, weights_only=True)
    model, checkpoint = load_model(lightning_checkpoint)
    assert checkpoint.config == TINY
    assert (checkpoint.epoch, checkpoint.global_step) == (3, 42)
    assert isinstance(checkpoint.hyper_parameters, dict)
    assert model.config == checkpoint.config
    assert "pytorch_lightning" not in sys.modules


def test_truncated(lightning_checkpoint: Path, tmp_path: Path) -> None:
    data = lightning_checkpoint.read_bytes()
    path = tmp_path / "truncated.ckpt"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        read_checkpoint(path)


def test_corrupt(lightning_checkpoint: Path, tmp_path: Path) -> None:
    data = bytearray(lightning_checkpoint.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = bytes(64)
    path = tmp_path / "corrupt.ckpt"
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"corrupt"):
        read_checkpoint(path)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "the file is empty"),
        (b"hello, I am a text file\n", "not a PyTorch checkpoint"),
        (None, "no such checkpoint file"),
    ],
)
def test_not_a_checkpoint(tmp_path: Path, content: bytes | None, message: str) -> None:
    path = tmp_path / "file.ckpt"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(CheckpointError, match=message):
        read_checkpoint(path)


def test_foreign_torch_files(tmp_path: Path) -> None:
    tensor = tmp_path / "tensor.pt"
    torch.save(torch.zeros(3), tensor)
    with pytest.raises(CheckpointError, match="without a 'state_dict'"):
        read_checkpoint(tensor)
    bare = tmp_path / "bare.pt"
    torch.save({"state_dict": PCPNet(TINY).state_dict()}, bare)
    with pytest.raises(CheckpointError, match="no hyper_parameters"):
        read_checkpoint(bare)
    assert read_checkpoint(bare, config=TINY).config == TINY
    with pytest.raises(CheckpointError, match="do not fit") as error:
        read_checkpoint(bare, config=SMALL)
    assert "missing" in str(error.value)
    assert "wrong shape" in str(error.value)


def test_numpy_archive_is_foreign(tmp_path: Path) -> None:
    import numpy as np

    path = tmp_path / "weights.npz"
    np.savez(path, weights=np.zeros(3))
    with pytest.raises(CheckpointError, match="not a readable PyTorch checkpoint"):
        read_checkpoint(path)


@pytest.mark.parametrize("zip_format", [True, False])
def test_malicious_pickle_is_refused_and_not_run(tmp_path: Path, zip_format: bool) -> None:
    marker = tmp_path / "payload_ran"
    path = tmp_path / "evil.ckpt"
    content = {"state_dict": {}, "hyper_parameters": {"MODEL": _Payload(marker)}}
    torch.save(content, path, _use_new_zipfile_serialization=zip_format)
    with pytest.raises(CheckpointError, match="could run code"):
        read_checkpoint(path)
    assert not marker.exists()


def test_raw_malicious_pickle_is_refused_and_not_run(tmp_path: Path) -> None:
    marker = tmp_path / "payload_ran"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"state_dict": _Payload(marker)}, protocol=2))
    with pytest.raises(CheckpointError, match="refused"):
        read_checkpoint(path)
    assert not marker.exists()
