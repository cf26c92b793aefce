"""The rigid-world prior a conditioned model predicts around: the window's newest scans brought
into the newest sensor frame by their poses, seen from the sensor after the last step's motion
repeats k = 1..F times (nearest point wins), the holes the motion opened filled as the rigid
world baseline fills them (`baselines.fill_holes`), so an untrained network is that baseline.

It is `baselines.rigid_world` computed from the window's pixel points instead of the raw scans,
rendered for all F steps at once (a scatter-min per scan, float32 angles without the projection's
pixel-edge recomputation: a prior, not a measurement), so the node, `evaluate` and
`train` share it at the cost of a few projections. The moving world (`moving_prior`) is the same
with the movers `tracking.find_movers` finds moved on by their last step.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from pcpnet_ros.baselines import fill_empty_holes, last_motion
from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.range_image import EMPTY, SensorGeometry
from pcpnet_ros.tracking import Mover, find_movers
from pcpnet_ros.window import Window

__all__ = [
    "PRIORS",
    "PRIOR_SCANS",
    "PRIOR_VERSION",
    "PriorError",
    "RenderedAhead",
    "aligned_past",
    "mover_pixels",
    "moving_prior",
    "prior_images",
    "render_ahead",
    "render_each",
    "render_ranges",
    "rigid_prior",
    "step_motion",
]

PRIOR_VERSION = 3
"""Bumped whenever the prior's images change (training caches hold them)."""

PRIORS = ("rigid_world", "moving_world")
"""The priors a conditioned model can name in its config: the rigid world, or the rigid world
with the movers `tracking.find_movers` finds moved on (`moving_prior`)."""

PRIOR_SCANS = 2
"""How many of the newest scans the prior moves: two beat one and three on the real window and
on simulated drives (README, Evaluation)."""


class PriorError(PcpnetError, ValueError):
    """A window the prior cannot be made from (no poses or pixel points: no ego-motion)."""


def _coordinates(points: npt.NDArray[np.float32]) -> torch.Tensor:
    """A cloud [N, 3] as the [3, N] rows `_scatter_nearest` takes."""
    return torch.from_numpy(np.ascontiguousarray(points.T))


def _scatter_nearest(
    coordinates: torch.Tensor,
    matrices: torch.Tensor,
    offsets: torch.Tensor,
    nearest: torch.Tensor,
    geometry: SensorGeometry,
) -> None:
    """Min-scatter the ranges of a cloud's coordinates [3, N] (or one cloud per image,
    [K, 3, N]) seen through matrices [K, 4, 4] into `nearest` (flat [images * H * W]), image k
    of them at offsets[k] [K, 1] (int32). Torch's vectorised atan2 and asin, in place, integer
    pixel indices and its scatter-min (order-free, so exact) make the rendering affordable at
    the sensor's rate."""
    height, width = geometry.shape
    moved = torch.matmul(matrices[:, :3, :3], coordinates)
    x, y, z = moved.add_(matrices[:, :3, 3:]).unbind(1)  # [K, N] each
    depth = x * x
    depth += y * y
    depth += z * z
    depth.sqrt_()
    column = torch.atan2(y, x).mul_(-0.5 / math.pi).add_(0.5).mul_(width)
    # z / depth, 0 where depth is 0 (0 / 0 and z / 0 alike): asin's argument
    row = z.div_(depth).nan_to_num_(0.0, 0.0, 0.0).clamp_(-1.0, 1.0).asin_()
    row.add_(abs(geometry.fov_down)).mul_(-height / geometry.fov).add_(height)
    # clamp(floor(v), 0, size - 1): the integer conversion truncates the clamped value
    pixel = row.clamp_(0, height - 1).to(torch.int32).mul_(width).add_(offsets)
    pixel += column.clamp_(0, width - 1).to(torch.int32)
    nearest.scatter_reduce_(0, pixel.view(-1).to(torch.int64), depth.view(-1), "amin")


def _images(nearest: torch.Tensor, geometry: SensorGeometry) -> npt.NDArray[np.float32]:
    """The flat scatter buffer as range images [K, H, W], EMPTY where no point (inf)."""
    images = nearest.nan_to_num_(math.nan, EMPTY, EMPTY).numpy()
    return images.reshape(-1, *geometry.shape)


def _filled(
    nearest: torch.Tensor,
    newest_range: npt.NDArray[np.float32],
    geometry: SensorGeometry,
    threads: int,
) -> npt.NDArray[np.float32]:
    """The flat scatter buffer's range images [F, H, W] with their holes filled
    (`baselines.fill_empty_holes`, the steps split over `threads` threads: each step's holes
    are filled from that step alone, and numpy releases the GIL), EMPTY where no point."""
    ranges = nearest.numpy().reshape(-1, *geometry.shape)
    parts = np.array_split(ranges, max(1, min(threads, len(ranges))))  # views of the steps
    _run_at_once([functools.partial(fill_empty_holes, part, newest_range) for part in parts])
    return _images(nearest, geometry)


@functools.cache
def _helpers(count: int) -> ThreadPoolExecutor:
    """`count` threads rendering clouds beside the caller's (torch's operators release the
    GIL, so two clouds render on two cores at once)."""
    return ThreadPoolExecutor(count, thread_name_prefix="pcpnet-render")


def _run_at_once(tasks: Sequence[Callable[[], None]]) -> None:
    """Run `tasks` at once, the first on the caller's thread and the others on helper threads;
    return when all are done (raising the first error)."""
    helped = [_helpers(len(tasks) - 1).submit(task) for task in tasks[1:]]
    tasks[0]()
    for future in helped:
        future.result()


def render_ranges(
    clouds: Sequence[npt.NDArray[np.float32]],
    transforms: npt.NDArray[np.float64],
    geometry: SensorGeometry,
    threads: int = 1,
    rendered: Sequence[torch.Tensor] = (),
) -> npt.NDArray[np.float32]:
    """Range images [F, H, W] (EMPTY where no point) of the clouds [N_s, 3] seen through
    transforms [S, F, 4, 4] (cloud s at step k: T[s, k] @ points), the nearest point of any
    cloud winning each pixel, and of any of the clouds `rendered` already (flat scatter
    buffers of `RenderedAhead`); with `threads` > 1, clouds render on that many threads at once,
    each into a buffer of its own (the minimum is the same in any order)."""
    coordinates = [_coordinates(points) for points in clouds]
    return _images(_render(coordinates, transforms, geometry, threads, rendered), geometry)


def _render(
    clouds: Sequence[torch.Tensor],
    transforms: npt.NDArray[np.float64],
    geometry: SensorGeometry,
    threads: int = 1,
    rendered: Sequence[torch.Tensor] = (),
) -> torch.Tensor:
    """`render_ranges` of clouds' coordinates ([3, N_s], or [F, 3, N_s]: one per step), as
    the flat scatter buffer [F * H * W], inf where no point."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    if len(transforms) != len(clouds):
        raise ValueError(f"{len(clouds)} clouds but {len(transforms)} sets of transforms")
    steps, pixels = transforms.shape[1], geometry.height * geometry.width
    matrices = torch.from_numpy(transforms.astype(np.float32))
    offsets = torch.arange(0, steps * pixels, pixels, dtype=torch.int32)[:, None]
    lanes = max(1, min(threads, len(clouds)))
    buffers = [torch.full((steps * pixels,), math.inf) for _ in range(lanes)]

    def render(lane: int) -> None:
        for number in range(lane, len(clouds), lanes):
            _scatter_nearest(clouds[number], matrices[number], offsets, buffers[lane], geometry)

    _run_at_once([functools.partial(render, lane) for lane in range(lanes)])
    for buffer in [*buffers[1:], *rendered]:
        torch.minimum(buffers[0], buffer, out=buffers[0])
    return buffers[0]


def render_each(
    clouds: Sequence[npt.NDArray[np.float32]],
    transforms: npt.NDArray[np.float64],
    geometry: SensorGeometry,
) -> npt.NDArray[np.float32]:
    """One range image per cloud [S, H, W] (EMPTY where no point): cloud s seen through
    transforms[s] [S, 4, 4], its nearest point winning each pixel."""
    pixels = geometry.height * geometry.width
    matrices = torch.from_numpy(transforms.astype(np.float32))
    nearest = torch.full((len(clouds) * pixels,), math.inf)
    for number, (points, matrix) in enumerate(zip(clouds, matrices, strict=True)):
        offset = torch.tensor([[number * pixels]], dtype=torch.int32)
        _scatter_nearest(_coordinates(points), matrix[None], offset, nearest, geometry)
    return _images(nearest, geometry)


def _hit_points(
    image: npt.NDArray[np.float32], points: npt.NDArray[np.float32]
) -> npt.NDArray[np.float32]:
    """The pixel points [N, 3] of a range image's hit pixels (of points [H, W, 3])."""
    hits = (image > 0).reshape(-1)  # compress: far cheaper than points[image > 0]
    return np.compress(hits, points.reshape(-1, 3).astype(np.float32, copy=False), axis=0)


def _motions(poses: npt.NDArray[np.float64], steps: int) -> npt.NDArray[np.float64]:
    """[F, 4, 4]: inv(T)^k for k = 1..F, T the last step's motion (`baselines.last_motion`)."""
    inverse = np.linalg.inv(last_motion(poses))
    transforms = np.empty((steps, 4, 4))
    transform = np.eye(4)
    for k in range(steps):
        transform = inverse @ transform
        transforms[k] = transform
    return transforms


def _prior_transforms(
    poses: npt.NDArray[np.float64], future_steps: int, scans: int
) -> npt.NDArray[np.float64]:
    """[S, F, 4, 4]: the newest `scans` of poses [P, 4, 4] brought into the newest sensor frame,
    then moved by the last step's motion k = 1..F times (`_motions`)."""
    newest, motions = poses[-1], _motions(poses, future_steps)
    return np.stack([motions @ np.linalg.solve(newest, pose) for pose in poses[-scans:]])


@dataclass(frozen=True)
class RenderedAhead:
    """A scan's share of the next window's prior, rendered before that window's newest scan
    arrives (its pose a guess: `render_ahead`): the scan's pixel points (the same array the
    window will hold), the transforms it was rendered through and the flat scatter buffer."""

    xyz: npt.NDArray[np.float32]
    transforms: npt.NDArray[np.float64]
    nearest: torch.Tensor
    left_out: npt.NDArray[np.bool_] | None = None
    """[H, W]: the pixels not rendered (the movers the window before found in the scan, for
    `moving_prior`; a prior that draws them renders them beside the buffer), None: every hit
    pixel rendered (for `rigid_prior`)."""

    def matches(self, xyz: npt.NDArray[np.float32], transforms: npt.NDArray[np.float64]) -> bool:
        """Whether this is the rendering of those pixel points through those transforms."""
        return xyz is self.xyz and np.array_equal(transforms, self.transforms)

    def lacking(self, image: npt.NDArray[np.float32]) -> npt.NDArray[np.float32] | None:
        """Of a range image [H, W] of the scan, the part this buffer lacks (its pixels
        `left_out`, EMPTY elsewhere), for a prior to render beside it; None where it lacks no
        hit pixel."""
        if self.left_out is None:
            return None
        lacking = np.where(self.left_out, image, np.float32(EMPTY))
        return lacking if (lacking > 0).any() else None


def render_ahead(
    range_image: npt.NDArray[np.float32],
    xyz: npt.NDArray[np.float32],
    pose: npt.NDArray[np.float64],
    guess: npt.NDArray[np.float64],
    future_steps: int,
    geometry: SensorGeometry,
    left_out: npt.NDArray[np.bool_] | None = None,
) -> RenderedAhead:
    """Render a scan (its range image [H, W], pixel points [H, W, 3] and pose [4, 4]) as the
    prior of the window after it will, that window's newest scan at `guess` [4, 4]: its newest
    PRIOR_SCANS being this scan and the next, the scan's share of that prior is known before
    the next scan arrives, and `rigid_prior` (or, without the pixels `left_out` [H, W], the
    movers found in it, `moving_prior`) takes it instead of rendering all of it again."""
    transforms = _prior_transforms(np.stack([pose, guess]), future_steps, 2)[0]
    rendered = range_image if left_out is None else np.where(left_out, EMPTY, range_image)
    nearest = _render([_coordinates(_hit_points(rendered, xyz))], transforms[None], geometry)
    return RenderedAhead(xyz, transforms, nearest, left_out)


def rigid_prior(
    window: Window,
    future_steps: int,
    geometry: SensorGeometry,
    scans: int = PRIOR_SCANS,
    threads: int = 1,
    ahead: RenderedAhead | None = None,
) -> npt.NDArray[np.float32]:
    """The prior range images [F, H, W] (EMPTY where empty) of a window with poses and pixel
    points, its scans rendered on `threads` threads, a scan `ahead` matches taken from it (the
    pixels it left out rendered beside it); PriorError when it has none (a stream without
    ego-motion)."""
    if window.poses is None or window.xyz is None:
        raise PriorError(
            "the rigid-world prior needs the poses of the window's scans (ego-motion: odometry "
            "or a source with poses); this window has none"
        )
    if len(window.poses) < 2 or not 1 <= scans <= len(window.poses):
        raise PriorError(f"need >= 2 poses and 1 <= scans <= {len(window.poses)}, got {scans}")
    all_transforms = _prior_transforms(window.poses, future_steps, scans)
    clouds, transforms, rendered = [], [], []
    for image, points, transform in zip(
        window.ranges[-scans:], window.xyz[-scans:], all_transforms, strict=True
    ):
        drawn = image
        if ahead is not None and ahead.matches(points, transform):
            rendered.append(ahead.nearest)
            lacking = ahead.lacking(image)  # the movers left out of it, if any
            if lacking is None:
                continue
            drawn = lacking
        clouds.append(_coordinates(_hit_points(drawn, points)))
        transforms.append(transform)
    stacked = np.stack(transforms) if transforms else np.empty((0, future_steps, 4, 4))
    nearest = _render(clouds, stacked, geometry, threads, rendered)
    return _filled(nearest, window.ranges[-1], geometry, threads)


def aligned_past(window: Window, geometry: SensorGeometry) -> npt.NDArray[np.float32]:
    """The window's past scans [P, H, W] each rendered into the newest scan's frame by the
    poses (the newest one as it is; EMPTY where no point): the static world the same in every
    image, so what moved is the difference, what an aligned_input model takes; PriorError
    when the window has no poses or pixel points."""
    if window.poses is None or window.xyz is None:
        raise PriorError(
            "the aligned past needs the poses of the window's scans (ego-motion: odometry or "
            "a source with poses); this window has none"
        )
    newest = window.poses[-1]
    clouds = [
        _hit_points(image, points)
        for image, points in zip(window.ranges[:-1], window.xyz[:-1], strict=True)
    ]
    transforms = np.stack([np.linalg.solve(newest, pose) for pose in window.poses[:-1]])
    rendered = render_each(clouds, transforms, geometry)
    return np.concatenate([rendered, window.ranges[-1:]])


def step_motion(window: Window) -> float:
    """The distance (metres) the sensor moved in the window's last step, what a model with
    motion_input takes; PriorError when the window has no poses."""
    if window.poses is None or len(window.poses) < 2:
        raise PriorError(
            "the step's motion needs the poses of the window's last two scans (ego-motion: "
            "odometry or a source with poses); this window has none"
        )
    return float(np.linalg.norm(last_motion(window.poses)[:3, 3]))


def moving_prior(
    window: Window,
    future_steps: int,
    geometry: SensorGeometry,
    movers: Sequence[Mover],
    scans: int = PRIOR_SCANS,
    threads: int = 1,
    ahead: RenderedAhead | None = None,
) -> npt.NDArray[np.float32]:
    """`rigid_prior` (the same images where `movers` is empty) with the window's movers
    (`tracking.find_movers`) moved on: each mover's newest points carried k steps by its last
    step's translation, its older copy dropped, and the pixels it leaves not filled from where
    it was. A scan rendered `ahead` without the movers found in it before (`left_out`) is
    taken with those of them that are none now rendered beside it: a mover found only now
    keeps its older copy there."""
    if not movers:
        return rigid_prior(window, future_steps, geometry, scans, threads, ahead)
    if window.poses is None or window.xyz is None:
        raise PriorError("the moving prior needs the poses and pixel points of the window's scans")
    all_transforms = _prior_transforms(window.poses, future_steps, scans)
    left = {scans - 1: mover_pixels(movers, geometry), scans - 2: mover_pixels(movers, geometry, 1)}
    newest_static = np.where(left[scans - 1], np.float32(EMPTY), window.ranges[-1])
    clouds, transforms, rendered = [], [], []
    for number, (image, points, transform) in enumerate(
        zip(window.ranges[-scans:], window.xyz[-scans:], all_transforms, strict=True)
    ):
        if number == scans - 1:
            static = newest_static
        else:
            static = np.where(left[number], EMPTY, image) if number in left else image
        if ahead is not None and ahead.left_out is not None and ahead.matches(points, transform):
            rendered.append(ahead.nearest)
            lacking = ahead.lacking(static)  # movers the window before found, none now
            if lacking is None:
                continue
            static = lacking
        clouds.append(_coordinates(_hit_points(static, points)))
        transforms.append(transform)
    clouds.append(_moved_on(window.xyz[-1], movers, future_steps))
    transforms.append(all_transforms[-1])
    nearest = _render(clouds, np.stack(transforms), geometry, threads, rendered)
    return _filled(nearest, newest_static, geometry, threads)


def _moved_on(
    xyz: npt.NDArray[np.float32], movers: Sequence[Mover], future_steps: int
) -> torch.Tensor:
    """The coordinates [F, 3, N] of all movers' points in the newest scan (pixel points xyz
    [H, W, 3]) carried k = 1..F steps by each one's step."""
    owner = np.zeros(xyz.shape[:2], dtype=np.intp)
    for number, mover in enumerate(movers, start=1):
        owner[mover.newest] = number
    pixels = np.flatnonzero(owner)
    points = xyz.reshape(-1, 3).take(pixels, axis=0).astype(np.float32, copy=False)
    steps = np.stack([np.zeros(3), *(mover.step for mover in movers)]).astype(np.float32)
    step = steps[owner.reshape(-1)[pixels]]  # [N, 3]
    k = np.arange(1, future_steps + 1, dtype=np.float32)[:, None, None]
    return torch.from_numpy(np.ascontiguousarray((points + k * step).transpose(0, 2, 1)))


def mover_pixels(
    movers: Sequence[Mover], geometry: SensorGeometry, scans_back: int = 0
) -> npt.NDArray[np.bool_]:
    """[H, W]: the pixels of any of `movers` in the window's newest scan (scans_back 0) or in
    the one before (1)."""
    pixels = np.zeros(geometry.shape, dtype=bool)
    for mover in movers:
        pixels |= mover.previous if scans_back else mover.newest
    return pixels


def prior_images(
    name: str,
    window: Window,
    future_steps: int,
    geometry: SensorGeometry,
    threads: int = 1,
    ahead: RenderedAhead | None = None,
    movers: Sequence[Mover] | None = None,
) -> npt.NDArray[np.float32]:
    """The prior `name` (of PRIORS) of a window with poses and pixel points [F, H, W], the
    moving world's `movers` found in it unless given; the one entry the node, `evaluate` and
    `train` render a conditioned model's prior through."""
    if name == "rigid_world":
        return rigid_prior(window, future_steps, geometry, threads=threads, ahead=ahead)
    if name == "moving_world":
        found = find_movers(window, geometry) if movers is None else movers
        return moving_prior(window, future_steps, geometry, found, threads=threads, ahead=ahead)
    raise PriorError(f"unknown prior {name!r}: choose from {', '.join(PRIORS)}")
