"""The analytic shapes the simulated world is made of, stored as flat arrays for the ray caster.

Every shape is upright: a box (oriented rectangle footprint, flat top and bottom), a cylinder
(circle footprint, flat top and bottom) or an ellipsoid with a vertical axis (tree crowns, bushes).
Upright shapes let the caster intersect one horizontal 2-D ray per azimuth with all footprints
and only then resolve the beams of that azimuth in z, which is what makes it fast.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from enum import IntEnum

import numpy as np
import numpy.typing as npt

__all__ = ["Facades", "Kind", "PrimitiveBuilder", "Primitives"]

Float = npt.NDArray[np.float64]


class Kind(IntEnum):
    """Shape of a primitive."""

    BOX = 0
    CYLINDER = 1
    ELLIPSOID = 2


@dataclass(frozen=True)
class Primitives:
    """K upright shapes. `half` holds the box half extents (along its yaw and across) or, for
    cylinders and ellipsoids, the horizontal radius twice. `opacity` < 1 makes a shape porous
    (vegetation: a ray passes with probability 1 - opacity). `facade` indexes a Facades table
    (-1: plain surface). `velocity` [K, 2] in m/s moves a shape during one sweep."""

    kind: npt.NDArray[np.int8]
    center: Float
    yaw: Float
    half: Float
    z_min: Float
    z_max: Float
    label: npt.NDArray[np.uint16]
    instance: npt.NDArray[np.uint16]
    opacity: npt.NDArray[np.float32]
    facade: npt.NDArray[np.int32]
    velocity: Float

    def __len__(self) -> int:
        return len(self.kind)

    @property
    def bounding_radius(self) -> Float:
        """Radius of the footprint's enclosing circle around `center`."""
        return np.where(
            self.kind == Kind.BOX, np.hypot(self.half[:, 0], self.half[:, 1]), self.half[:, 0]
        )

    def take(self, index: npt.NDArray[np.intp]) -> Primitives:
        """The primitives at `index`, in that order."""
        return Primitives(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @staticmethod
    def concatenate(parts: list[Primitives]) -> Primitives:
        """All primitives of `parts`, in order."""
        return Primitives(
            **{
                f.name: np.concatenate([getattr(p, f.name) for p in parts])
                for f in fields(Primitives)
            }
        )


@dataclass(frozen=True)
class Facades:
    """Window grids of building fronts, one row per facade. Along a face, windows repeat every
    `spacing` m with width `width`; vertically every `floor_height` m from `sill` to `sill` +
    `height` above each floor; a shop front (`shop`) has one tall window on the ground floor.
    A ray that meets glass gets no return with probability `glass_drop`, else it returns from
    `recess` m behind the facade plane (window frame or room)."""

    spacing: Float
    width: Float
    floor_height: Float
    sill: Float
    height: Float
    shop: npt.NDArray[np.bool_]
    glass_drop: Float
    recess: Float
    phase: Float

    def __len__(self) -> int:
        return len(self.spacing)

    def in_window(
        self, facade: npt.NDArray[np.intp], along: Float, z: Float
    ) -> npt.NDArray[np.bool_]:
        """Whether the points (`along` the face in m, height `z` above the road) of facade rows
        `facade` lie on glass."""
        spacing = self.spacing[facade]
        floor = self.floor_height[facade]
        u = np.mod(along + self.phase[facade], spacing)
        v = np.mod(z, floor)
        upper = (z >= floor) & (u < self.width[facade]) & (v >= self.sill[facade])
        upper &= v < self.sill[facade] + self.height[facade]
        shop = self.shop[facade] & (z < floor - 0.6) & (z > 0.5) & (u < spacing - 0.5)
        return upper | shop


@dataclass
class PrimitiveBuilder:
    """Collects shapes one by one while a world is generated, then freezes them to Primitives."""

    _rows: list[tuple[float, ...]] = field(default_factory=list)

    def box(
        self,
        center: tuple[float, float],
        yaw: float,
        half: tuple[float, float],
        z: tuple[float, float],
        label: int,
        *,
        instance: int = 0,
        opacity: float = 1.0,
        facade: int = -1,
        velocity: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """Add a box: footprint centre, yaw (rad), half extents, (z_min, z_max)."""
        self._add(Kind.BOX, center, yaw, half, z, label, instance, opacity, facade, velocity)

    def cylinder(
        self,
        center: tuple[float, float],
        radius: float,
        z: tuple[float, float],
        label: int,
        *,
        instance: int = 0,
        opacity: float = 1.0,
        velocity: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """Add an upright cylinder."""
        half = (radius, radius)
        self._add(Kind.CYLINDER, center, 0.0, half, z, label, instance, opacity, -1, velocity)

    def ellipsoid(
        self,
        center: tuple[float, float],
        radius: float,
        z: tuple[float, float],
        label: int,
        *,
        instance: int = 0,
        opacity: float = 1.0,
    ) -> None:
        """Add an ellipsoid with horizontal radius `radius` spanning heights `z`."""
        half = (radius, radius)
        self._add(Kind.ELLIPSOID, center, 0.0, half, z, label, instance, opacity, -1, (0.0, 0.0))

    def _add(
        self,
        kind: Kind,
        center: tuple[float, float],
        yaw: float,
        half: tuple[float, float],
        z: tuple[float, float],
        label: int,
        instance: int,
        opacity: float,
        facade: int,
        velocity: tuple[float, float],
    ) -> None:
        self._rows.append(
            (kind, *center, yaw, *half, *z, label, instance, opacity, facade, *velocity)
        )

    def __len__(self) -> int:
        return len(self._rows)

    def build(self) -> Primitives:
        """The collected shapes as arrays."""
        table = np.array(self._rows, dtype=np.float64).reshape(-1, 14)
        return Primitives(
            kind=table[:, 0].astype(np.int8),
            center=table[:, 1:3].copy(),
            yaw=table[:, 3].copy(),
            half=table[:, 4:6].copy(),
            z_min=table[:, 6].copy(),
            z_max=table[:, 7].copy(),
            label=table[:, 8].astype(np.uint16),
            instance=table[:, 9].astype(np.uint16),
            opacity=table[:, 10].astype(np.float32),
            facade=table[:, 11].astype(np.int32),
            velocity=table[:, 12:14].copy(),
        )
