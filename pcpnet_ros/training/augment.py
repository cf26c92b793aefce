"""The augmentation both tasks share and its seeding: a sample's random numbers depend only on
(seed, epoch, sample index), never on the process or batch, so a resumed run and one of
several processes draw what an uninterrupted single one does; each sample is mirrored (columns
reversed: y -> -y) with probability 1/2 and rolled by a random whole number of columns (a
rotation about z), the same for every image of it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import numpy.typing as npt

__all__ = ["Turn", "sample_rng"]

ScalarT = TypeVar("ScalarT", bound=np.generic)


def sample_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The random numbers of sample `index` in `epoch` of a run seeded `seed`."""
    return np.random.default_rng((seed, epoch, index))


@dataclass(frozen=True)
class Turn:
    """A sample's mirror and roll: `mirror` reverses the columns, `shift` rolls them (None:
    no roll)."""

    mirror: bool
    shift: int | None

    @classmethod
    def draw(cls, rng: np.random.Generator, width: int, flip: bool, roll: bool) -> Turn:
        """The turn of a sample `width` columns wide; both are drawn whether used or not, so
        the draws after them do not depend on the switches."""
        mirror, shift = rng.random() < 0.5, int(rng.integers(width))
        return cls(bool(flip and mirror), shift if roll else None)

    def __call__(self, images: npt.NDArray[ScalarT]) -> npt.NDArray[ScalarT]:
        """`images` [..., W] turned (a view where it can be)."""
        if self.mirror:
            images = images[..., ::-1]
        if self.shift is not None:
            images = np.roll(images, self.shift, axis=-1)
        return images
