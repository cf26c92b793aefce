"""A PCPNet conditioned on ego-motion: its rigid-world prior, an untrained network that is the
prior, the refusals when ego-motion is missing, export parity and the training cache."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pcpnet_ros.baselines import repeat_last, rigid_world
from pcpnet_ros.evaluation.windows import EvaluationWindow, evaluation_windows
from pcpnet_ros.model.config import SMALL
from pcpnet_ros.model.errors import ConfigError, ModelError
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.model.runtime import ModelRuntime, read_metadata
from pcpnet_ros.odometry import StreamOdometry
from pcpnet_ros.predictor import Predictor
from pcpnet_ros.prior import PriorError, render_ahead, rigid_prior
from pcpnet_ros.range_image import KITTI_HDL64
from pcpnet_ros.training import TrainingConfig
from pcpnet_ros.training.errors import TrainingError
from pcpnet_ros.training.pcpnet.data import WindowSet, cached_source, network_input
from pcpnet_ros.window import Window

PAST = FUTURE = 5


def test_the_prior_is_the_rigid_world_of_the_window_pixels(real_window: EvaluationWindow) -> None:
    past = real_window.past
    assert past.poses is not None and past.xyz is not None
    prior = rigid_prior(past, FUTURE, KITTI_HDL64)
    points = [xyz[image > 0] for xyz, image in zip(past.xyz[-2:], past.ranges[-2:], strict=True)]
    baseline = rigid_world(points, past.poses[-2:], FUTURE, scans=2, newest_range=past.ranges[-1])
    assert prior.shape == (FUTURE, *KITTI_HDL64.shape)
    # the same pixels but those whose angle rounds across a pixel edge in float32
    assert np.mean(np.isclose(prior, baseline, atol=1e-3)) > 0.999
    assert not np.allclose(prior[0], past.ranges[-1], atol=0.05)  # the car moved
    with pytest.raises(PriorError, match="needs the poses"):
        rigid_prior(dataclasses.replace(past, poses=None), FUTURE, KITTI_HDL64)


def _reference_prior(window: Window) -> np.ndarray:
    """The prior as first written, straightforwardly: one torch scatter-min over both scans'
    moved pixel points, the neighbours' minimum over a padded copy, the holes filled by mask."""
    assert window.poses is not None and window.xyz is not None
    height, width = KITTI_HDL64.shape
    newest = window.poses[-1]
    inverse = np.linalg.inv(np.linalg.solve(window.poses[-2], newest))
    motions = [inverse]
    while len(motions) < FUTURE:
        motions.append(inverse @ motions[-1])
    moved = []
    scans = zip(window.ranges[-2:], window.xyz[-2:], window.poses[-2:], strict=True)
    for image, points, pose in scans:
        matrix = torch.from_numpy(
            (np.stack(motions) @ np.linalg.solve(newest, pose)).astype(np.float32)
        )
        cloud = torch.from_numpy(np.ascontiguousarray(points[image > 0], dtype=np.float32))
        moved.append(torch.matmul(matrix[:, :3, :3], cloud.T) + matrix[:, :3, 3:])
    x, y, z = torch.cat(moved, dim=2).unbind(1)
    depth = (x * x + y * y + z * z).sqrt_()
    column = torch.atan2(y, x).mul_(-0.5 / np.pi).add_(0.5).mul_(width)
    row = torch.where(depth > 0, z / depth, 0.0).clamp_(-1.0, 1.0).asin_()
    row.add_(abs(KITTI_HDL64.fov_down)).mul_(-height / KITTI_HDL64.fov).add_(height)
    pixel = row.clamp_(0, height - 1).to(torch.int64).mul_(width)
    pixel += column.clamp_(0, width - 1).to(torch.int64)
    pixel += (torch.arange(FUTURE) * (height * width))[:, None]
    nearest = torch.full((FUTURE * height * width,), np.inf)
    nearest.scatter_reduce_(0, pixel.reshape(-1), depth.reshape(-1), reduce="amin")
    images = nearest.masked_fill_(torch.isinf(nearest), -1.0).reshape(FUTURE, height, width)
    images = images.numpy()
    far = np.where(images > 0, images, np.inf)
    far = np.pad(far, ((0, 0), (1, 1), (0, 0)), constant_values=np.inf)  # rows do not wrap
    far = np.pad(far, ((0, 0), (0, 0), (3, 3)), "wrap")  # columns do
    around = np.min(
        [far[:, r : r + height, c : c + width] for r in range(3) for c in range(7)], axis=0
    )
    newest_range = np.broadcast_to(window.ranges[-1], images.shape)
    holes = (images < 0) & (newest_range > 0)
    images[holes] = np.where(np.isfinite(around), around, newest_range)[holes]
    return images


def test_the_prior_equals_its_straightforward_computation(real_window: EvaluationWindow) -> None:
    """The optimised prior is bit for bit the reference's (training caches and trained models
    hold it): the same pixel of every moved point, the same nearest range, the same fill."""
    prior = rigid_prior(real_window.past, FUTURE, KITTI_HDL64)
    reference = _reference_prior(real_window.past)
    assert (prior > 0).mean() > 0.5
    np.testing.assert_array_equal(prior > 0, reference > 0)
    np.testing.assert_array_equal(prior.view(np.uint32), reference.view(np.uint32))


def test_the_prior_on_two_threads_is_the_prior_on_one(real_window: EvaluationWindow) -> None:
    """The node renders its two scans on two threads, each into a buffer of its own: the same
    bits as one thread (and as three, with a cloud left over)."""
    past = real_window.past
    one = rigid_prior(past, FUTURE, KITTI_HDL64)
    for threads in (2, 3):
        threaded = rigid_prior(past, FUTURE, KITTI_HDL64, threads=threads)
        np.testing.assert_array_equal(threaded.view(np.uint32), one.view(np.uint32))
    three = rigid_prior(past, FUTURE, KITTI_HDL64, scans=3)
    np.testing.assert_array_equal(rigid_prior(past, FUTURE, KITTI_HDL64, scans=3, threads=2), three)
    assert not np.array_equal(three, one)  # the third scan is rendered, not dropped
    with pytest.raises(ValueError, match="threads must be >= 1"):
        rigid_prior(past, FUTURE, KITTI_HDL64, threads=0)


def test_a_scan_rendered_ahead_gives_the_prior_rendered_at_once(
    real_window: EvaluationWindow,
) -> None:
    """The window's older prior scan rendered before the newest arrived, the newest at a guess
    (render_ahead, as the node does while its network runs): the window at that guess gets the
    same prior bit for bit, taking the rendered share (a changed buffer shows), and a window at
    another pose or other points renders the scan itself."""
    past = real_window.past
    assert past.poses is not None and past.xyz is not None
    guess = past.poses[-2] @ np.linalg.solve(past.poses[-3], past.poses[-2])
    guessed = dataclasses.replace(past, poses=np.concatenate([past.poses[:-1], guess[None]]))
    ahead = render_ahead(past.ranges[-2], past.xyz[-2], past.poses[-2], guess, FUTURE, KITTI_HDL64)
    at_once = rigid_prior(guessed, FUTURE, KITTI_HDL64)
    taken = rigid_prior(guessed, FUTURE, KITTI_HDL64, ahead=ahead)
    np.testing.assert_array_equal(taken.view(np.uint32), at_once.view(np.uint32))
    emptied = dataclasses.replace(ahead, nearest=torch.full_like(ahead.nearest, math.inf))
    assert (rigid_prior(guessed, FUTURE, KITTI_HDL64, ahead=emptied) > 0).sum() < (
        at_once > 0
    ).sum()
    registered = rigid_prior(past, FUTURE, KITTI_HDL64)
    np.testing.assert_array_equal(rigid_prior(past, FUTURE, KITTI_HDL64, ahead=emptied), registered)
    copied = dataclasses.replace(emptied, xyz=past.xyz[-2].copy())  # not the window's points
    np.testing.assert_array_equal(rigid_prior(guessed, FUTURE, KITTI_HDL64, ahead=copied), at_once)


def test_an_untrained_conditioned_network_predicts_its_prior(
    conditioned_model: Path, placeholder_model: Path, real_window: EvaluationWindow
) -> None:
    runtime = ModelRuntime(conditioned_model)
    metadata = runtime.metadata
    assert metadata.ego_motion and metadata.prior == "rigid_world"
    assert metadata.input_channels == 2
    assert not read_metadata(placeholder_model).ego_motion
    predictor = Predictor(runtime, metadata.geometry, metadata.mask_threshold, prior_steps=FUTURE)
    prediction = predictor.predict_window(real_window.past)
    prior = predictor.prior(real_window.past)
    assert prior is not None
    assert np.array_equal(prediction.mask, prior > 0)
    kept = prediction.mask
    assert np.median(np.abs(prediction.range[kept] - prior[kept])) < 0.05
    assert prediction.prior_seconds > 0
    # the node's two stages: the inputs rendered first (its intake thread), the network after
    inputs = predictor.inputs(real_window.past)
    assert inputs.prior is not None and inputs.motion is None and not inputs.standing
    np.testing.assert_array_equal(inputs.prior, prior)
    staged = predictor.predict_window(inputs)
    np.testing.assert_array_equal(staged.range, prediction.range)


class _Unused:
    """A RangeModel that must not be called."""

    def predict(self, *_: object) -> tuple[np.ndarray, np.ndarray]:
        raise AssertionError("the network ran on a standing sensor's window")


def test_a_standing_sensor_s_window_is_its_newest_scan_without_the_network(
    conditioned_model: Path, real_window: EvaluationWindow
) -> None:
    moving = real_window.past
    standing = dataclasses.replace(moving, poses=np.repeat(np.eye(4)[None], PAST, axis=0))
    creeping = standing.poses.copy()
    creeping[-1, 0, 3] = 0.09  # 9 cm in the last step: below STANDING_STEP
    creeping_window = dataclasses.replace(moving, poses=creeping)
    predictor = Predictor(_Unused(), KITTI_HDL64, 0.5, prior_steps=FUTURE)
    assert predictor.standing(standing) and predictor.standing(creeping_window)
    assert not predictor.standing(moving)
    inputs = predictor.inputs(creeping_window)
    assert inputs.standing and inputs.prior is None  # nothing rendered for it
    prediction = predictor.predict_window(creeping_window)
    assert prediction.standing and prediction.model_seconds == 0.0
    newest = repeat_last(moving.ranges, FUTURE)
    np.testing.assert_array_equal(prediction.range, newest)
    np.testing.assert_array_equal(prediction.mask, newest > 0)
    # standing_step 0: the network on every window (untrained: its prior, two scans unmoved)
    runtime = ModelRuntime(conditioned_model)
    network = Predictor(runtime, KITTI_HDL64, 0.5, prior_steps=FUTURE, standing_step=0.0)
    assert not network.standing(standing)
    ran = network.predict_window(standing)
    assert not ran.standing and ran.model_seconds > 0
    assert not np.array_equal(ran.range, prediction.range)
    # a paper model (no prior) has no standing rule: it needs no poses
    assert not Predictor(_Unused(), KITTI_HDL64, 0.5).standing(moving)
    with pytest.raises(ValueError, match="standing_step must be >= 0"):
        Predictor(runtime, KITTI_HDL64, 0.5, prior_steps=FUTURE, standing_step=-0.1)


def test_ego_motion_missing_or_unexpected_is_refused(
    conditioned_model: Path, placeholder_model: Path, real_window: EvaluationWindow
) -> None:
    conditioned, paper = ModelRuntime(conditioned_model), ModelRuntime(placeholder_model)
    past = real_window.past.ranges
    with pytest.raises(ModelError, match="needs its images"):
        conditioned.predict(past)
    with pytest.raises(ModelError, match="has no prior"):
        paper.predict(past, past)
    with pytest.raises(ModelError, match="prior images must be"):
        conditioned.predict(past, past[:2])
    without: Window = dataclasses.replace(real_window.past, poses=None)
    predictor = Predictor(conditioned, KITTI_HDL64, 0.5, prior_steps=FUTURE)
    with pytest.raises(PriorError, match="ego-motion"):
        predictor.predict_window(without)
    with pytest.raises(ConfigError, match="residual must be off"):
        dataclasses.replace(SMALL, prior="rigid_world", residual=True)
    with pytest.raises(ConfigError, match="prior must be one of"):
        dataclasses.replace(SMALL, prior="wishful")


def test_the_network_takes_the_prior_as_a_second_channel() -> None:
    torch.manual_seed(0)
    model = PCPNet(dataclasses.replace(SMALL, prior="rigid_world")).eval()
    assert model.input_layer.conv.weight.shape[1] == 2
    windows = torch.full((1, PAST + 2 * FUTURE, *KITTI_HDL64.shape), 20.0)
    windows[:, PAST + FUTURE :] = 30.0  # the prior
    inputs = network_input(windows, PAST, FUTURE)
    assert inputs.shape == (1, 2, PAST, *KITTI_HDL64.shape)
    with torch.no_grad():
        ranges, logits = model(inputs)
    assert torch.allclose(ranges, torch.full_like(ranges, 30.0), atol=0.5)
    assert bool((logits > 0).all())
    with pytest.raises(ValueError, match=r"\[B, 2, P, H, W\]"):
        model(windows[:, None, :PAST])


def test_the_training_cache_holds_each_window_s_prior(tmp_path: Path) -> None:
    spec = "sim:seed=7,scans=11"
    cached = cached_source(spec, KITTI_HDL64, PAST, FUTURE, tmp_path, "rigid_world")
    assert cached.priors is not None and len(cached.priors) == len(cached.windows) == 2
    from pcpnet_ros.sources import open_source

    with open_source(spec) as source:
        windows = list(evaluation_windows(source, PAST, FUTURE, KITTI_HDL64))
    for number, window in enumerate(windows):
        images = cached.window(number)
        assert images.shape == (PAST + 2 * FUTURE, *KITTI_HDL64.shape)
        assert np.array_equal(
            images[PAST + FUTURE :], rigid_prior(window.past, FUTURE, KITTI_HDL64)
        )
    plain = cached_source(spec, KITTI_HDL64, PAST, FUTURE, tmp_path)
    assert plain.priors is None and plain.folder != cached.folder
    # --min-step: only the windows whose last step moved that far (the rest never reach the
    # network in the pipeline); this drive moves about 1 m a scan
    assert cached.motions is not None
    slowest = float(np.min(cached.motions))
    assert slowest > 0.5
    both = WindowSet([cached, cached])
    assert len(both) == 4 and len(WindowSet([cached], min_step=slowest)) >= 1
    faster = WindowSet([cached, cached], min_step=float(np.max(cached.motions)))
    kept = int(np.argmax(cached.motions))
    assert len(faster) == 2 and faster.locate(1) == (cached, kept)
    assert np.array_equal(faster[1], cached.window(kept))
    assert len(WindowSet([cached], min_step=float(np.max(cached.motions)) + 0.01)) == 0
    with pytest.raises(TrainingError, match="--min-step needs a prior"):
        WindowSet([plain], min_step=0.1)
    with pytest.raises(TrainingError, match="--min-step"):
        TrainingConfig(train=(spec,), out=tmp_path, model=SMALL, min_step=0.1)


def test_the_training_cache_renders_priors_from_kiss_icp_as_the_node_would(tmp_path: Path):
    """prior_poses kiss_icp: the poses of one KISS-ICP over the drive, not the simulator's
    truth; the images are those of the windows such an odometry gives, near the truth's."""
    spec = "sim:seed=7,scans=11"
    truth = cached_source(spec, KITTI_HDL64, PAST, FUTURE, tmp_path, "rigid_world")
    odometry = cached_source(spec, KITTI_HDL64, PAST, FUTURE, tmp_path, "rigid_world", "kiss_icp")
    assert odometry.folder != truth.folder
    assert odometry.priors is not None and truth.priors is not None
    from pcpnet_ros.sources import open_source

    with open_source(spec) as source:
        scans = [dataclasses.replace(scan, pose=None) for scan in source]
    windows = list(evaluation_windows(scans, PAST, FUTURE, KITTI_HDL64, odometry=StreamOdometry()))
    assert [tuple(row) for row in odometry.windows] == [w.indices for w in windows]
    for number, window in enumerate(windows):
        assert window.odometry
        expected = rigid_prior(window.past, FUTURE, KITTI_HDL64)
        assert np.array_equal(odometry.priors[number], expected)
        assert not np.array_equal(odometry.priors[number], truth.priors[number])
        both = (expected > 0) & (truth.priors[number] > 0)
        assert np.median(np.abs(expected - truth.priors[number])[both]) < 0.2  # metres
