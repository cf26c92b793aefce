"""One simulated drive: world, ego drive and traffic from a seed, then one sweep per scan.

Each sweep fires beams x A rays from the LiDAR pose at each column's firing time (motion
distortion: the car moves and turns during the 0.1 s revolution, and every point is stored in the
sensor frame of the instant it was measured, as a real scanner does; without it every column uses
the scan-time pose). The written pose of a scan is the LiDAR pose at its time stamp, when the head
faces forward. Everything random comes from numpy Generators seeded by (seed, sequence), and each
scan's noise from its own child seed, so a scan does not depend on which scans were simulated
before it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from pcpnet_ros import labels as semantic
from pcpnet_ros.sim.drive import DriveConfig, plan_drive
from pcpnet_ros.sim.primitives import Primitives
from pcpnet_ros.sim.raycast import RayBundle, cast, surface
from pcpnet_ros.sim.scenes import SceneChoice
from pcpnet_ros.sim.sensor import SensorConfig, detect
from pcpnet_ros.sim.streets import SceneConfig, generate_network, populate
from pcpnet_ros.sim.traffic import TrafficConfig, plan_traffic
from pcpnet_ros.sim.writer import KittiWriter

__all__ = [
    "SequenceSimulator",
    "SimulatedScan",
    "SimulationConfig",
    "drive_config",
    "write_dataset",
]

Float = npt.NDArray[np.float64]

MARKING_REFLECTANCE = 0.7
"""Reflectance of painted lane markings."""


@dataclass(frozen=True)
class SimulationConfig:
    """Everything that shapes a simulated drive."""

    sensor: SensorConfig = field(default_factory=SensorConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)


def drive_config(
    config: SimulationConfig, scenes: SceneChoice, seed: int, sequence: int
) -> SimulationConfig:
    """The config of drive `sequence` of dataset `seed` under `scenes`: `config` itself for the
    default choice (so such drives are exactly those of `config`), else with its scene knobs."""
    if scenes.is_default:
        return config
    scene, traffic = scenes.scene(seed, sequence).configs(config.scene, config.traffic)
    return dataclasses.replace(config, scene=scene, traffic=traffic)


@dataclass(frozen=True)
class SimulatedScan:
    """One scan: time stamp (s since the start), points [N, 4] float32 (x, y, z, reflectance) in
    the sensor frame, SemanticKITTI labels [N] uint32 (instance << 16 | class) and the LiDAR pose
    [4, 4] in the world at the stamp."""

    stamp: float
    points: npt.NDArray[np.float32]
    labels: npt.NDArray[np.uint32]
    pose: Float


def _surface_variation(center: Float) -> Float:
    """A fixed pseudo-random reflectance factor in [0.6, 1.4] per primitive, from its position
    (stable across scans, unlike primitive indices)."""
    value = np.sin(center[:, 0] * 12.9898 + center[:, 1] * 78.233) * 43758.5453
    return 0.6 + 0.8 * (value - np.floor(value))


class SequenceSimulator:
    """Sequence number `sequence` of the dataset with seed `seed`: `scans` scans at 10 Hz."""

    def __init__(self, config: SimulationConfig, seed: int, sequence: int, scans: int) -> None:
        if scans < 1:
            raise ValueError(f"a sequence needs at least one scan, got {scans}")
        self.config = config
        self.scans = scans
        sensor = config.sensor
        root = np.random.SeedSequence([seed, sequence])
        network_seed, world_seed, drive_seed, traffic_seed, self._noise_seed = root.spawn(5)
        duration = scans * sensor.period + 1.0
        extent = config.drive.cruise_speed[1] * duration + 300.0
        network = generate_network(np.random.default_rng(network_seed), config.scene, extent)
        self.drive = plan_drive(
            network, np.random.default_rng(drive_seed), config.drive, duration, sensor.mount_height
        )
        reached = float(self.drive.arc_length(np.array([duration]))[0])
        route = self.drive.route
        samples = np.arange(0.0, reached + 5.0, 5.0)
        nearby = np.column_stack(
            [
                np.interp(samples, route.s, route.points[:, 0]),
                np.interp(samples, route.s, route.points[:, 1]),
            ]
        )
        self.world = populate(network, nearby, np.random.default_rng(world_seed), config.scene)
        self.traffic = plan_traffic(
            self.drive, np.random.default_rng(traffic_seed), config.traffic, duration
        )
        self._elevation = sensor.beam_elevations()
        self._emitter = sensor.emitter_heights()
        self._azimuth = sensor.column_azimuths()
        self._column_time = (
            sensor.column_times() if sensor.motion_distortion else np.zeros(sensor.azimuth_steps)
        )
        self._enabled = ~sensor.ego_blocked()
        self._reflectance = semantic.reflectance_table().astype(np.float64)
        static = self.world.primitives
        self._static_variation = _surface_variation(static.center)

    def __len__(self) -> int:
        return self.scans

    def stamp(self, index: int) -> float:
        """Time stamp of scan `index` (s)."""
        return index * self.config.sensor.period

    def pose(self, index: int) -> Float:
        """LiDAR pose [4, 4] in the world at scan `index`."""
        pose: Float = self.drive.poses(np.array([self.stamp(index)]))[0]
        return pose

    def _rays(self, stamp: float) -> tuple[RayBundle, Float]:
        """The sweep's rays and the per-column LiDAR poses [A, 4, 4]."""
        poses = self.drive.poses(stamp + self._column_time)
        rotation = poses[:, :3, :3]
        yaw = np.arctan2(rotation[:, 1, 0], rotation[:, 0, 0])
        pitch = -np.arcsin(np.clip(rotation[:, 2, 0], -1.0, 1.0))
        roll = np.arctan2(rotation[:, 2, 1], rotation[:, 2, 2])
        tilt = -pitch * np.cos(self._azimuth) + roll * np.sin(self._azimuth)
        rays = RayBundle(
            origin_xy=poses[:, :2, 3],
            origin_z=poses[None, :, 2, 3] + self._emitter[:, None],
            azimuth=yaw + self._azimuth,
            slope=np.tan(self._elevation + tilt[None, :]),
            time=self._column_time,
            enabled=self._enabled,
        )
        return rays, poses

    def _scene(self, stamp: float, origin: Float) -> tuple[Primitives, Float]:
        """Static primitives near `origin` plus the traffic at `stamp`, with the reflectance factor
        of each."""
        static = self.world.primitives
        reach = self.config.sensor.max_range + 10.0
        distance = np.hypot(*(static.center - origin).T) - static.bounding_radius
        (near,) = np.nonzero(distance < reach)
        moving = self.traffic.primitives(stamp, origin, reach)
        variation = np.concatenate(
            [self._static_variation[near], 0.5 + 0.08 * (moving.instance % 10)]
        )
        return Primitives.concatenate([static.take(near), moving]), variation

    def scan(self, index: int) -> SimulatedScan:
        """Simulate scan `index`."""
        if not 0 <= index < self.scans:
            raise IndexError(f"scan {index} out of range 0..{self.scans - 1}")
        sensor = self.config.sensor
        stamp = self.stamp(index)
        seed = np.random.SeedSequence(
            self._noise_seed.entropy, spawn_key=(*self._noise_seed.spawn_key, index)
        )
        rng = np.random.default_rng(seed)
        rays, poses = self._rays(stamp)
        primitives, variation = self._scene(stamp, rays.origin_xy[len(rays.azimuth) // 2])
        hits = cast(primitives, rays, sensor.max_range, rng)
        hit = surface(primitives, self.world.facades, rays, hits, sensor.max_range)

        solid = hit.primitive >= 0
        labels = np.empty(len(hit.ray), dtype=np.uint32)
        instance = np.zeros(len(hit.ray), dtype=np.uint32)
        labels[solid] = primitives.label[hit.primitive[solid]]
        instance[solid] = primitives.instance[hit.primitive[solid]]
        ground_labels, marking = self.world.network.ground_labels(hit.point[~solid, :2])
        labels[~solid] = ground_labels
        reflectance = self._reflectance[labels]
        reflectance[solid] *= variation[hit.primitive[solid]]
        ground_reflectance = reflectance[~solid]
        ground_reflectance[marking] = MARKING_REFLECTANCE
        reflectance[~solid] = ground_reflectance * (0.85 + 0.3 * rng.random(int((~solid).sum())))

        facade = primitives.facade[hit.primitive[hit.glass]]
        glass_drop = rng.random(len(facade)) < self.world.facades.glass_drop[facade]
        ranges = hit.range.copy()
        ranges[hit.glass] += self.world.facades.recess[facade] * rng.uniform(0.5, 3.0, len(facade))
        returns = detect(sensor, ranges, reflectance, hit.cos_incidence, rng)
        keep = returns.keep
        keep[np.flatnonzero(hit.glass)[glass_drop]] = False

        column = hit.ray[keep] % sensor.azimuth_steps
        beam = hit.ray[keep] // sensor.azimuth_steps
        emitter = np.column_stack([rays.origin_xy[column], rays.origin_z[beam, column]])
        world = emitter + returns.range[keep, None] * hit.direction[keep]
        local = np.einsum("ni,nij->nj", world - poses[column, :3, 3], poses[column, :3, :3])
        points = np.column_stack([local, returns.reflectance[keep]]).astype(np.float32)
        return SimulatedScan(
            stamp=stamp,
            points=points,
            labels=((instance[keep] << 16) | labels[keep]).astype(np.uint32),
            pose=self.pose(index),
        )


def write_dataset(
    out: Path,
    sequences: int,
    scans: int,
    seed: int,
    *,
    first_sequence: int = 0,
    config: SimulationConfig | None = None,
    scenes: SceneChoice | None = None,
    progress: Callable[[], None] | None = None,
) -> int:
    """Simulate `sequences` drives of `scans` scans into `out` in the KITTI layout (sequence
    folders named with two digits from `first_sequence`), each in the scene `scenes` gives it
    (default: `config`'s); calls `progress` after every scan and returns the number of points
    written."""
    config = config or SimulationConfig()
    scenes = scenes or SceneChoice()
    total = 0
    for number in range(first_sequence, first_sequence + sequences):
        simulator = SequenceSimulator(
            drive_config(config, scenes, seed, number), seed, number, scans
        )
        writer = KittiWriter(out, f"{number:02d}")
        for index in range(scans):
            scan = simulator.scan(index)
            writer.scan(index, scan.points, scan.labels)
            total += len(scan.points)
            if progress is not None:
                progress()
        times = np.array([simulator.stamp(i) for i in range(scans)])
        writer.finish(times, simulator.drive.poses(times))
    return total
