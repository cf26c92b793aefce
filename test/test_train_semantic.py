"""Semantic training: `train --semantic-model` (alpha_S L_S through a frozen exported RangeNet++)
and `train_semantic` (a RangeNet++ from labelled scans: loss, resumption, export, mIoU, errors).
Tiny 16 x 128 images throughout, one torch thread."""

from __future__ import annotations

import csv
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from pcpnet_ros.cli import train as train_cli
from pcpnet_ros.cli import train_semantic as semantic_cli
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.semantics.bonnetal import CHANNELS, BonnetalModel, read_bonnetal
from pcpnet_ros.semantics.export import export_semantic_model
from pcpnet_ros.semantics.rangenet import RangeNet, RangeNetConfig
from pcpnet_ros.semantics.runtime import load_semantic_model
from pcpnet_ros.training import TrainingConfig, train
from pcpnet_ros.training.pcpnet.data import WindowSet, cached_source, load_batch
from pcpnet_ros.training.pcpnet.loss import load_semantic_term, semantic_term_loss
from pcpnet_ros.training.rangenet.data import (
    ScanSet,
    augment_scan,
    class_frequencies,
    labelled_source,
    load_scans,
)
from pcpnet_ros.training.rangenet.loss import class_weights, segmentation_loss
from pcpnet_ros.training.rangenet.task import InputScaling

from model_presets import TINY
from tool_output import run_tool

TRAIN, VAL = "sim:seed=0,scans=12", "sim:seed=1,scans=4"
"""Labelled simulated drives: 12 scans give PCPNet 3 windows of 5 + 5."""

LABELLED = "sim:seed=0,scans=6"
"""train_semantic's drive: 3 steps of 2 scans per epoch."""

SIZE = f"{TINY.geometry.height}x{TINY.geometry.width}"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


def quiet(_: str) -> None:
    """A log that drops every line."""


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as stream:
        return list(csv.DictReader(stream))


def _fixture_model(shared_dir: Path, height: int, width: int) -> BonnetalModel:
    """The random-weight lidar-bonnetal fixture, described for another image size."""
    model = read_bonnetal(shared_dir / "fixtures" / "rangenet_squeezesegV2_range_random")
    return replace(model, geometry={**model.geometry, "height": height, "width": width})


@pytest.fixture(scope="module")
def semantic_file(shared_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fixture's range-only SqueezeSegV2 exported at the tiny geometry."""
    model = _fixture_model(shared_dir, TINY.geometry.height, TINY.geometry.width)
    out = tmp_path_factory.mktemp("semantic") / "tiny_semantic.pt"
    return export_semantic_model(model.build(), model, out, log=quiet).path


@pytest.fixture(scope="module")
def geometry_semantic_file(shared_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-weight SqueezeSegV2 reading range, x, y, z (train_semantic --channels
    geometry) exported at the tiny geometry."""
    model = _fixture_model(shared_dir, TINY.geometry.height, TINY.geometry.width)
    torch.manual_seed(0)
    config = RangeNetConfig(in_channels=4)
    model = replace(
        model,
        config=config,
        channels=CHANNELS[:4],
        means=(12.12, 10.88, 0.23, -1.04),
        stds=(12.32, 11.47, 6.91, 0.86),
        parts=RangeNet(config).part_state_dicts(),
    )
    out = tmp_path_factory.mktemp("semantic") / "tiny_geometry.pt"
    return export_semantic_model(model.build(), model, out, log=quiet).path


def _config(out: Path, cache: Path, semantic: Path, **changes: object) -> TrainingConfig:
    values: dict[str, object] = {
        "train": (TRAIN,),
        "out": out,
        "model": TINY,
        "max_steps": 2,
        "batch_size": 1,
        "checkpoint_every": 1,
        "cache": cache,
        "threads": 1,
        "export": False,
        "semantic_model": semantic,
    }
    values.update(changes)
    return TrainingConfig(**values)  # type: ignore[arg-type]


def test_train_with_semantic_model_logs_finite_semantic_loss(
    semantic_file: Path, cache: Path, tmp_path: Path
) -> None:
    result = train(_config(tmp_path / "run", cache, semantic_file), log=quiet)
    logged = [row for row in rows(result.log) if row["loss"]]
    assert len(logged) == 2
    for row in logged:
        l_s = float(row["semantic_loss"])
        assert math.isfinite(l_s) and l_s > 0
        total = float(row["range_loss"]) + float(row["mask_loss"]) + l_s  # alpha_S = 1
        assert float(row["loss"]) == pytest.approx(total, rel=1e-5)
    content = torch.load(result.checkpoint, weights_only=True)
    assert content["hyper_parameters"]["TRAIN"]["LOSS_WEIGHT_SEMANTIC"] == 1.0


@pytest.mark.parametrize("network", ["semantic_file", "geometry_semantic_file"])
def test_semantic_gradients_reach_pcpnet(
    network: str, cache: Path, request: pytest.FixtureRequest
) -> None:
    semantic_file = request.getfixturevalue(network)
    source = cached_source(TRAIN, TINY.geometry, 5, 5, cache)
    images, seeds = load_batch(WindowSet([source]), [0, 1], 0, 0, False, False)
    torch.manual_seed(0)
    model = PCPNet(TINY)
    ranges, _ = model(images[:, None, :5])
    term = load_semantic_term(semantic_file, 1.0, TINY.geometry, torch.device("cpu"))
    assert (term.directions is None) == (network == "semantic_file")
    loss = semantic_term_loss(ranges, images[:, 5:], term, seeds)
    assert 0 < float(loss.detach()) < 2
    loss.backward()  # type: ignore[no-untyped-call]
    gradients = [p.grad for p in model.parameters() if p.grad is not None]
    assert gradients and all(torch.isfinite(g).all() for g in gradients)
    assert sum(float(g.abs().sum()) for g in gradients) > 0
    assert all(not p.requires_grad for p in term.network.parameters())


def test_semantic_resume_checks_weight_and_file(
    semantic_file: Path, shared_dir: Path, cache: Path, tmp_path: Path
) -> None:
    first = train(_config(tmp_path / "run", cache, semantic_file, max_steps=1), log=quiet)
    other = _fixture_model(shared_dir, TINY.geometry.height, TINY.geometry.width)
    other_parts = RangeNet(other.config).part_state_dicts()
    other_file = tmp_path / "other.pt"
    other = replace(other, parts=other_parts)
    export_semantic_model(other.build(), other, other_file, log=quiet)
    resumed = _config(tmp_path / "run", cache, other_file, max_steps=2, resume=first.checkpoint)
    with pytest.raises(Exception, match="another --semantic-model file"):
        train(resumed, log=quiet)
    with pytest.raises(Exception, match="other semantic_weight"):
        train(replace(resumed, semantic_model=semantic_file, semantic_weight=0.5), log=quiet)


def test_semantic_model_bad_inputs_one_line_exit_2(
    semantic_file: Path, shared_dir: Path, tmp_path: Path
) -> None:
    base = ["--train", TRAIN, "--out", str(tmp_path / "run")]
    status, _, stderr = run_tool(train_cli.main, *base, "--semantic-model", str(tmp_path / "no.pt"))
    assert status == 2 and stderr.count("\n") == 1
    assert stderr.startswith("train: error: --semantic-model: ") and "no such" in stderr
    status, _, stderr = run_tool(train_cli.main, *base, "--semantic-weight", "2")
    assert (status, stderr) == (
        2,
        "train: error: --semantic-weight: give the network with --semantic-model\n",
    )
    status, _, stderr = run_tool(train_cli.main, *base, "--semantic-model", str(semantic_file))
    assert status == 2 and stderr.count("\n") == 1 and "made for 16 x 128" in stderr
    five = _fixture_model(shared_dir, 16, 128)
    config = RangeNetConfig(in_channels=len(CHANNELS))
    five = replace(
        five,
        config=config,
        channels=CHANNELS,
        means=(12.12, 10.88, 0.23, -1.04, 0.21),
        stds=(12.32, 11.47, 6.91, 0.86, 0.16),
        parts=RangeNet(config).part_state_dicts(),
    )
    five_file = export_semantic_model(five.build(), five, tmp_path / "five.pt", log=quiet).path
    status, _, stderr = run_tool(train_cli.main, *base, "--semantic-model", str(five_file))
    assert status == 2 and stderr.count("\n") == 1 and "needs remission" in stderr


def _semantic_args(out: Path, cache: Path, *extra: str) -> list[str]:
    return [
        "--train", LABELLED, "--val", VAL, "--out", str(out), "--size", SIZE,
        "--cache", str(cache), "--threads", "1", "--checkpoint-every", "2", *extra,
    ]  # fmt: skip


@pytest.fixture(scope="module")
def semantic_run(cache: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """train_semantic for 4 steps (across the epoch boundary at 3), validating at 0, 2, 4."""
    out = tmp_path_factory.mktemp("semantic_run") / "run"
    args = _semantic_args(out, cache, "--max-steps", "4", "--val-every", "2")
    status, stdout, stderr = run_tool(semantic_cli.main, *args)
    assert status == 0, stderr
    return out, stdout


def test_train_semantic_writes_checkpoint_log_bonnetal_dir_and_export(
    semantic_run: tuple[Path, str],
) -> None:
    out, stdout = semantic_run
    assert "[done] step 4" in stdout and "[val] mean IoU 0." in stdout
    logged = rows(out / "semantic.csv")
    assert [row["step"] for row in logged] == ["0", "1", "2", "3", "4"]
    assert [bool(row["val_miou"]) for row in logged] == [True, False, True, False, True]
    assert all(0 <= float(row["val_miou"]) <= 1 for row in logged if row["val_miou"])
    assert (out / "semantic_curves.png").stat().st_size > 0
    bonnetal = read_bonnetal(out / "rangenet")
    assert bonnetal.geometry["height"] == 16 and bonnetal.channels == ("range",)
    checkpoint = torch.load(out / "last.ckpt", weights_only=True)
    for name, state in bonnetal.parts.items():
        assert all(torch.equal(state[key], checkpoint[name][key]) for key in state)
    loaded = load_semantic_model(out / "semantic.pt")
    assert loaded.metadata.input_channels == 1 and loaded.metadata.geometry["width"] == 128


def test_train_semantic_resume_equals_uninterrupted(
    semantic_run: tuple[Path, str], cache: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    status, _, stderr = run_tool(
        semantic_cli.main, *_semantic_args(out, cache, "--max-steps", "2", "--val-every", "2")
    )
    assert status == 0, stderr
    status, _, stderr = run_tool(
        semantic_cli.main,
        *_semantic_args(out, cache, "--max-steps", "4", "--val-every", "2"),
        "--resume",
        str(out / "last.ckpt"),
    )
    assert status == 0, stderr
    mine = torch.load(out / "last.ckpt", weights_only=True)
    theirs = torch.load(semantic_run[0] / "last.ckpt", weights_only=True)
    for name in ("backbone", "segmentation_decoder", "segmentation_head"):
        assert all(torch.equal(mine[name][key], theirs[name][key]) for key in mine[name])
    columns = ("step", "loss", "lr", "val_miou")
    expected = [[row[c] for c in columns] for row in rows(semantic_run[0] / "semantic.csv")]
    assert [[row[c] for c in columns] for row in rows(out / "semantic.csv")] == expected


def test_adam_run_keeps_adam_state_and_resumes_only_with_adam(cache: Path, tmp_path: Path) -> None:
    out = tmp_path / "adam"
    args = _semantic_args(out, cache, "--max-steps", "2", "--optimizer", "adam", "--lr", "1e-3")
    status, _, stderr = run_tool(semantic_cli.main, *args, "--no-export")
    assert status == 0, stderr
    state = torch.load(out / "last.ckpt", weights_only=True)["optimizer_states"][0]["state"]
    assert state and all("exp_avg_sq" in entry for entry in state.values())
    status, _, stderr = run_tool(
        semantic_cli.main,
        *_semantic_args(out, cache, "--max-steps", "3", "--lr", "1e-3"),
        "--resume",
        str(out / "last.ckpt"),
    )
    assert status == 2 and "trained with other optimizer" in stderr and stderr.count("\n") == 1


def test_segmentation_loss_decreases_on_a_fixed_batch(cache: Path) -> None:
    source = labelled_source(LABELLED, TINY.geometry, 1, cache)
    channels, labels = load_scans(ScanSet([source]), [0, 1], 0, 0, False, False)
    weights = class_weights(class_frequencies([source], 20), 0.001)
    assert weights[0] == 0 and (weights[1:] > 0).all()
    torch.manual_seed(0)
    network = torch.nn.Sequential(InputScaling(1), RangeNet(RangeNetConfig(dropout=0.0)))
    optimizer = torch.optim.SGD(network.parameters(), lr=0.01, momentum=0.9)
    losses = []
    for _ in range(8):
        optimizer.zero_grad()
        loss = segmentation_loss(network(channels), labels, weights)
        loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0], losses


def test_crop_cuts_consecutive_columns_wrapping_with_their_labels(cache: Path) -> None:
    source = labelled_source(LABELLED, TINY.geometry, 1, cache)
    channels, labels = ScanSet([source])[0]
    width = channels.shape[-1]
    starts = set()
    for seed in range(12):
        cut, classes = augment_scan(
            channels, labels, np.random.default_rng(seed), False, False, crop=48
        )
        assert cut.shape == (1, channels.shape[1], 48) and classes.shape == (labels.shape[0], 48)
        start = next(s for s in range(width) if np.array_equal(cut[0, :, 0], channels[0, :, s]))
        columns = (start + np.arange(48)) % width
        assert np.array_equal(cut, channels[..., columns])
        assert np.array_equal(classes, labels[..., columns])
        starts.add(start)
    assert len(starts) > 6 and any(start > width - 48 for start in starts)  # random, wrapping
    batch, classes = load_scans(ScanSet([source]), [0, 1], 0, 0, True, True, crop=32)
    assert batch.shape == (2, 1, channels.shape[1], 32) and classes.shape[-1] == 32


def test_train_semantic_bad_inputs_one_line_exit_2(
    semantic_run: tuple[Path, str], tmp_path: Path
) -> None:
    base = ["--train", LABELLED, "--out", str(tmp_path / "run")]
    status, _, stderr = run_tool(semantic_cli.main, *base, "--size", "16x100")
    assert (status, stderr) == (
        2,
        "train_semantic: error: image width 100: RangeNet++ needs a multiple of 16\n",
    )
    status, _, stderr = run_tool(
        semantic_cli.main, "--train", str(tmp_path / "nowhere"), "--out", "o"
    )
    assert status == 2 and stderr.startswith("train_semantic: error: ")
    assert stderr.count("\n") == 1 and "no such file or folder" in stderr
    status, _, stderr = run_tool(semantic_cli.main, *base, "--size", SIZE, "--crop-width", "40")
    assert (status, stderr) == (
        2,
        "train_semantic: error: --crop-width 40: give a multiple of 16 up to the image width 128\n",
    )
    status, _, stderr = run_tool(semantic_cli.main, *base, "--size", "16")
    assert status == 2 and "--size 16: give HxW" in stderr and stderr.count("\n") == 1
    status, _, stderr = run_tool(
        semantic_cli.main, *base, "--size", SIZE, "--resume", str(tmp_path / "none.ckpt")
    )
    assert status == 2 and "no such checkpoint file" in stderr and stderr.count("\n") == 1


def test_pixel_drop_empties_points_with_their_labels_and_nothing_else(cache: Path) -> None:
    source = labelled_source(LABELLED, TINY.geometry, 1, cache)
    channels, labels = ScanSet([source])[0]
    valid = channels[0] > 0
    same, _ = augment_scan(channels, labels, np.random.default_rng(0), False, False)
    assert np.array_equal(same, channels)
    fractions = []
    for seed in range(8):
        dropped, classes = augment_scan(
            channels, labels, np.random.default_rng(seed), False, False, pixel_drop=0.5
        )
        emptied = valid & (dropped[0] < 0)
        assert np.all(dropped[:, emptied] == -1.0) and np.all(classes[emptied] == 0)
        kept = ~emptied
        assert np.array_equal(dropped[:, kept], channels[:, kept])
        assert np.array_equal(classes[kept], labels[kept])
        fractions.append(emptied.sum() / valid.sum())
    assert 0 < min(fractions) < max(fractions) < 0.5  # drawn per scan, below the cap


def test_geometry_network_reads_range_and_xyz_and_ignores_remission(
    cache: Path, tmp_path: Path
) -> None:
    out = tmp_path / "geometry"
    args = _semantic_args(out, cache, "--max-steps", "1", "--channels", "geometry")
    status, _, stderr = run_tool(semantic_cli.main, *args, "--pixel-drop", "0.05")
    assert status == 0, stderr
    source = labelled_source(LABELLED, TINY.geometry, 4, cache)
    five = labelled_source(LABELLED, TINY.geometry, 5, cache)
    assert source.channels.shape[1] == 4
    assert np.array_equal(source.channels[0], five.channels[0, :4])
    bonnetal = read_bonnetal(out / "rangenet")
    assert bonnetal.channels == ("range", "x", "y", "z")
    model = load_semantic_model(out / "semantic.pt")
    assert model.metadata.input_channels == 5
    inputs = torch.from_numpy(five.channels[:1].copy())
    changed = inputs.clone()
    changed[:, 4] = torch.where(inputs[:, 0] > 0, 1.0 - inputs[:, 4], inputs[:, 4])
    moved = inputs.clone()
    moved[:, 3] = torch.where(inputs[:, 0] > 0, inputs[:, 3] + 1.0, inputs[:, 3])
    with torch.no_grad():
        assert torch.equal(model(inputs), model(changed))
        assert not torch.allclose(model(inputs), model(moved))  # it reads z
    status, _, stderr = run_tool(semantic_cli.main, *args, "--pixel-drop", "1")
    assert (status, stderr) == (
        2,
        "train_semantic: error: --pixel-drop 1.0: give a fraction in [0, 1)\n",
    )


def test_init_starts_from_a_bonnetal_folder_and_refuses_another_network(
    semantic_run: tuple[Path, str], cache: Path, tmp_path: Path
) -> None:
    start = semantic_run[0] / "rangenet"
    out = tmp_path / "init"
    short = ("--max-steps", "1", "--no-export", "--val-every", "0")
    args = _semantic_args(out, cache, *short)
    status, _, stderr = run_tool(
        semantic_cli.main, *args, "--optimizer", "adam", "--lr", "1e-12", "--init", str(start)
    )
    assert status == 0, stderr
    trained = torch.load(out / "last.ckpt", weights_only=True)["backbone"]
    initial = read_bonnetal(start).parts["backbone"]
    weights = [key for key in initial if key.endswith("weight") and initial[key].dim() == 4]
    assert weights and all(torch.allclose(trained[k], initial[k], atol=1e-6) for k in weights)
    fresh_args = _semantic_args(tmp_path / "fresh", cache, *short, "--optimizer", "adam")
    status, _, stderr = run_tool(semantic_cli.main, *fresh_args, "--lr", "1e-12")
    assert status == 0, stderr
    fresh = torch.load(tmp_path / "fresh" / "last.ckpt", weights_only=True)["backbone"]
    assert not all(torch.allclose(fresh[k], initial[k], atol=1e-6) for k in weights)
    status, _, stderr = run_tool(
        semantic_cli.main, *args, "--channels", "geometry", "--init", str(start)
    )
    assert status == 2 and stderr.count("\n") == 1
    assert "--init" in stderr and "its channels is ('range',)" in stderr
    status, _, stderr = run_tool(semantic_cli.main, *args, "--init", str(tmp_path / "nowhere"))
    assert status == 2 and stderr.startswith("train_semantic: error: --init: ")
    assert stderr.count("\n") == 1
