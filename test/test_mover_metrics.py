"""The mover metrics: a box moving at a known speed scored against a prediction that moved it
right (0) and the rigid world's frozen box (2 (v k dt)^2 up to the cap), as points and as range
images; `evaluate` reporting them for every method on labelled simulated drives (read in memory
and from a KITTI folder), and leaving them out, with one note, where the source has no labels."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from pcpnet_ros.cli.evaluate import main
from pcpnet_ros.evaluation import METHODS
from pcpnet_ros.evaluation.movers import (
    MOVER_METRICS,
    MOVER_RADIUS,
    RANGE_TOLERANCE,
    mover_chamfer,
    mover_scores,
)
from pcpnet_ros.labels import CAR, MOVING_CAR, MOVING_PERSON, ROAD, moving_pixels, pixel_labels
from pcpnet_ros.range_image import KITTI_HDL64, project
from pcpnet_ros.sim.simulator import write_dataset
from pcpnet_ros.sources import open_source

from model_presets import TINY
from tool_output import tool_stdout

SCAN_PERIOD = 0.1
STEPS = 5
LABELLED = "sim:seed=302,scans=10,vary=1"
"""A simulated drive whose first window has a car passing the ego and pedestrians."""


def moving_face(offset: float) -> np.ndarray:
    """The face of a box the sensor sees (2 m x 1.5 m, normal along x, 0.1 m grid) at x = 10 +
    offset: a box driving away along x."""
    y, z = np.meshgrid(np.linspace(-1.0, 1.0, 21), np.linspace(-0.5, 1.0, 16))
    return np.stack([np.full(y.size, 10.0 + offset), y.ravel(), z.ravel()], axis=1)


WALL = np.stack(
    [np.linspace(-20.0, 40.0, 200), np.full(200, 15.0), np.zeros(200)], axis=1
)  # a static wall 15 m to the side, far from the box: outside its neighbourhood


def test_a_box_moving_at_a_known_speed_costs_twice_its_step_squared_when_frozen():
    """Speed 8 m/s: step k moves the box by d = 0.8 k m. Predicted moved right: 0. Frozen (the
    rigid world's box): each true point is d from its frozen twin and each frozen point d from
    the moved one, so 2 d^2, until d passes R = 2 m and nothing predicted is near: 2 R^2."""
    speed = 8.0
    frozen = np.concatenate([moving_face(0.0), WALL])
    for step in range(1, STEPS + 1):
        distance = speed * step * SCAN_PERIOD
        movers = moving_face(distance)
        truth = np.concatenate([movers, WALL])
        assert mover_chamfer(movers, truth, truth) == 0.0
        expected = 2 * distance**2 if distance < MOVER_RADIUS else 2 * MOVER_RADIUS**2
        assert mover_chamfer(movers, truth, frozen) == pytest.approx(expected, rel=1e-9)
    assert mover_chamfer(np.empty((0, 3)), WALL, frozen) is None  # no mover: undefined


def test_the_road_beside_a_mover_predicted_right_costs_nothing():
    """Predicted points near the movers are matched against the whole true cloud: road points
    under the box, predicted where they are, add nothing; a phantom point 1 m off the truth adds
    1 m^2 over the size of the neighbourhood."""
    movers = moving_face(0.0)
    road = np.stack(np.meshgrid(np.linspace(9.0, 11.0, 5), np.linspace(-2.0, 2.0, 9), [-1.0]))
    road = road.reshape(3, -1).T
    truth = np.concatenate([movers, road])
    assert mover_chamfer(movers, truth, truth) == 0.0
    phantom = np.array([[9.0, 0.0, 0.0]])  # 1 m in front of the face, the road 1 m below it
    near = len(truth) + 1  # every true point is within R of the face
    value = mover_chamfer(movers, truth, np.concatenate([truth, phantom]))
    assert value == pytest.approx(1.0 / near, rel=1e-9)


def box_image(box_range: float, rows: slice, columns: slice) -> np.ndarray:
    """A range image at KITTI's geometry: a wall at 30 m, the box's pixels at `box_range`."""
    image = np.full(KITTI_HDL64.shape, 30.0, dtype=np.float32)
    image[rows, columns] = box_range
    return image


def test_range_images_of_a_box_driving_away_score_its_distance():
    """A box driving straight away at 3.5 m/s seen as a patch of pixels at 10 m + d, d = 0.35 k:
    the frozen box errs by d on every mover pixel (within 0.5 m at step 1 only) and, its points on
    the same rays, costs 2 d^2; dropping half its pixels halves the share within 0.5 m."""
    rows, columns = slice(30, 40), slice(1000, 1040)
    distances = 3.5 * SCAN_PERIOD * np.arange(1, STEPS + 1)
    truth = np.stack([box_image(10.0 + d, rows, columns) for d in distances])
    movers = np.zeros(truth.shape, dtype=bool)
    movers[:, rows, columns] = True
    exact = mover_scores(truth, movers, truth, KITTI_HDL64)
    assert exact == {
        "mover_range_median": (0.0,) * STEPS,
        "mover_range_within": (1.0,) * STEPS,
        "mover_chamfer": (0.0,) * STEPS,
    }
    frozen = np.stack([box_image(10.0, rows, columns)] * STEPS)
    scores = mover_scores(truth, movers, frozen, KITTI_HDL64)
    assert scores["mover_range_median"] == pytest.approx(distances, rel=1e-5)
    assert scores["mover_range_within"] == tuple(float(d <= RANGE_TOLERANCE) for d in distances)
    assert scores["mover_chamfer"] == pytest.approx(2 * distances**2, rel=1e-4)
    dropped = frozen.copy()
    dropped[:, 30:35, columns] = -1.0  # the upper half of the box's pixels left empty
    halved = mover_scores(truth, movers, dropped, KITTI_HDL64)
    assert halved["mover_range_within"] == (0.5, 0.0, 0.0, 0.0, 0.0)
    assert halved["mover_range_median"] == pytest.approx(distances, rel=1e-5)
    nothing = mover_scores(truth, movers, np.full_like(truth, -1.0), KITTI_HDL64)
    assert nothing["mover_range_median"] == (None,) * STEPS
    assert nothing["mover_chamfer"] == (2 * MOVER_RADIUS**2,) * STEPS
    empty = mover_scores(truth, np.zeros_like(movers), frozen, KITTI_HDL64)
    assert empty == dict.fromkeys(MOVER_METRICS, (None,) * STEPS)


def test_a_mover_pixel_is_one_whose_winning_point_moves():
    """Raw labels' lower 16 bits decide (the upper are the instance); a parked car is no mover,
    and a moving person behind a parked car loses its pixel to it."""
    points = np.array([[10.0, 0, 0], [20.0, 0, 0], [0, 10.0, 0], [0, -10.0, 0]], dtype=np.float32)
    instance = np.uint32(7 << 16)
    labels = np.array([CAR, MOVING_PERSON, MOVING_CAR | instance, ROAD], dtype=np.uint32)
    projection = project(points)
    image = moving_pixels(pixel_labels(projection.index, labels))
    assert projection.index[image].tolist() == [2]
    assert 1 not in projection.index  # the person is hidden by the parked car
    assert np.count_nonzero(projection.index >= 0) == 3


def table_rows(text: str, section: str) -> list[str]:
    """The markdown table rows after the heading `section`."""
    after = text.split(section, 1)[1]
    rows = []
    for line in after.splitlines()[1:]:
        if line.startswith("## "):
            break
        if line.startswith("| "):
            rows.append(line)
    return rows


@pytest.fixture(scope="module")
def labelled(tiny_dense_model: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("movers") / "sim"
    return out, tool_stdout(main, LABELLED, "--out", str(out), "--model", str(tiny_dense_model))


def test_evaluate_prints_the_mover_metrics_of_every_method(labelled: tuple[Path, str]):
    out, stdout = labelled
    rows = table_rows(stdout, "## Moving objects")
    assert rows[0] == (
        "| Metric | Step | PCPNet | Repeat last | Constant velocity | Rigid world | Moving world |"
    )
    assert len(rows) == 1 + len(MOVER_METRICS) * (STEPS + 1)
    assert rows[1].startswith("| Mover range error, median (m) | 1 |")
    for row in rows[1:]:
        cells = [cell.strip().strip("*") for cell in row.split("|")[3:-1]]
        assert len(cells) == len(METHODS) and all(float(cell) >= 0 for cell in cells)
    assert "Windows whose true future scans have mover pixels: 1 of 1." in stdout
    assert (out / "metrics.md").read_text() in stdout
    assert (out / "window_0_movers.png").stat().st_size > 10_000


def test_the_mover_scores_are_those_of_the_true_future_scans_labels(
    labelled: tuple[Path, str], tiny_dense_model: Path
):
    """Recomputed from the drive's own scans: mover pixels of scans 5-9 at the model's geometry,
    repeat last's error on them from scan 4's image, in metrics.json and metrics.csv."""
    out, _ = labelled
    with open_source(LABELLED) as source:
        scans = list(source)
    projections = [project(scan.points, TINY.geometry) for scan in scans]
    movers = np.stack(
        [
            moving_pixels(pixel_labels(p.index, scan.labels))
            for p, scan in zip(projections, scans, strict=True)
        ]
    )[5:]
    truth = np.stack([p.range for p in projections[5:]])
    last = np.stack([projections[4].range] * STEPS)
    expected = mover_scores(truth, movers, last, TINY.geometry)
    document: dict[str, Any] = json.loads((out / "metrics.json").read_text())
    (window,) = document["windows"]
    assert window["mover_pixels"] == movers.sum(axis=(1, 2)).tolist()
    assert all(count > 0 for count in window["mover_pixels"])
    scores = window["methods"]["repeat_last"]
    assert {name: tuple(scores[name]) for name in MOVER_METRICS} == expected
    assert document["mover_radius"] == MOVER_RADIUS
    for method in METHODS:
        summary = document["summary"][method]
        assert all(summary[name]["windows"] == [1] * STEPS for name in MOVER_METRICS)
    with (out / "metrics.csv").open() as file:
        records = [r for r in csv.DictReader(file) if r["method"] == "repeat_last"]
    assert [float(r["mover_chamfer"]) for r in records] == list(expected["mover_chamfer"])


def test_a_kitti_folder_scores_movers_with_its_labels_and_none_without(
    tiny_dense_model: Path, tmp_path: Path
):
    """A simulated drive written as a KITTI folder: with labels/ it has the mover table; with
    labels/ removed, no mover column anywhere, one note saying why, and no error. Two methods
    (the network and a baseline) without ego-motion: the labels come from the source, the
    same for every method (all four are `labelled`'s)."""
    write_dataset(tmp_path / "drive", 1, 10, 302)
    sequence = tmp_path / "drive" / "sequences" / "00"
    options = ["--model", str(tiny_dense_model), "--methods", "model,repeat_last"]
    with_labels = tool_stdout(main, str(sequence), "--out", str(tmp_path / "a"), *options)
    assert "## Moving objects" in with_labels
    assert (tmp_path / "a" / "window_0_movers.png").is_file()
    shutil.rmtree(sequence / "labels")
    out = tmp_path / "b"
    stdout = tool_stdout(main, str(sequence), "--out", str(out), *options)
    assert "## Moving objects" not in stdout and "Mover" not in stdout
    assert stdout.count("Moving objects: not scored, the source has no labels") == 1
    document = json.loads((out / "metrics.json").read_text())
    assert document["mover_radius"] is None
    assert document["windows"][0]["mover_pixels"] is None
    assert document["methods"] == ["model", "repeat_last"]
    for method in document["methods"]:
        assert not set(MOVER_METRICS) & set(document["summary"][method])
        assert not set(MOVER_METRICS) & set(document["windows"][0]["methods"][method])
    with (out / "metrics.csv").open() as file:
        header = next(csv.reader(file))
    assert not set(MOVER_METRICS) & set(header)
    assert not (out / "window_0_movers.png").exists()
