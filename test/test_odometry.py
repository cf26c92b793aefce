"""StreamOdometry's trust in a step: a settled track refuses a step far from the one before (a
looped stream's jump back) and starts over, while the corrections of KISS-ICP's first steps on
a moving car and a pose after coasted scans are kept."""

from __future__ import annotations

import numpy as np
import pytest

from pcpnet_ros.odometry import MAX_STEP_DEVIATION, SETTLED_SCANS, OdometryError, StreamOdometry
from pcpnet_ros.sources import open_source


def test_a_settled_track_refuses_the_jump_back_of_a_looped_stream_and_starts_over(
    kitti_sample_xyz,
):
    """The sample twice in a row: the first scan again (the sensor 7 m back) raises as soon as
    ICP has taken the pose past MAX_STEP_DEVIATION (converged, it would be 0.52-0.58 m off), the
    track starts over there, and the second loop registers as the first did."""
    odometry = StreamOdometry()
    first = [odometry.register(points) for points in kitti_sample_xyz]
    assert odometry.scans == len(kitti_sample_xyz) >= SETTLED_SCANS
    with pytest.raises(OdometryError, match="differs by") as refused:
        odometry.register(kitti_sample_xyz[0])
    deviation = float(str(refused.value).split("differs by ")[1].split(" m")[0])
    assert MAX_STEP_DEVIATION < deviation < 0.5
    assert odometry.scans == 0
    again = [odometry.register(points) for points in kitti_sample_xyz[1:]]
    np.testing.assert_allclose(again[-1], np.linalg.solve(first[1], first[-1]), atol=0.1)


def test_the_first_steps_on_a_moving_car_are_corrected_not_refused():
    """A simulated drive at 7 m/s: KISS-ICP's first steps come out short and the fifth scan's
    catches up by more than MAX_STEP_DEVIATION; every scan registers, ending near the truth."""
    scans = list(open_source("sim:seed=7,scans=12"))
    odometry = StreamOdometry()
    poses = [odometry.register(scan.points) for scan in scans]
    truth = np.linalg.solve(scans[0].pose, scans[-1].pose)
    travelled = np.linalg.norm(truth[:3, 3])
    assert travelled > 6.0
    assert np.linalg.norm(poses[-1][:3, 3] - truth[:3, 3]) < 0.25 * travelled


def test_a_pose_after_coasted_scans_is_kept(kitti_sample_xyz):
    """Two scans registered, five coasted, the last three registered: the first corrects the
    coast (by about MAX_STEP_DEVIATION) and the next inherits it; both are kept."""
    odometry = StreamOdometry()
    for points in kitti_sample_xyz[:2]:
        odometry.register(points)
    for _ in range(5):
        odometry.coast()
    for points in kitti_sample_xyz[7:]:
        odometry.register(points)
    assert odometry.scans == 10


def test_coasting_keeps_the_tracks_velocity(kitti_sample_xyz):
    """A coasted scan is the constant-velocity guess: the track still guesses the next pose at
    the same step (a node behind the stream goes on speculating and registers the next scan by
    quick ICP), where a reset track has no guess."""
    odometry = StreamOdometry()
    first, second = (odometry.register(points) for points in kitti_sample_xyz[:2])
    step = np.linalg.solve(first, second)
    coasted = odometry.coast()
    np.testing.assert_allclose(coasted, second @ step, atol=1e-9)
    guess = odometry.guess()
    assert guess is not None
    np.testing.assert_allclose(guess, coasted @ step, atol=1e-9)
    registered = odometry.register(kitti_sample_xyz[3])
    assert np.linalg.norm(registered[:3, 3] - guess[:3, 3]) < 0.5
    odometry.reset()
    assert odometry.guess() is None
