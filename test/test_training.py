"""train end to end on tiny data (a 14-scan simulated drive at 16 x 128, one channel stage): the
files it writes, exact resumption, the loss going down, augmentation keeping the geometry valid,
the cache, and the one-line refusals. One torch thread: bit-identical runs need a fixed count."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from torch.nn.utils import get_total_norm

from pcpnet_ros.cli import export_model, train_semantic
from pcpnet_ros.cli import train as train_cli
from pcpnet_ros.cli.train import main
from pcpnet_ros.evaluation.windows import evaluation_windows
from pcpnet_ros.model.checkpoint import read_checkpoint
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.model.runtime import ModelRuntime
from pcpnet_ros.range_image import project
from pcpnet_ros.sources import open_source
from pcpnet_ros.training import TrainingConfig, train
from pcpnet_ros.training.distributed import start
from pcpnet_ros.training.options import config_from
from pcpnet_ros.training.pcpnet.data import augment, cached_source
from pcpnet_ros.training.pcpnet.loss import training_loss
from pcpnet_ros.training.pcpnet.task import TRAINING_KEY, PCPNetTask
from pcpnet_ros.training.pcpnet.validation import BASELINES
from pcpnet_ros.training.rangenet.config import SemanticTrainingConfig
from pcpnet_ros.training.run_control import RunControl

from model_presets import TINY
from tool_output import run_tool, tool_stdout

TRAIN, VAL = "sim:seed=0,scans=14", "sim:seed=1,scans=11"
CONFIG = replace(TINY, feedforward=1024)
"""TINY with the feed-forward width the authors' hyper_parameters imply, so that
model/checkpoint.py rebuilds the same network from them."""


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


def quiet(_: str) -> None:
    """A log that drops every line."""


@pytest.fixture(scope="module")
def trained(cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three steps of two windows with validation at steps 0, 2, 3: the output folder."""
    folder = tmp_path_factory.mktemp("train")
    model_config = folder / "tiny.json"
    model_config.write_text(json.dumps(CONFIG.to_dict()))
    out = folder / "run"
    status, stdout, stderr = run_tool(
        main,
        "--train",
        TRAIN,
        "--val",
        VAL,
        "--out",
        str(out),
        "--model-config",
        str(model_config),
        "--max-steps",
        "3",
        "--val-every",
        "2",
        "--cache",
        str(cache),
        "--threads",
        "1",
        "--max-grad-norm",
        "0.5",
    )
    assert status == 0, stderr
    assert "[done] step 3" in stdout
    return out


def rows(out: Path) -> list[dict[str, str]]:
    with (out / "training.csv").open(newline="") as stream:
        return list(csv.DictReader(stream))


def test_writes_log_curves_checkpoint_and_model(trained: Path) -> None:
    log = rows(trained)
    assert [row["step"] for row in log] == ["0", "1", "2", "3"]
    assert [int(row["samples"]) for row in log] == [0, 2, 4, 6]
    assert all(float(row["loss"]) > 0 for row in log[1:])
    assert [bool(row["val_chamfer"]) for row in log] == [True, False, True, True]
    assert float(log[1]["lr"]) == pytest.approx(1e-3)
    with Image.open(trained / "curves.png") as picture:
        assert picture.size[0] > 500
    runtime = ModelRuntime(trained / "model.pt")
    assert runtime.metadata.weights["global_step"] == 3
    ranges, logits = runtime.predict(np.full((5, 16, 128), 10.0, dtype=np.float32))
    assert ranges.shape == logits.shape == (5, 16, 128)


def test_checkpoint_is_read_by_the_model_package_and_export_model(trained: Path) -> None:
    checkpoint = read_checkpoint(trained / "last.ckpt")
    assert replace(checkpoint.config, dropout=CONFIG.dropout) == CONFIG
    assert checkpoint.global_step == 3
    assert set(checkpoint.hyper_parameters) >= {"MODEL", "DATA_CONFIG"}
    model = PCPNet(checkpoint.config)
    model.load_state_dict(checkpoint.state_dict)
    tool_stdout(export_model.main, str(trained / "last.ckpt"), "--out", str(trained / "e.pt"))
    assert ModelRuntime(trained / "e.pt").metadata.weights["trained"] is True


def test_best_checkpoint_is_the_step_with_the_lowest_validation(trained: Path) -> None:
    validated = [row for row in rows(trained)[1:] if row["val_chamfer"]]
    best = min(validated, key=lambda row: float(row["val_chamfer"]))
    checkpoint = torch.load(trained / "best.ckpt", weights_only=True)
    assert checkpoint["global_step"] == int(best["step"])
    assert checkpoint[TRAINING_KEY]["best"] == pytest.approx(float(best["val_chamfer"]))
    last = torch.load(trained / "last.ckpt", weights_only=True)
    assert last[TRAINING_KEY]["best"] == checkpoint[TRAINING_KEY]["best"]
    same = all(
        torch.equal(value, last["state_dict"][key])
        for key, value in checkpoint["state_dict"].items()
    )
    assert same == (best["step"] == "3")


@pytest.mark.parametrize("max_grad_norm", [0.0, 1e-3])
def test_max_grad_norm_clips_the_gradient_of_a_step(cache: Path, tmp_path: Path, max_grad_norm):
    config = TrainingConfig(
        train=(TRAIN,), out=tmp_path, model=CONFIG, cache=cache, threads=1, export=False,
        max_grad_norm=max_grad_norm,
    )  # fmt: skip
    processes = start("cpu")
    task = PCPNetTask(config)
    task.load(processes)
    net, optimizer = task.build(processes)
    task.step(net, optimizer, [0, 1], 0)
    norm = float(get_total_norm([p.grad for p in task.model.parameters() if p.grad is not None]))
    if max_grad_norm:
        assert norm <= max_grad_norm * (1 + 1e-4)
    else:  # unclipped, the same step's gradient is far larger
        assert norm > 100 * 1e-3


def test_resumed_run_equals_uninterrupted_bit_for_bit(cache: Path, tmp_path: Path) -> None:
    """Dropout, flip and roll, sampled Chamfer and accumulation on; the resumed part crosses an
    epoch boundary (learning-rate decay, a new order). The checkpoint it resumes lacks a config
    field added later (min_step), as one written before it existed does: it stands at its
    default."""
    base = TrainingConfig(
        train=(TRAIN,),
        out=tmp_path / "whole",
        model=CONFIG,
        batch_size=1,
        accumulate=2,
        chamfer_weight=1.0,
        chamfer_points=256,
        gamma=0.5,
        max_steps=3,
        checkpoint_every=1,
        cache=cache,
        threads=1,
        export=False,
    )
    whole = train(base, quiet)
    first = replace(base, out=tmp_path / "parts", max_steps=1)
    train(first, quiet)
    older = torch.load(first.out / "last.ckpt", weights_only=True)
    del older[TRAINING_KEY]["config"]["min_step"]
    torch.save(older, first.out / "older.ckpt")
    resumed = train(replace(first, max_steps=3, resume=first.out / "older.ckpt"), quiet)
    assert resumed.position.step == whole.position.step == 3
    a = torch.load(whole.checkpoint, weights_only=True)
    b = torch.load(resumed.checkpoint, weights_only=True)
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    for left, right in zip(
        a["optimizer_states"][0]["state"].values(),
        b["optimizer_states"][0]["state"].values(),
        strict=True,
    ):
        assert all(torch.equal(left[name], right[name]) for name in left)
    assert a["lr_schedulers"] == b["lr_schedulers"]
    columns = ("step", "samples", "loss", "range_loss", "mask_loss", "chamfer_loss", "lr")
    assert [[row[c] for c in columns] for row in rows(whole.log.parent)] == [
        [row[c] for c in columns] for row in rows(resumed.log.parent)
    ]


def test_loss_decreases_on_a_fixed_batch(cache: Path) -> None:
    source = cached_source(TRAIN, CONFIG.geometry, 5, 5, cache)
    images = torch.from_numpy(np.stack([source.window(0), source.window(3)]))
    torch.manual_seed(0)
    model = PCPNet(CONFIG)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(8):
        optimizer.zero_grad()
        ranges, logits = model(images[:, None, :5])
        terms = training_loss(ranges, logits, images[:, 5:], 1.0, CONFIG.geometry, 0.5, 256, [0, 1])
        terms.total.backward()
        optimizer.step()
        losses.append(float(terms.total.detach()))
        assert terms.chamfer is not None and float(terms.chamfer.detach()) > 0
    assert losses[-1] < 0.8 * losses[0]


def test_cache_holds_the_pipeline_windows_memory_mapped(cache: Path) -> None:
    source = cached_source(VAL, CONFIG.geometry, 5, 5, cache)
    assert isinstance(source.ranges, np.memmap)
    with open_source(VAL) as scans:
        windows = list(evaluation_windows(scans, 5, 5, CONFIG.geometry))
    assert [tuple(row) for row in source.windows] == [w.indices for w in windows]
    for number, window in enumerate(windows):
        expected = np.concatenate([window.past.ranges, window.future_range])
        assert np.array_equal(source.window(number), expected)
    assert cached_source(VAL, CONFIG.geometry, 5, 5, cache).folder == source.folder
    baselines = json.loads((source.folder / "baselines.json").read_text())
    assert set(baselines["0"]) == set(BASELINES)


def test_flip_and_roll_are_a_mirrored_and_rotated_scan() -> None:
    """Reversing the columns is projecting the scan with y -> -y; rolling by k columns is
    projecting it turned by -2 pi k / W about z (up to pixels on a column border)."""
    with open_source(TRAIN) as scans:
        points = scans[0].points[:, :3].astype(np.float64)
    geometry = CONFIG.geometry
    image = project(points.astype(np.float32), geometry).range[None]
    seed = next(s for s in range(100) if np.random.default_rng(s).random() < 0.5)
    draws = np.random.default_rng(seed)
    draws.random()  # the flip's draw
    shift = int(draws.integers(geometry.width))
    augmented = augment(image, np.random.default_rng(seed), True, True)
    angle = -2 * np.pi * shift / geometry.width
    mirrored = points * [1.0, -1.0, 1.0]
    turned = mirrored.copy()
    turned[:, 0] = mirrored[:, 0] * np.cos(angle) - mirrored[:, 1] * np.sin(angle)
    turned[:, 1] = mirrored[:, 0] * np.sin(angle) + mirrored[:, 1] * np.cos(angle)
    expected = project(turned.astype(np.float32), geometry).range
    assert np.mean(np.isclose(augmented[0], expected, rtol=0, atol=1e-4)) > 0.97


def test_missing_semantic_model_refused_in_one_line(tmp_path: Path) -> None:
    status, _, stderr = run_tool(
        main, "--train", TRAIN, "--out", str(tmp_path), "--semantic-model", "m"
    )
    assert status == 2
    assert stderr == "train: error: --semantic-model: m: no such semantic model file\n"


def test_bad_source_and_bad_resume_one_line_exit_2(
    tmp_path: Path, trained: Path, cache: Path
) -> None:
    status, _, stderr = run_tool(main, "--train", str(tmp_path / "nowhere"), "--out", str(tmp_path))
    assert status == 2
    assert stderr.startswith("train: error: ") and stderr.count("\n") == 1
    assert "no such file or folder" in stderr
    status, _, stderr = run_tool(
        main,
        "--train",
        TRAIN,
        "--out",
        str(tmp_path),
        "--resume",
        str(trained / "last.ckpt"),
        "--lr",
        "0.01",
        "--cache",
        str(cache),
    )
    assert status == 2
    assert "trained with other val, lr, model, max_grad_norm;" in stderr
    assert stderr.count("\n") == 1


@pytest.mark.parametrize(
    ("cli", "config"), [(train_cli, TrainingConfig), (train_semantic, SemanticTrainingConfig)]
)
def test_options_default_to_the_tools_config(cli: object, config: type[RunControl]) -> None:
    """Both tools declare their options once, as their config's fields (training/options.py),
    each defaulting to its config class: PCPNet's 50 epochs at 1e-3, RangeNet++'s 150 at
    0.002; the run-control fields a resumed run must share are the same for both."""
    command = cli.COMMAND  # type: ignore[attr-defined]
    args = command.parser().parse_args(["--train", TRAIN, "--out", "o"])
    assert config_from(config, args) == config(train=(TRAIN,), out=Path("o"))
    assert (args.epochs, args.lr) == ((50, 1e-3) if config is TrainingConfig else (150, 0.002))
    shared = ("train", "val", "batch_size", "lr", "gamma", "flip", "roll", "seed")
    assert config.exact_fields()[: len(shared)] == shared
