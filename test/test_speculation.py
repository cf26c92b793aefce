"""A Speculation's verdict: a registered pose within SPECULATION_TRANSLATION and
SPECULATION_ROTATION of the guess confirms it, one beyond or a failed registration refutes it;
`refuted` answers at once, `confirmed` waits for the verdict."""

from __future__ import annotations

import math
import threading

import numpy as np

from pcpnet_ros.ros.speculation import SPECULATION_ROTATION, SPECULATION_TRANSLATION, Speculation


def _moved(translation: float, angle: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = [12.0 + translation, 3.0, 0.5]
    pose[:2, :2] = [[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]
    return pose


def test_a_pose_within_the_tolerance_confirms_the_guess_and_one_beyond_refutes_it():
    inside = 0.9 * SPECULATION_TRANSLATION
    for pose, holds in (
        (_moved(inside, 0.9 * SPECULATION_ROTATION), True),
        (_moved(1.1 * SPECULATION_TRANSLATION), False),
        (_moved(0.0, 1.1 * SPECULATION_ROTATION), False),
        (None, False),  # the registration failed
    ):
        speculation = Speculation(_moved(0.0))
        assert not speculation.refuted() and not speculation.confirmed(0.0)  # no verdict yet
        assert speculation.settle(pose) is holds
        assert speculation.refuted() is not holds and speculation.confirmed(0.0) is holds


def test_confirmed_waits_for_the_verdict_from_another_thread():
    speculation = Speculation(_moved(0.0))
    timer = threading.Timer(0.05, speculation.settle, (_moved(0.0),))
    timer.start()
    try:
        assert speculation.confirmed(30.0)
    finally:
        timer.join()
