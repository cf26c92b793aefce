"""Vectorised ray casting of one sweep (B beams x A azimuth columns) against upright primitives.

All beams of a column share one horizontal direction, so the caster works in two stages:
1. 2-D: each primitive is paired only with the columns its footprint can cover (azimuth-sector
   culling from its bounding circle), and every pair's horizontal ray is clipped against the
   footprint, giving an interval [s_in, s_out] of horizontal distance. Per column the pairs are
   sorted by s_in.
2. 3-D: the candidates of all columns are visited layer by layer (nearest first); a beam is
   resolved once its best hit is nearer than the next candidate's s_in, so most beams drop out
   after a few layers and no beam ever tests a primitive that a nearer hit already hides.
   A beam at slope m meets a prism's z-range on an interval of s; an ellipsoid needs a quadratic.
The road is the plane z = 0 below everything. Distances are horizontal: the 3-D range of a hit at
horizontal distance s is s * sqrt(1 + m^2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from pcpnet_ros.sim.primitives import Facades, Kind, Primitives

__all__ = ["Face", "Hits", "RayBundle", "Surface", "cast", "surface"]

Float = npt.NDArray[np.float64]
Index = npt.NDArray[np.intp]

PENETRATION = 0.25
"""Mean depth (m) a ray travels into a porous primitive (foliage) before it returns."""


class Face:
    """Which surface a ray hit (values of Hits.face)."""

    BOX_X = 0
    """Box side whose normal is the box's own x axis."""
    BOX_Y = 1
    """Box side whose normal is the box's own y axis."""
    HORIZONTAL = 2
    """Top or bottom of a prism, or the road plane."""
    CYLINDER = 3
    """Curved side of a cylinder."""
    ELLIPSOID = 4
    """Surface of an ellipsoid."""


@dataclass(frozen=True)
class RayBundle:
    """The rays of one sweep in world coordinates: column c starts at `origin_xy[c]` and runs
    horizontally along `azimuth[c]`; beam b of it starts at height `origin_z[b, c]` and rises by
    `slope[b, c]` per metre of horizontal distance. `time[c]` (s) moves moving primitives by
    velocity * time before they are intersected; `enabled[b, c]` False rays are not cast."""

    origin_xy: Float
    origin_z: Float
    azimuth: Float
    slope: Float
    time: Float
    enabled: npt.NDArray[np.bool_]

    @property
    def shape(self) -> tuple[int, int]:
        """(beams, columns)."""
        beams, steps = self.slope.shape
        return beams, steps

    @property
    def direction_xy(self) -> Float:
        """Unit horizontal direction of each column [A, 2]."""
        return np.stack([np.cos(self.azimuth), np.sin(self.azimuth)], axis=1)


@dataclass(frozen=True)
class Hits:
    """First hit of every ray [B, A]: horizontal distance (inf: nothing), primitive index
    (-1: road plane) and Face."""

    distance: Float
    primitive: npt.NDArray[np.intp]
    face: npt.NDArray[np.int8]


@dataclass(frozen=True)
class _Pairs:
    """2-D candidates: column, primitive, clipped footprint interval and entry face."""

    column: Index
    primitive: Index
    s_in: Float
    s_out: Float
    s_raw: Float
    face: npt.NDArray[np.int8]


def _sector_pairs(
    primitives: Primitives, rays: RayBundle, max_distance: float
) -> tuple[Index, Index]:
    """(column, primitive) pairs whose azimuth sector can contain the primitive's footprint."""
    steps = len(rays.azimuth)
    step = 2.0 * math.pi / steps
    middle = steps // 2
    origin = rays.origin_xy[middle]
    spread = float(np.max(np.hypot(*(rays.origin_xy - origin).T)))
    speed = np.hypot(*primitives.velocity.T)
    travel = speed * float(np.max(np.abs(rays.time)))
    nominal = rays.azimuth[0] - step * np.arange(steps)
    yaw_margin = float(np.max(np.abs(np.angle(np.exp(1j * (rays.azimuth - nominal))))))

    offset = primitives.center - origin
    distance = np.hypot(offset[:, 0], offset[:, 1])
    reach = primitives.bounding_radius + spread + travel + 0.05
    (near,) = np.nonzero(distance - reach < max_distance)
    distance, reach = distance[near], reach[near]
    bearing = np.arctan2(offset[near, 1], offset[near, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        half = np.where(reach < distance, np.arcsin(np.clip(reach / distance, 0.0, 1.0)), math.pi)
    half = half + yaw_margin
    centre_column = np.mod(rays.azimuth[0] - bearing, 2.0 * math.pi) / step
    first = np.floor(centre_column - half / step).astype(np.intp) - 1
    width = np.minimum(np.ceil(2.0 * half / step).astype(np.intp) + 3, steps)
    primitive = np.repeat(near, width)
    starts = np.cumsum(width) - width
    within = np.arange(int(width.sum())) - np.repeat(starts, width)
    column = np.mod(np.repeat(first, width) + within, steps)
    return column, primitive


def _footprint_pairs(primitives: Primitives, rays: RayBundle, max_distance: float) -> _Pairs:
    """Clip each sector pair's horizontal ray against the primitive's footprint."""
    column, primitive = _sector_pairs(primitives, rays, max_distance)
    origin = rays.origin_xy[column]
    direction = rays.direction_xy[column]
    center = primitives.center[primitive] + primitives.velocity[primitive] * rays.time[column, None]
    relative = origin - center
    count = len(column)
    s_raw = np.full(count, np.inf)
    s_out = np.full(count, -np.inf)
    face = np.full(count, Face.CYLINDER, dtype=np.int8)

    (box,) = np.nonzero(primitives.kind[primitive] == Kind.BOX)
    yaw = primitives.yaw[primitive[box]]
    cos, sin = np.cos(yaw), np.sin(yaw)
    rx, ry = relative[box, 0], relative[box, 1]
    ux, uy = direction[box, 0], direction[box, 1]
    local = (cos * rx + sin * ry, cos * ry - sin * rx)
    step = (cos * ux + sin * uy, cos * uy - sin * ux)
    half = primitives.half[primitive[box]]
    with np.errstate(divide="ignore", invalid="ignore"):
        slabs = []
        for axis in (0, 1):
            t_low = (-half[:, axis] - local[axis]) / step[axis]
            t_high = (half[:, axis] - local[axis]) / step[axis]
            slabs.append((np.fmin(t_low, t_high), np.fmax(t_low, t_high)))
    (x_in, x_out), (y_in, y_out) = slabs
    s_raw[box] = np.maximum(x_in, y_in)
    s_out[box] = np.minimum(x_out, y_out)
    face[box] = np.where(y_in > x_in, Face.BOX_Y, Face.BOX_X)

    (round_,) = np.nonzero(primitives.kind[primitive] != Kind.BOX)
    rel = relative[round_]
    along = -np.einsum("ij,ij->i", rel, direction[round_])
    squared = np.einsum("ij,ij->i", rel, rel) - along * along
    radius = primitives.half[primitive[round_], 0]
    chord = np.sqrt(np.maximum(radius * radius - squared, 0.0))
    inside = squared < radius * radius
    s_raw[round_] = np.where(inside, along - chord, np.inf)
    s_out[round_] = np.where(inside, along + chord, -np.inf)
    face[round_[primitives.kind[primitive[round_]] == Kind.ELLIPSOID]] = Face.ELLIPSOID

    (keep,) = np.nonzero((s_out > 0.0) & (s_raw < s_out) & (s_raw < max_distance))
    return _Pairs(
        column=column[keep],
        primitive=primitive[keep],
        s_in=np.maximum(s_raw[keep], 0.0),
        s_out=s_out[keep],
        s_raw=s_raw[keep],
        face=face[keep],
    )


def _ellipsoid_entry(
    primitives: Primitives, pairs: _Pairs, pair: Index, z0: Float, slope: Float
) -> tuple[Float, Float]:
    """Entry and exit horizontal distance of beams into ellipsoids (nan where they miss)."""
    k = pairs.primitive[pair]
    radius = primitives.half[k, 0]
    z_radius = 0.5 * (primitives.z_max[k] - primitives.z_min[k])
    scale = radius / z_radius
    w0 = (z0 - 0.5 * (primitives.z_max[k] + primitives.z_min[k])) * scale
    km = slope * scale
    centre = 0.5 * (pairs.s_raw[pair] + pairs.s_out[pair])
    chord = 0.5 * (pairs.s_out[pair] - pairs.s_raw[pair])
    a = 1.0 + km * km
    b = km * w0 - centre
    c = centre * centre - chord * chord + w0 * w0
    root = np.sqrt(b * b - a * c)
    return (-b - root) / a, (-b + root) / a


def cast(
    primitives: Primitives, rays: RayBundle, max_distance: float, rng: np.random.Generator
) -> Hits:
    """First hit of every ray within horizontal distance `max_distance`. Porous primitives let
    a ray through with probability 1 - opacity and else return from inside them (`rng`)."""
    beams, steps = rays.shape
    slope = rays.slope.ravel()
    slope = np.where(np.abs(slope) < 1e-9, 1e-9, slope)
    origin_z = rays.origin_z.ravel()
    with np.errstate(divide="ignore"):
        best = np.where((slope < 0.0) & rays.enabled.ravel(), origin_z / -slope, np.inf)
    primitive = np.full(beams * steps, -1, dtype=np.intp)
    face = np.full(beams * steps, Face.HORIZONTAL, dtype=np.int8)
    pairs = _footprint_pairs(primitives, rays, max_distance)

    order = np.lexsort((pairs.s_in, pairs.column))
    counts = np.bincount(pairs.column, minlength=steps)
    layers = int(counts.max()) if len(order) else 0
    rank = np.arange(len(order)) - (np.cumsum(counts) - counts)[pairs.column[order]]
    candidate = np.full((steps, layers), -1, dtype=np.intp)
    candidate_s = np.full((steps, layers), np.inf)
    candidate[pairs.column[order], rank] = order
    candidate_s[pairs.column[order], rank] = pairs.s_in[order]

    ray_column = np.tile(np.arange(steps), beams)
    (active,) = np.nonzero(rays.enabled.ravel())
    for layer in range(layers):
        column = ray_column[active]
        ahead = best[active] > candidate_s[column, layer]
        active, column = active[ahead], column[ahead]
        if not len(active):
            break
        pair = candidate[column, layer]
        k = pairs.primitive[pair]
        z0, m = origin_z[active], slope[active]
        s_a = (primitives.z_min[k] - z0) / m
        s_b = (primitives.z_max[k] - z0) / m
        s_low, s_high = np.minimum(s_a, s_b), np.maximum(s_a, s_b)
        s_in = pairs.s_in[pair]
        entry = np.maximum(s_in, s_low)
        leave = np.minimum(pairs.s_out[pair], s_high)
        hit_face = np.where(s_low > s_in, Face.HORIZONTAL, pairs.face[pair]).astype(np.int8)
        (round_,) = np.nonzero(pairs.face[pair] == Face.ELLIPSOID)
        if len(round_):
            with np.errstate(invalid="ignore"):
                near, far = _ellipsoid_entry(primitives, pairs, pair[round_], z0[round_], m[round_])
            entry[round_] = np.where(near >= 0.0, near, np.nan)
            leave[round_] = far
            hit_face[round_] = Face.ELLIPSOID
        with np.errstate(invalid="ignore"):
            hit = entry < leave
        (porous,) = np.nonzero(hit & (primitives.opacity[k] < 1.0))
        if len(porous):
            through = rng.random(len(porous)) >= primitives.opacity[k[porous]]
            hit[porous[through]] = False
            depth = rng.exponential(PENETRATION, len(porous))
            entry[porous] = np.minimum(entry[porous] + depth, leave[porous])
        closer = hit & (entry < best[active])
        won = active[closer]
        best[won] = entry[closer]
        primitive[won] = k[closer]
        face[won] = hit_face[closer]
    return Hits(
        distance=best.reshape(beams, steps),
        primitive=primitive.reshape(beams, steps),
        face=face.reshape(beams, steps),
    )


@dataclass(frozen=True)
class Surface:
    """Where the hit rays (flattened indices `ray` into [B, A]) met a surface: world point [N, 3],
    3-D range from the emitter, unit direction [N, 3], cosine of the incidence angle, and whether
    the point lies on a facade window (glass)."""

    ray: Index
    point: Float
    range: Float
    direction: Float
    cos_incidence: Float
    glass: npt.NDArray[np.bool_]
    primitive: Index


def surface(
    primitives: Primitives, facades: Facades, rays: RayBundle, hits: Hits, max_range: float
) -> Surface:
    """Points, ranges and incidence of the hits within 3-D range `max_range`."""
    steps = rays.shape[1]
    distance = hits.distance.ravel()
    slope = rays.slope.ravel()
    norm = np.sqrt(1.0 + slope * slope)
    (ray,) = np.nonzero(np.isfinite(distance) & (distance * norm <= max_range))
    column = ray % steps
    s, m, norm = distance[ray], slope[ray], norm[ray]
    direction_xy = rays.direction_xy[column]
    point_xy = rays.origin_xy[column] + s[:, None] * direction_xy
    point_z = rays.origin_z.ravel()[ray] + m * s
    direction = np.column_stack([direction_xy, m]) / norm[:, None]
    k = hits.primitive.ravel()[ray]
    face = hits.face.ravel()[ray]
    cos = np.abs(m) / norm
    glass = np.zeros(len(ray), dtype=np.bool_)

    (solid,) = np.nonzero(k >= 0)
    ks = k[solid]
    center = primitives.center[ks] + primitives.velocity[ks] * rays.time[column[solid], None]
    offset = point_xy[solid] - center
    yaw = primitives.yaw[ks]
    normal = np.zeros((len(solid), 3))
    side_x = face[solid] == Face.BOX_X
    side_y = face[solid] == Face.BOX_Y
    normal[side_x, 0], normal[side_x, 1] = np.cos(yaw[side_x]), np.sin(yaw[side_x])
    normal[side_y, 0], normal[side_y, 1] = -np.sin(yaw[side_y]), np.cos(yaw[side_y])
    curved = face[solid] == Face.CYLINDER
    normal[curved, :2] = offset[curved]
    ellipsoid = face[solid] == Face.ELLIPSOID
    radius = primitives.half[ks[ellipsoid], 0]
    z_radius = 0.5 * (primitives.z_max[ks[ellipsoid]] - primitives.z_min[ks[ellipsoid]])
    z_centre = 0.5 * (primitives.z_max[ks[ellipsoid]] + primitives.z_min[ks[ellipsoid]])
    normal[ellipsoid, :2] = offset[ellipsoid] / (radius * radius)[:, None]
    normal[ellipsoid, 2] = (point_z[solid[ellipsoid]] - z_centre) / (z_radius * z_radius)
    normal[face[solid] == Face.HORIZONTAL, 2] = 1.0
    length = np.linalg.norm(normal, axis=1)
    cos[solid] = np.abs(np.einsum("ij,ij->i", normal, direction[solid])) / np.maximum(length, 1e-12)

    (fronts,) = np.nonzero((side_x | side_y) & (primitives.facade[ks] >= 0))
    if len(fronts):
        kf = ks[fronts]
        cos_f, sin_f = np.cos(yaw[fronts]), np.sin(yaw[fronts])
        ox, oy = offset[fronts, 0], offset[fronts, 1]
        along = np.where(
            side_x[fronts],
            cos_f * oy - sin_f * ox + primitives.half[kf, 1],
            cos_f * ox + sin_f * oy + primitives.half[kf, 0],
        )
        glass[solid[fronts]] = facades.in_window(
            primitives.facade[kf].astype(np.intp), along, point_z[solid[fronts]]
        )
    return Surface(
        ray=ray,
        point=np.column_stack([point_xy, point_z]),
        range=s * norm,
        direction=direction,
        cos_incidence=cos,
        glass=glass,
        primitive=k,
    )
