"""RangeNet++ (semantics/): architecture against the reference schema, safe loading of
lidar-bonnetal directories, the inference rewrites equal to what they replace, and exported files
reproducing the reference softmax."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from pcpnet_ros.cli.export_model import main as export_main
from pcpnet_ros.semantics.bonnetal import WEIGHT_FILES, load_bonnetal, read_bonnetal
from pcpnet_ros.semantics.errors import BonnetalError, SemanticModelError
from pcpnet_ros.semantics.export import fold_batch_norm, normalise
from pcpnet_ros.semantics.inference import (
    InferenceNetwork,
    SplitConv,
    UpsampleConv,
    merge_expands,
    skip_head,
)
from pcpnet_ros.semantics.rangenet import Fire, RangeNet, RangeNetConfig
from pcpnet_ros.semantics.runtime import SemanticModel, load_semantic_model

V2_DIR = "fixtures/rangenet_squeezesegV2_range_random"
SQUEEZESEG_DIR = "models/rangenet_squeezeseg_semantickitti"


def _copy(source: Path, target: Path) -> Path:
    """A writable copy of a model directory (the shared one stays read-only and untouched)."""
    target.mkdir()
    for item in source.iterdir():
        if item.is_file():
            shutil.copyfile(item, target / item.name)
    return target


@pytest.fixture(scope="module")
def exported(
    shared_dir: Path, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, SemanticModel]:
    """Both reference directories exported once with the export_model command, then loaded."""
    out = tmp_path_factory.mktemp("semantic")
    models = {}
    for name, directory in (("v2", V2_DIR), ("squeezeseg", SQUEEZESEG_DIR)):
        path = out / f"{name}.pt"
        assert export_main(["--rangenet", str(shared_dir / directory), "--out", str(path)]) == 0
        models[name] = load_semantic_model(path)
    return models


def test_v2_matches_the_reference_schema(shared_dir: Path) -> None:
    schema = json.loads(
        (shared_dir / "fixtures/rangenet_squeezesegV2_range_schema.json").read_text()
    )
    network = RangeNet(RangeNetConfig("squeezesegV2", in_channels=1))
    for part, state in network.part_state_dicts().items():
        listed = [
            [key, list(t.shape), str(t.dtype).removeprefix("torch.")] for key, t in state.items()
        ]
        assert listed == schema[part], part
    assert sum(p.numel() for p in network.parameters()) == schema["n_parameters"]


def test_squeezeseg_reads_five_channels(shared_dir: Path) -> None:
    network, model = load_bonnetal(shared_dir / SQUEEZESEG_DIR)
    assert model.config.backbone == "squeezeseg" and not model.config.batch_norm
    assert model.channels == ("range", "x", "y", "z", "remission")
    assert sum(p.numel() for p in network.parameters()) == 915_540
    assert model.class_names[1] == "car" and len(model.class_names) == 20
    assert model.colours_rgb[1] == (100, 150, 245)  # data_cfg.yaml's BGR (245, 150, 100)


def test_input_scaling_matches_the_reference(shared_dir: Path) -> None:
    _, v2 = load_bonnetal(shared_dir / V2_DIR)
    with np.load(shared_dir / "fixtures/rangenet_squeezesegV2_range_io.npz") as io:
        ranges, want = io["range"], io["model_input"]
    got = normalise(torch.from_numpy(ranges)[None, None], v2)[0].numpy()
    np.testing.assert_allclose(got, want, atol=1e-6)
    _, squeezeseg = load_bonnetal(shared_dir / SQUEEZESEG_DIR)
    with np.load(shared_dir / "fixtures/rangenet_squeezeseg_semantickitti_io.npz") as io:
        channels, want = io["channels"], io["model_input"]
    got = normalise(torch.from_numpy(channels)[None], squeezeseg)[0].numpy()
    np.testing.assert_allclose(got, want, atol=1e-5)


@pytest.mark.parametrize(
    ("name", "npz", "key"),
    [
        ("v2", "rangenet_squeezesegV2_range_io.npz", "range"),
        ("squeezeseg", "rangenet_squeezeseg_semantickitti_io.npz", "channels"),
    ],
)
def test_exported_file_reproduces_the_reference_softmax(
    exported: dict[str, SemanticModel], shared_dir: Path, name: str, npz: str, key: str
) -> None:
    with np.load(shared_dir / "fixtures" / npz) as io:
        raw, want = io[key], io["softmax"].astype(np.float32)
    tensor = torch.from_numpy(raw)
    probabilities = exported[name](tensor[None, None] if tensor.dim() == 2 else tensor[None])
    assert probabilities.is_contiguous(memory_format=torch.channels_last)  # [B, C, H, W] shape
    got = probabilities[0].numpy()
    assert got.transpose(1, 2, 0).flags.c_contiguous  # a step's [H, W, C] image is a view
    assert np.abs(got - want).max() <= 2e-3
    np.testing.assert_allclose(got.sum(axis=0), 1.0, atol=1e-5)
    assert (got.argmax(axis=0) == want.argmax(axis=0)).mean() > 0.999


def test_metadata_describes_the_file(exported: dict[str, SemanticModel]) -> None:
    metadata = exported["squeezeseg"].metadata
    assert metadata.backbone == "squeezeseg" and metadata.input_channels == 5
    assert metadata.geometry == {
        "height": 64,
        "width": 2048,
        "fov_up_deg": 3.0,
        "fov_down_deg": -25.0,
    }
    assert metadata.learning_map_inv[1] == 10 and metadata.class_names[9] == "road"
    assert metadata.export["parity"]["max_abs_probability"] <= 1e-4
    assert exported["v2"].metadata.means == (12.12,) and exported["v2"].metadata.input_channels == 1


def test_exported_module_rejects_wrong_shapes(exported: dict[str, SemanticModel]) -> None:
    with pytest.raises(torch.jit.Error, match=r"wants \[B, 1, H, W\]"):
        exported["v2"](torch.zeros(1, 5, 64, 2048))
    with pytest.raises(torch.jit.Error, match="wants H, W"):
        exported["v2"](torch.zeros(1, 1, 64, 1024))


def test_darknet_is_refused_by_name(shared_dir: Path, tmp_path: Path) -> None:
    directory = _copy(shared_dir / V2_DIR, tmp_path / "darknet")
    arch = directory / "arch_cfg.yaml"
    arch.write_text(arch.read_text().replace("name: squeezesegV2", "name: darknet"))
    with pytest.raises(
        BonnetalError,
        match=r"backbone 'darknet' is not supported yet \(supported: squeezeseg, squeezesegV2\)",
    ):
        read_bonnetal(directory)


@pytest.mark.parametrize("missing", ["arch_cfg.yaml", "data_cfg.yaml", *WEIGHT_FILES])
def test_a_missing_file_is_named(shared_dir: Path, tmp_path: Path, missing: str) -> None:
    directory = _copy(shared_dir / V2_DIR, tmp_path / "model")
    (directory / missing).unlink()
    with pytest.raises(BonnetalError, match=rf"{missing}: missing"):
        read_bonnetal(directory)


def test_corrupt_and_unsafe_weight_files_are_refused(shared_dir: Path, tmp_path: Path) -> None:
    directory = _copy(shared_dir / V2_DIR, tmp_path / "model")
    head = directory / "segmentation_head"
    head.write_bytes(head.read_bytes()[:1000])
    with pytest.raises(BonnetalError, match="segmentation_head"):
        read_bonnetal(directory)
    torch.save(torch.nn.Conv2d(64, 20, 3), head)  # a whole pickled module, not a state dict
    with pytest.raises(BonnetalError, match="segmentation_head: refused to unpickle"):
        read_bonnetal(directory)
    torch.save({"1.weight": torch.zeros(20, 64, 1, 1), "1.bias": torch.zeros(20)}, head)
    with pytest.raises(BonnetalError, match=r"segmentation_head: does not fit.*wrong shape"):
        read_bonnetal(directory)


def test_non_model_files_are_refused_by_the_loader(tmp_path: Path) -> None:
    with pytest.raises(SemanticModelError, match="no such"):
        load_semantic_model(tmp_path / "absent.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a model")
    with pytest.raises(SemanticModelError, match=r"junk\.pt"):
        load_semantic_model(tmp_path / "junk.pt")


def _channels_last(tensor: torch.Tensor) -> torch.Tensor:
    return tensor.contiguous(memory_format=torch.channels_last)


def test_merged_expands_equal_the_concatenated_pair() -> None:
    torch.manual_seed(0)
    fire = Fire(32, 16, 24, 40, batch_norm=False).eval()
    x = torch.randn(2, 16, 8, 32)
    merged = merge_expands(fire.expand1x1, fire.expand3x3)
    with torch.no_grad():
        want = torch.cat((fire.expand1x1(x), fire.expand3x3(x)), dim=1)
        torch.testing.assert_close(merged(x), want, atol=1e-5, rtol=0)


def test_upsample_conv_equals_the_transposed_convolution() -> None:
    torch.manual_seed(0)
    upconv = torch.nn.ConvTranspose2d(8, 8, (1, 4), (1, 2), (0, 1)).eval()
    x = torch.randn(2, 8, 4, 16) - 0.5  # negative values: the ReLU matters
    with torch.no_grad():
        want = torch.relu(upconv(x))
        for layout in (lambda t: t, _channels_last):  # exact in NCHW; a free view in NHWC
            got = UpsampleConv(upconv)(layout(x))
            assert got.shape == want.shape == (2, 8, 4, 32)
            torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="not a"):
        UpsampleConv(torch.nn.ConvTranspose2d(8, 8, (1, 2), (1, 2)))


def test_split_convolution_equals_the_convolution_of_the_concatenation() -> None:
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(48, 20, 3, padding=1).eval()
    parts = [torch.randn(1, 16, 6, 12), torch.randn(1, 32, 6, 12)]
    with torch.no_grad():
        torch.testing.assert_close(
            SplitConv(conv, [16, 32])(parts), conv(torch.cat(parts, dim=1)), atol=1e-5, rtol=0
        )


def test_skip_head_equals_the_head_of_conv1b_at_borders_too() -> None:
    torch.manual_seed(0)
    head, conv1b = torch.nn.Conv2d(64, 20, 3, padding=1), torch.nn.Conv2d(5, 64, 1)
    x = torch.randn(1, 5, 6, 10)
    x[:, :, 0, :3] = 0.0  # empty pixels (normalised to 0) still see conv1b's bias
    with torch.no_grad():
        want = head(conv1b(x)) - head.bias.view(1, -1, 1, 1)
        got = skip_head(head, conv1b)(torch.cat((x, torch.ones_like(x[:, :1])), dim=1))
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)


@pytest.mark.parametrize(("backbone", "in_channels"), [("squeezesegV2", 1), ("squeezeseg", 5)])
def test_inference_network_equals_the_eager_logits(backbone: str, in_channels: int) -> None:
    torch.manual_seed(0)
    network = RangeNet(RangeNetConfig(backbone, in_channels=in_channels)).eval()
    with torch.no_grad():  # batch norm statistics that are not the identity
        for module in network.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.5, 0.5)
                module.running_var.uniform_(0.5, 2.0)
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.2, 0.2)
    x = torch.randn(2, in_channels, 16, 64)
    x[:, :, :, :5] = 0.0  # an empty band, as normalise() leaves it
    rewritten = InferenceNetwork(fold_batch_norm(network)).eval()
    with torch.no_grad():
        want = network.logits(x)
        torch.testing.assert_close(rewritten(x), want, atol=1e-4, rtol=0)
        frozen = torch.jit.freeze(torch.jit.script(rewritten.to(memory_format=torch.channels_last)))
        torch.testing.assert_close(frozen(_channels_last(x)), want, atol=1e-4, rtol=0)
    if network.config.batch_norm:
        with pytest.raises(ValueError, match="fold the batch norms first"):
            InferenceNetwork(network)
