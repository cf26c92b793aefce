"""A window predicted before KISS-ICP has registered its newest scan: where the guess of the
scan before held, the scan's pose is guessed at the last step's motion (where ICP starts from),
the prior rendered and the network run while the odometry process registers it, and the
forecast published only once the registration confirms the guess (`Speculation`); a refuted
window is predicted again."""

from __future__ import annotations

import math
import threading

import numpy as np
import numpy.typing as npt

from pcpnet_ros.odometry import step_size

__all__ = [
    "SPECULATION_ROTATION",
    "SPECULATION_TRANSLATION",
    "SPECULATION_WAIT_S",
    "Speculation",
    "guess_holds",
]

SPECULATION_TRANSLATION = 0.1
"""Metres: a registered pose this far from the guess refutes it. Settled tracks of simulated
drives deviate by 6-20 mm (median), at most 0.11 m in a stop; the default model's Chamfer
distance with every settled window's newest pose guessed moved -2.1 to +1.6 % (docs/node.md)."""

SPECULATION_ROTATION = math.radians(0.5)
"""Radians: the same for the rotation between the guess and the registered pose (about three
pixel columns of a 2048-column image)."""

SPECULATION_WAIT_S = 1.0
"""Seconds a finished forecast waits for its registration's verdict before it is dropped (the
verdict comes well before the network ends; only a node shutting down waits this long)."""


class Speculation:
    """The verdict on a window predicted from `guess` [4, 4], its newest scan's guessed pose:
    `settle` (the intake, with the registered pose or None when registration failed), then
    `confirmed` (the inference worker, waiting for it)."""

    def __init__(self, guess: npt.NDArray[np.float64]) -> None:
        self.guess = guess
        self._settled = threading.Event()
        self._confirmed = False

    def settle(self, pose: npt.NDArray[np.float64] | None) -> bool:
        """Judge the guess against the registered `pose` (None: the registration failed) and
        wake the waiting worker; whether the guess holds."""
        self._confirmed = pose is not None and guess_holds(self.guess, pose)
        self._settled.set()
        return self._confirmed

    def refuted(self) -> bool:
        """Whether the registration has already refuted the guess (no waiting): the worker
        drops such a window before its network runs."""
        return self._settled.is_set() and not self._confirmed

    def confirmed(self, timeout: float = SPECULATION_WAIT_S) -> bool:
        """Whether the registration confirmed the guess (False once `timeout` seconds pass
        without a verdict)."""
        return self._settled.wait(timeout) and self._confirmed


def guess_holds(guess: npt.NDArray[np.float64], pose: npt.NDArray[np.float64]) -> bool:
    """Whether a guessed pose and the registered one [4, 4] are within SPECULATION_TRANSLATION
    and SPECULATION_ROTATION of each other."""
    translation, rotation = step_size(np.linalg.solve(guess, pose))
    return translation <= SPECULATION_TRANSLATION and rotation <= SPECULATION_ROTATION
