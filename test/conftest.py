"""Shared test fixtures: the third-party data of ../shared, required in CI, optional elsewhere."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from pcpnet_ros.evaluation.windows import EvaluationWindow, evaluation_windows
from pcpnet_ros.odometry import kiss_icp_poses
from pcpnet_ros.range_image import KITTI_HDL64
from pcpnet_ros.ros.transport import use_large_data_profile
from pcpnet_ros.sources.kitti import KittiSequence

from ros2_cli import unavailable
from tool_output import tool_stdout

# DDS traffic of the tests stays on this machine and in a domain of its own, so parallel test
# runs (and other ROS 2 users of the machine) do not see each other's topics; each pytest-xdist
# worker (gw0, gw1, ..., which inherit the controller's environment) takes the next domain.
_domain = int(os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100)))
_worker = os.environ.get("PYTEST_XDIST_WORKER")
if _worker is not None:
    os.environ["ROS_DOMAIN_ID"] = str(1 + (_domain + int(_worker.removeprefix("gw"))) % 100)
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
# Clouds the tests publish to a node in another process travel as a driver's should: through the
# shipped Fast DDS profile (the publishing side decides whether 2 MB samples arrive).
use_large_data_profile()

SHARED_DIR = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """../shared beside the checkout; a test needing it fails in CI and is skipped elsewhere."""
    if not SHARED_DIR.is_dir():
        unavailable(f"{SHARED_DIR} (real KITTI scans, reference fixtures, models) is not present")
    return SHARED_DIR


@pytest.fixture(scope="session")
def kitti_sample_dir(shared_dir: Path) -> Path:
    """The real KITTI sample's sequence folder (../shared/data/kitti_sample/sequences/91): ten
    scans at 10 Hz, without labels or poses."""
    return shared_dir / "data" / "kitti_sample" / "sequences" / "91"


@pytest.fixture(scope="session")
def kitti_sample_sequence(kitti_sample_dir: Path) -> KittiSequence:
    """The real KITTI sample as a source (KittiSequence keeps no state between reads)."""
    return KittiSequence(kitti_sample_dir)


@pytest.fixture(scope="session")
def kitti_sample_points(kitti_sample_sequence: KittiSequence) -> list[np.ndarray]:
    """The sample's ten scans as read, x, y, z and intensity, float32 [N, 4] (shared by every
    test of the session: copy before changing one)."""
    return [scan.points for scan in kitti_sample_sequence]


@pytest.fixture(scope="session")
def kitti_sample_xyz(kitti_sample_points: list[np.ndarray]) -> list[np.ndarray]:
    """The sample's ten scans, x, y, z as contiguous float32 [N, 3] arrays (as a driver
    publishes them; shared like kitti_sample_points)."""
    return [np.ascontiguousarray(points[:, :3]) for points in kitti_sample_points]


@pytest.fixture(scope="module")
def real_window(kitti_sample_sequence: KittiSequence) -> EvaluationWindow:
    """The real sample's first window of 5 past and 5 future scans, its past poses from
    KISS-ICP (the ego-motion a conditioned model gets from the node)."""
    window = next(iter(evaluation_windows(kitti_sample_sequence, 5, 5, KITTI_HDL64)))
    poses = kiss_icp_poses(window.past_points)
    return dataclasses.replace(window, past=dataclasses.replace(window.past, poses=poses))


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """One torch thread inside the test, as `train --threads 1`; the caller's count after."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def placeholder_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained small PCPNet (seeded random weights, marked untrained), as
    `export_model --random small --seed 0` writes it: its masks are empty."""
    from pcpnet_ros.cli import export_model

    out = tmp_path_factory.mktemp("models") / "placeholder.pt"
    assert export_model.main(["--random", "small", "--seed", "0", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="session")
def conditioned_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained small PCPNet conditioned on ego-motion (`export_model --random small --prior
    rigid_world`): it predicts its rigid-world prior within centimetres, so its clouds are the
    prior's and it needs the poses of each window's scans."""
    from pcpnet_ros.cli import export_model

    out = tmp_path_factory.mktemp("models") / "conditioned.pt"
    arguments = ["--random", "small", "--prior", "rigid_world", "--seed", "0", "--out", str(out)]
    assert export_model.main(arguments) == 0
    return out


def _export_rangenet(shared_dir: Path, directory: str, out: Path) -> Path:
    """`export_model --rangenet ../shared/DIRECTORY --out OUT`, its output swallowed."""
    from pcpnet_ros.cli import export_model

    tool_stdout(export_model.main, "--rangenet", str(shared_dir / directory), "--out", str(out))
    return out


@pytest.fixture(scope="session")
def range_semantic_model(shared_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The range-only SqueezeSegV2 fixture (seeded random weights, 20 classes) exported."""
    out = tmp_path_factory.mktemp("semantic") / "squeezesegV2_range.pt"
    return _export_rangenet(shared_dir, "fixtures/rangenet_squeezesegV2_range_random", out)


@pytest.fixture(scope="session")
def five_channel_model(shared_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real pretrained five-channel SqueezeSeg (SemanticKITTI) exported."""
    out = tmp_path_factory.mktemp("semantic") / "squeezeseg.pt"
    return _export_rangenet(shared_dir, "models/rangenet_squeezeseg_semantickitti", out)


@pytest.fixture(scope="session")
def visible_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small seeded random PCPNet export whose mask keeps every pixel, so predicted clouds have
    points (the untrained placeholder predicts empty masks)."""
    from pcpnet_ros.benchmarks.node import dense_model

    return dense_model(tmp_path_factory.mktemp("models"), name="visible_small")


@pytest.fixture(scope="session")
def colcon_install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The package built with `colcon build` into a workspace of its own: the install base."""
    from ros2_cli import colcon_build

    return colcon_build(Path(__file__).resolve().parents[1], tmp_path_factory.mktemp("colcon"))


@pytest.fixture(scope="session")
def ros2_environment(colcon_install: Path) -> Iterator[dict[str, str]]:
    """The environment `source install/setup.bash` gives, for the real `ros2` CLI; the ros2
    daemon the CLI starts on its first call is stopped at the end."""
    from ros2_cli import ROS2, install_environment, ros2

    environment = install_environment(colcon_install)
    yield environment
    if ROS2.exists():
        ros2(["daemon", "stop"], environment)


@pytest.fixture(scope="session")
def fast_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Like visible_model at the full KITTI geometry with the fewest channels: the cheapest model
    for streams in real time (a busy node drops windows, which the tests allow for)."""
    from pcpnet_ros.benchmarks.node import dense_model
    from pcpnet_ros.model.config import REALTIME

    return dense_model(tmp_path_factory.mktemp("models"), REALTIME, name="fast")


@pytest.fixture(scope="session")
def tiny_dense_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Like visible_model at the TINY 16 x 128 geometry (model_presets): predictions with points,
    scored in a fraction of a second per window."""
    from pcpnet_ros.benchmarks.node import dense_model

    from model_presets import TINY

    return dense_model(tmp_path_factory.mktemp("models"), TINY, name="tiny_dense")


@pytest.fixture(scope="session")
def tiny_conditioned_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(checkpoint, its range-image cache) of one `train` step of the TINY network conditioned
    on the rigid world (model_presets) on TINY_TRAINING_SPEC: a start for `train --init`."""
    from pcpnet_ros.training import TrainingConfig, train

    from model_presets import TINY, TINY_TRAINING_SPEC

    folder = tmp_path_factory.mktemp("tiny_conditioned")
    config = dataclasses.replace(TINY, feedforward=1024, prior="rigid_world")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        run = TrainingConfig(
            train=(TINY_TRAINING_SPEC,), out=folder / "run", model=config,
            cache=folder / "cache", threads=1, export=False, max_steps=1,
        )  # fmt: skip
        checkpoint = train(run, lambda _: None).checkpoint
    finally:
        torch.set_num_threads(threads)
    return checkpoint, folder / "cache"
