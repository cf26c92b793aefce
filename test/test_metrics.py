"""Chamfer distance against the reference value on real scans; losses on hand-computed cases."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from pcpnet_ros.metrics import (
    MetricError,
    chamfer,
    chamfer_distance,
    chamfer_timings,
    mask_loss,
    range_loss,
    semantic_loss,
    semantic_similarity,
)
from pcpnet_ros.range_image import project, reproject
from pcpnet_ros.sources.kitti import read_velodyne

SAMPLE_SCANS = "data/kitti_sample/sequences/91/velodyne"


def _scan_points(shared_dir: Path, number: int) -> np.ndarray:
    """Projected real scan: one point per valid pixel, as the metrics' ground truth."""
    return project(read_velodyne(shared_dir / SAMPLE_SCANS / f"{number:06d}.bin")).points()


def _shell(shell_range: float, noise: float = 0.0) -> np.ndarray:
    """An untrained model's prediction: every pixel at one range (give or take `noise`, seeded:
    early training predicts nearly constant ranges), re-projected."""
    rng = np.random.default_rng(1)
    ranges = shell_range + rng.uniform(-noise, noise, (64, 2048))
    return reproject(ranges.astype(np.float32))


def _brute_mean_squared(queries: np.ndarray, reference: np.ndarray) -> float:
    queries, reference = queries.astype(np.float64), reference.astype(np.float64)
    nearest = [
        np.square(block[:, None, :] - reference[None, :, :]).sum(axis=-1).min(axis=1)
        for block in np.array_split(queries, max(1, len(queries) // 256))
    ]
    return float(np.concatenate(nearest).mean())


def test_chamfer_distance_matches_reference_on_real_scans(shared_dir: Path):
    official = np.load(shared_dir / "fixtures" / "projection_official.npz")
    reference = json.loads((shared_dir / "fixtures" / "chamfer_reference.json").read_text())
    first = official["xyz_0"][official["range_0"] > 0]
    last = official["xyz_9"][official["range_9"] > 0]
    assert (len(first), len(last)) == (reference["n_a"], reference["n_b"])
    result = chamfer(first, last)
    assert result.distance == pytest.approx(reference["chamfer_distance_m2"], rel=1e-5)
    assert result.predicted_to_target == pytest.approx(reference["mean_sq_a_to_b"], rel=1e-5)
    assert result.target_to_predicted == pytest.approx(reference["mean_sq_b_to_a"], rel=1e-5)


@pytest.mark.parametrize(
    ("shell_range", "noise"), [(5.0, 0.0), (20.0, 0.0), (50.0, 0.0), (34.376, 0.002), (20.0, 1.0)]
)
def test_hollow_shell_chamfer_equals_brute_force(shared_dir: Path, shell_range, noise):
    rng = np.random.default_rng(0)
    target = _scan_points(shared_dir, 5)
    shell = _shell(shell_range, noise)
    target = target[rng.choice(len(target), 4000, replace=False)]
    shell = shell[rng.choice(len(shell), 6000, replace=False)]
    result = chamfer(shell, target)
    assert result.predicted_to_target == pytest.approx(_brute_mean_squared(shell, target), 1e-12)
    assert result.target_to_predicted == pytest.approx(_brute_mean_squared(target, shell), 1e-12)


@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_full_hollow_shell_chamfer_equals_plain_kd_tree(shared_dir: Path, noise: float):
    target = _scan_points(shared_dir, 5).astype(np.float64)
    shell = _shell(20.0, noise).astype(np.float64)
    # scipy's tree without the band search: exact, but ~10x slower on this case
    tree = cKDTree(shell, balanced_tree=False, compact_nodes=False)
    expected = float(np.mean(np.square(tree.query(target, workers=-1)[0])))
    assert chamfer(shell, target).target_to_predicted == pytest.approx(expected, rel=1e-12)


def test_chamfer_timings_rows(shared_dir: Path):
    rows = chamfer_timings(_scan_points(shared_dir, 4), _scan_points(shared_dir, 5))
    assert len(rows) == 5  # two scans, three exact shells, one rough shell
    assert all(row.startswith("chamfer ") and row.endswith("m^2") for row in rows)


def test_chamfer_distance_by_hand():
    predicted = np.array([[0.0, 0, 0], [2, 0, 0]])
    target = np.array([[0.0, 1, 0]])
    # predicted -> target: (1 + 5) / 2 = 3; target -> predicted: 1
    assert chamfer_distance(predicted, target) == pytest.approx(4.0)
    assert chamfer_distance(target, target) == 0.0


def test_sampled_chamfer_is_seeded_and_close_to_exact():
    rng = np.random.default_rng(1)
    first, second = rng.uniform(-20, 20, (90000, 3)), rng.uniform(-20, 20, (80000, 3))
    sampled = chamfer_distance(first, second, samples=65536, seed=3)
    assert sampled == chamfer_distance(first, second, samples=65536, seed=3)
    assert sampled != chamfer_distance(first, second, samples=65536, seed=4)
    assert sampled == pytest.approx(chamfer_distance(first, second), rel=0.2)


def test_chamfer_rejects_bad_clouds():
    with pytest.raises(MetricError, match="empty"):
        chamfer_distance(np.zeros((0, 3)), np.zeros((4, 3)))
    with pytest.raises(MetricError, match=r"\(N, 3\)"):
        chamfer_distance(np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(MetricError, match="target holds non-finite"):
        chamfer_distance(np.zeros((4, 3)), np.full((4, 3), np.nan))
    with pytest.raises(MetricError, match="fewer than"):
        chamfer_distance(np.zeros((10, 3)), np.zeros((10, 3)), samples=65536)


def test_range_loss_counts_only_pixels_with_a_target_point():
    predicted = torch.tensor([[10.0, 20.0], [30.0, 40.0]])
    target = torch.tensor([[11.0, -1.0], [27.0, -1.0]])
    # |10 - 11| + |30 - 27| over all four pixels, empty target pixels contributing zero
    assert range_loss(predicted, target).item() == pytest.approx(1.0)
    predicted.requires_grad_(True)
    range_loss(predicted, target).backward()
    assert predicted.grad[0, 1] == 0


def test_mask_loss_is_binary_cross_entropy_on_validity():
    logits = torch.tensor([0.0, 2.0, -1.0])
    target = np.array([5.0, -1.0, -1.0])
    expected = (math.log(2) + math.log(1 + math.e**2) + math.log(1 + math.e**-1)) / 3
    assert mask_loss(logits, target).item() == pytest.approx(expected, rel=1e-6)


def test_semantic_loss_ignores_empty_target_pixels():
    predicted = torch.tensor([[[[0.2, 0.9]], [[0.8, 0.1]]]])  # [1, 2 classes, 1, 2]
    target = torch.tensor([[[[0.6, 0.0]], [[0.4, 1.0]]]])
    ranges = torch.tensor([[[5.0, -1.0]]])
    # only pixel 0 counts: (|0.2 - 0.6| + |0.8 - 0.4|) / 4 values
    assert semantic_loss(predicted, target, ranges).item() == pytest.approx(0.2)
    with pytest.raises(MetricError, match="does not match"):
        semantic_loss(predicted, target, torch.zeros(1, 2, 2))


def test_semantic_similarity_is_classes_over_cross_entropy():
    probabilities = torch.tensor([[[[0.5, 0.25]], [[0.5, 0.75]]]])
    labels = torch.tensor([[[0, 1]]])
    cross_entropy = (-math.log(0.5) - math.log(0.75)) / 2
    assert semantic_similarity(probabilities, labels) == pytest.approx(2 / cross_entropy)
    with pytest.raises(MetricError, match="need probabilities"):
        semantic_similarity(probabilities[0], labels)
