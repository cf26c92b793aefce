"""Movers found without labels (`tracking.find_movers`) and the moving-world prior built on them:
a hand-made street whose box drives at a known speed past a parked one while the sensor drives
too, checked for the box's step, for nothing found where nothing moves, and for the box moved
on in the prior; then simulated drives checked against their labels: what is found moves, and
a street of parked cars gives nothing; and a conditioned checkpoint exported around the
moving world."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pcpnet_ros.cli import export_model as export_cli
from pcpnet_ros.cli import train as train_cli
from pcpnet_ros.labels import moving_pixels, pixel_labels
from pcpnet_ros.model.checkpoint import read_checkpoint
from pcpnet_ros.model.runtime import ModelRuntime, read_metadata
from pcpnet_ros.predictor import model_predictor
from pcpnet_ros.prior import mover_pixels, moving_prior, prior_images, render_ahead, rigid_prior
from pcpnet_ros.range_image import KITTI_HDL64, project, reproject
from pcpnet_ros.sources import open_source
from pcpnet_ros.tracking import find_movers
from pcpnet_ros.window import Window

from model_presets import TINY_TRAINING_SPEC

PERIOD_S = 0.1
PAST = 5
FUTURE = 5
EGO_SPEED = 5.0
"""The sensor drives along +x at 5 m/s (0.5 m a scan)."""


def box(centre: tuple[float, float], size: tuple[float, float, float]) -> np.ndarray:
    """The surface of a box standing on the road (z = -1.73), sampled every 5 cm."""
    length, width, height = size
    faces = []
    for axis, extent in ((0, length), (1, width)):
        for sign in (-1.0, 1.0):
            u, v = np.meshgrid(
                np.arange(-0.5, 0.5, 0.05 / (width if axis == 0 else length)),
                np.arange(0.0, height, 0.05),
            )
            face = np.zeros((u.size, 3))
            face[:, axis] = sign * extent / 2
            face[:, 1 - axis] = u.ravel() * (width if axis == 0 else length)
            face[:, 2] = v.ravel()
            faces.append(face)
    top_u, top_v = np.meshgrid(np.arange(-0.5, 0.5, 0.02), np.arange(-0.5, 0.5, 0.05))
    top = np.stack([top_u.ravel() * length, top_v.ravel() * width, np.full(top_u.size, height)], 1)
    surface = np.concatenate([*faces, top])
    return surface + np.array([centre[0], centre[1], -1.73])


ROAD = np.stack(
    [*(axis.ravel() for axis in np.meshgrid(np.arange(-30, 60, 0.1), np.arange(-12, 12, 0.1))),
     np.full(900 * 240, -1.73)],
    axis=1,
)  # fmt: skip
WALL = np.stack(
    [*(axis.ravel() for axis in np.meshgrid(np.arange(-30, 60, 0.05), [12.0])), np.zeros(1800)],
    axis=1,
)[:, [0, 1, 2]]
WALL = np.concatenate([WALL + np.array([0.0, 0.0, z]) for z in np.arange(-1.73, 3.0, 0.1)])
PARKED = box((14.0, -4.0), (4.2, 1.8, 1.5))


def street_window(mover_speed: float | None, steps: int = PAST) -> tuple[Window, list[np.ndarray]]:
    """The window of `steps` scans of the street (a car at 4 m beside the sensor's lane driving
    along +x at mover_speed m/s from x = 8 m, or none), and the points of each scan's moving car
    in the newest sensor frame."""
    ranges, xyz, poses, cars = [], [], [], []
    for scan in range(steps):
        sensor = np.array([EGO_SPEED * PERIOD_S * scan, 0.0, 0.0])
        world = [ROAD, WALL, PARKED]
        car = None
        if mover_speed is not None:
            car = box((8.0 + mover_speed * PERIOD_S * scan, 4.0), (4.5, 1.8, 1.5))
            world.append(car)
        projection = project((np.concatenate(world) - sensor).astype(np.float32), KITTI_HDL64)
        ranges.append(projection.range)
        xyz.append(projection.xyz)
        pose = np.eye(4)
        pose[:3, 3] = sensor
        poses.append(pose)
        cars.append(car)
    newest = poses[-1][:3, 3]
    window = Window(
        np.stack(ranges), steps * 100_000_000, "velodyne", 100_000_000, 1,
        poses=np.stack(poses), xyz=tuple(xyz),
    )  # fmt: skip
    return window, [car - newest if car is not None else np.empty((0, 3)) for car in cars]


def test_a_car_driving_beside_the_sensor_is_found_with_its_step():
    """At 12 m/s the car moves 1.2 m a scan; the parked car and the wall stand."""
    window, _ = street_window(12.0)
    movers = find_movers(window, KITTI_HDL64)
    assert len(movers) == 1
    (mover,) = movers
    assert mover.step == pytest.approx([1.2, 0.0, 0.0], abs=0.08)
    # its newest pixels are the car's (with the road in its cells): 4 m to the side, never the
    # parked car at y = -4; and (nearly) all of the car is in them, its wheels too
    points = window.xyz[-1][mover.newest]
    assert np.all((points[:, 1] > 2.5) & (points[:, 1] < 5.5))
    xyz, hit = window.xyz[-1], window.ranges[-1] > 0
    car = hit & (xyz[..., 1] > 3.05) & (xyz[..., 1] < 4.95) & (xyz[..., 2] > -1.70)
    assert car.sum() > 1000 and mover.newest[car].mean() > 0.9
    assert mover.previous.sum() > 1000


@pytest.mark.parametrize("speed", [None, 0.0])
def test_nothing_is_found_where_nothing_moves(speed: float | None):
    """The sensor moves, the world does not (a car standing beside the lane included)."""
    window, _ = street_window(speed)
    assert find_movers(window, KITTI_HDL64) == []


@pytest.mark.parametrize("empty_scans", [1, 2, PAST])
def test_a_window_of_empty_scans_has_no_movers_and_the_rigid_prior(empty_scans: int):
    """A blind or blocked sensor (its newest scans without a point): no mover, no error."""
    window, _ = street_window(12.0)
    ranges = window.ranges.copy()
    ranges[-empty_scans:] = 0.0
    blind = replace(window, ranges=ranges)
    assert find_movers(blind, KITTI_HDL64) == []
    assert np.array_equal(
        prior_images("moving_world", blind, FUTURE, KITTI_HDL64),
        rigid_prior(blind, FUTURE, KITTI_HDL64),
    )


@pytest.mark.parametrize("threads", [None, "3"])
def test_the_trackers_kd_tree_leaves_the_openmp_setting_as_it_found_it(threads: str | None):
    # pykdtree's OpenMP runtime starts on one thread; the process's setting, and torch's threads
    # asked for after the import, stay what they are without it
    environment = {key: value for key, value in os.environ.items() if key != "OMP_NUM_THREADS"}
    if threads is not None:
        environment["OMP_NUM_THREADS"] = threads

    def printed(script: str) -> list[str]:
        command = [sys.executable, "-c", script]
        run = subprocess.run(command, env=environment, capture_output=True, text=True, check=True)
        return run.stdout.split()

    probe = "print(os.environ.get('OMP_NUM_THREADS'), torch.get_num_threads())"
    with_tracker = printed("import os, pcpnet_ros.tracking, torch; " + probe)
    assert with_tracker == printed("import os, torch; " + probe)
    assert with_tracker[0] == str(threads)


def test_a_window_without_poses_has_no_movers():
    window, _ = street_window(12.0)
    assert find_movers(Window(window.ranges, 1, "v", 100_000_000, 1), KITTI_HDL64) == []


def test_the_moving_prior_moves_the_car_on_and_drops_its_old_copies():
    """Step k of the prior holds the car 1.2 k m further along, seen from the sensor 0.5 k m
    further: its rear face at rear + 0.7 k in the sensor frame of step k, nothing of it behind.
    The rigid world freezes both of its copies (the newest scan's and the one before, 1.2 m
    further back), so its rear is at rear - 1.2 - 0.5 k."""
    window, cars = street_window(12.0)
    movers = find_movers(window, KITTI_HDL64)
    moving = moving_prior(window, FUTURE, KITTI_HDL64, movers)
    rigid = rigid_prior(window, FUTURE, KITTI_HDL64)
    rear = cars[-1][:, 0].min()
    for step in (1, 3, 5):
        moved_rear = rear + (12.0 - EGO_SPEED) * PERIOD_S * step
        frozen_rear = rear - 12.0 * PERIOD_S - EGO_SPEED * PERIOD_S * step
        for images, wanted in ((moving[step - 1], moved_rear), (rigid[step - 1], frozen_rear)):
            points = reproject(images, KITTI_HDL64)
            beside = points[(points[:, 1] > 3.0) & (points[:, 1] < 5.0) & (points[:, 2] > -1.3)]
            assert beside[:, 0].min() == pytest.approx(wanted, abs=0.3)


def test_without_movers_the_moving_prior_is_the_rigid_prior():
    window, _ = street_window(None)
    assert np.array_equal(
        prior_images("moving_world", window, FUTURE, KITTI_HDL64),
        rigid_prior(window, FUTURE, KITTI_HDL64),
    )


def test_the_older_scan_rendered_ahead_without_its_movers_gives_the_prior_rendered_at_once():
    """The node renders the older scan ahead without the movers the window before found in it
    (here the same pixels as the mover's older copy): the moving prior taking it equals the one
    rendered at once; the rigid prior, which needs every point, renders those pixels beside it."""
    window, _ = street_window(12.0)
    assert window.poses is not None and window.xyz is not None
    movers = find_movers(window, KITTI_HDL64)
    ahead = render_ahead(
        window.ranges[-2], window.xyz[-2], window.poses[-2], window.poses[-1], FUTURE,
        KITTI_HDL64, left_out=mover_pixels(movers, KITTI_HDL64, scans_back=1),
    )  # fmt: skip
    assert ahead.lacking(window.ranges[-2]) is not None
    assert np.array_equal(
        moving_prior(window, FUTURE, KITTI_HDL64, movers, ahead=ahead),
        moving_prior(window, FUTURE, KITTI_HDL64, movers),
    )
    assert np.array_equal(
        rigid_prior(window, FUTURE, KITTI_HDL64, ahead=ahead),
        rigid_prior(window, FUTURE, KITTI_HDL64),
    )


def test_pixels_left_out_ahead_that_are_no_movers_now_are_rendered_beside_the_buffer():
    """The window before found more movers in the older scan than this window does (here the
    far half of the scan besides the car's older copy; or none at all, the tracker shed): the
    buffer rendered ahead and those pixels rendered beside it give the prior rendered at once,
    bit for bit."""
    window, _ = street_window(12.0)
    assert window.poses is not None and window.xyz is not None
    movers = find_movers(window, KITTI_HDL64)
    left_out = mover_pixels(movers, KITTI_HDL64, scans_back=1) | (window.ranges[-2] > 20.0)
    ahead = render_ahead(
        window.ranges[-2], window.xyz[-2], window.poses[-2], window.poses[-1], FUTURE,
        KITTI_HDL64, left_out=left_out,
    )  # fmt: skip
    assert (window.ranges[-2] > 20.0).sum() > 1000
    assert np.array_equal(
        moving_prior(window, FUTURE, KITTI_HDL64, movers, ahead=ahead),
        moving_prior(window, FUTURE, KITTI_HDL64, movers),
    )
    assert np.array_equal(
        moving_prior(window, FUTURE, KITTI_HDL64, [], ahead=ahead),
        rigid_prior(window, FUTURE, KITTI_HDL64),
    )


def test_the_predictor_renders_ahead_without_the_movers_its_last_prior_found(tmp_path: Path):
    """Predictor.prior (moving world) remembers the movers of its window's newest scan, and
    render_ahead of that scan leaves them out; of another scan it renders nothing."""
    out = tmp_path / "moving.pt"
    assert export_cli.main([str(GROUPED16), "--prior", "moving_world", "--out", str(out)]) == 0
    predictor = model_predictor(ModelRuntime(out))
    window, _ = street_window(12.0)
    assert window.poses is not None and window.xyz is not None
    guess = window.poses[-1] @ np.linalg.solve(window.poses[-2], window.poses[-1])
    newest = (window.ranges[-1], window.xyz[-1], window.poses[-1], guess)
    assert predictor.render_ahead(*newest) is None  # no prior rendered yet
    predictor.prior(window)
    ahead = predictor.render_ahead(*newest)
    movers = find_movers(window, KITTI_HDL64)
    assert ahead is not None and ahead.left_out is not None
    assert np.array_equal(ahead.left_out, mover_pixels(movers, KITTI_HDL64))
    assert ahead.left_out.sum() > 1000
    other = window.xyz[-2]
    assert predictor.render_ahead(window.ranges[-2], other, window.poses[-2], guess) is None


def labelled_window(spec: str, first: int) -> tuple[Window, np.ndarray]:
    """The window of scans first .. first + P - 1 of a labelled simulated drive with its true
    poses, and the moving pixels of its newest scan (labels)."""
    with open_source(spec) as source:
        scans = [source.scan(first + number) for number in range(PAST)]
    projections = [project(scan.points, KITTI_HDL64) for scan in scans]
    window = Window(
        np.stack([projection.range for projection in projections]), 1, "v", 100_000_000, 1,
        poses=np.stack([scan.pose for scan in scans]),
        xyz=tuple(projection.xyz for projection in projections),
    )  # fmt: skip
    labels = scans[-1].labels
    assert labels is not None
    return window, moving_pixels(pixel_labels(projections[-1].index, labels))


def test_on_a_simulated_drive_what_is_found_moves():
    """A car passing beside the ego (seed 302, its labels): found, and nearly all of what is
    found is labelled moving."""
    window, moving = labelled_window("sim:seed=302,scans=30,vary=1", 0)
    movers = find_movers(window, KITTI_HDL64)
    assert movers
    found = np.logical_or.reduce([mover.newest for mover in movers])
    assert found.sum() > 1000
    assert moving[found].mean() > 0.95
    assert moving[found].sum() > 0.5 * moving.sum()


def test_a_street_of_parked_cars_gives_no_mover():
    """The lined street (seed 303): the parked cars slide past the driving sensor and stand."""
    window, moving = labelled_window("sim:seed=303,scans=30,scene=lined", 0)
    found = [mover.newest for mover in find_movers(window, KITTI_HDL64)]
    assert sum(int((mask & ~moving).sum()) for mask in found) == 0


GROUPED16 = Path(__file__).resolve().parents[1] / (
    "training_runs/grouped16/pcpnet_grouped16_step300_weights.ckpt"
)


def test_a_conditioned_checkpoint_exported_around_the_moving_world_predicts_around_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    """export_model --prior moving_world on the shipped default's weights: the model file names
    the prior, and its predictor renders the moving prior (not the rigid one) for the network."""
    out = tmp_path / "moving.pt"
    assert export_cli.main([str(GROUPED16), "--prior", "moving_world", "--out", str(out)]) == 0
    assert "trained around rigid_world, runs around moving_world" in capsys.readouterr().out
    assert read_metadata(out).prior == "moving_world"
    predictor = model_predictor(ModelRuntime(out))
    window, _ = street_window(12.0)
    prior = predictor.prior(window)
    expected = moving_prior(window, FUTURE, KITTI_HDL64, find_movers(window, KITTI_HDL64))
    assert prior is not None and np.array_equal(prior, expected)
    assert not np.array_equal(prior, rigid_prior(window, FUTURE, KITTI_HDL64))


def test_an_unconditioned_checkpoint_cannot_change_its_prior(
    shared_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    checkpoint = shared_dir / "fixtures/pcpnet_official_small.ckpt"
    out = tmp_path / "x.pt"
    assert export_cli.main([str(checkpoint), "--prior", "moving_world", "--out", str(out)]) == 2
    assert "needs a network conditioned on ego-motion" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.usefixtures("one_torch_thread")
def test_train_init_with_prior_goes_on_around_the_moving_world(
    tiny_conditioned_checkpoint: tuple[Path, Path],
    shared_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """train --init CONDITIONED --prior moving_world: the same network and weights, fine-tuned
    around the moving world (its cache entry rendered with the movers moved on); an
    unconditioned start is refused."""
    start, cache = tiny_conditioned_checkpoint
    common = ["--train", TINY_TRAINING_SPEC, "--max-steps", "1", "--cache", str(cache),
              "--threads", "1", "--no-export", "--prior", "moving_world"]  # fmt: skip
    entries = set(cache.iterdir())
    assert train_cli.main([*common, "--init", str(start), "--out", str(tmp_path / "m")]) == 0
    moving = read_checkpoint(tmp_path / "m" / "last.ckpt")
    assert moving.config == replace(read_checkpoint(start).config, prior="moving_world")
    assert set(cache.iterdir()) > entries  # the drive's windows cached with the moving prior
    paper = shared_dir / "fixtures/pcpnet_official_small.ckpt"
    assert train_cli.main([*common, "--init", str(paper), "--out", str(tmp_path / "p")]) == 2
    assert "is not conditioned on ego-motion" in capsys.readouterr().err
