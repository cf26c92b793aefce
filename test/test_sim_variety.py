"""Scene variety of the simulator: knobs, presets, `vary`, their spec keys and CLI options, and the
per-drive spread of the realism report; the default scene stays exactly the sample's."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from pcpnet_ros import labels as semantic
from pcpnet_ros.cli import simulate
from pcpnet_ros.evaluation import realism
from pcpnet_ros.sim.scenes import KNOBS, SCENES, VARY_RANGES, Scene, SceneChoice, varied
from pcpnet_ros.sim.simulator import SequenceSimulator, SimulationConfig, drive_config
from pcpnet_ros.sim.streets import SceneConfig
from pcpnet_ros.sim.traffic import TrafficConfig
from pcpnet_ros.sources import SourceError, open_source
from pcpnet_ros.sources.simulated import SimulatedSource


def _world_labels(choice: SceneChoice, seed: int = 1, sequence: int = 0) -> set[int]:
    """Labels of the static primitives of a 3 s drive in the scene `choice` gives it."""
    config = drive_config(SimulationConfig(), choice, seed, sequence)
    return set(SequenceSimulator(config, seed, sequence, 30).world.primitives.label.tolist())


def _ranges(spec: str, indices: tuple[int, ...]) -> np.ndarray:
    """Ranges of the points of scans `indices` of the simulated drive `spec`, concatenated."""
    with open_source(spec) as source:
        points = [source.scan(index).points for index in indices]
    return np.linalg.norm(np.concatenate(points)[:, :3], axis=1)


def test_sample_preset_is_the_default() -> None:
    assert SCENES["sample"] == Scene()
    assert Scene().configs(SceneConfig(), TrafficConfig()) == (SceneConfig(), TrafficConfig())
    config = SimulationConfig()
    assert drive_config(config, SceneChoice(), 1, 0) is config
    assert SceneChoice.create(None, False, {knob.name: None for knob in KNOBS}).is_default


def test_default_world_is_unchanged() -> None:
    """The counts drawn before the scene knobs existed (seed 1, drive 0, 40 scans)."""
    simulator = SequenceSimulator(SimulationConfig(), 1, 0, 40)
    assert len(simulator.world.primitives.label) == 3545


def test_default_spec_equals_the_explicit_sample_scene() -> None:
    """No scene keys, scene=sample and every knob set to its sample value give the same arrays
    (the last through the knob mapping, not the default shortcut)."""
    knobs = ",".join(f"{knob.name}={getattr(Scene(), knob.name)!r}" for knob in KNOBS)
    specs = ["sim:seed=3,scans=1", "sim:seed=3,scans=1,scene=sample", f"sim:seed=3,scans=1,{knobs}"]
    scans = []
    for spec in specs:
        with open_source(spec) as source:
            scans.append(source.scan(0))
    for scan in scans[1:]:
        np.testing.assert_array_equal(scan.points, scans[0].points)
        assert scan.labels is not None and scans[0].labels is not None
        np.testing.assert_array_equal(scan.labels, scans[0].labels)


def test_lined_streets_are_nearer_than_open_roads() -> None:
    lined = np.concatenate([_ranges(f"sim:seed={s},scans=20,scene=lined", (0, 19)) for s in (0, 1)])
    wide = np.concatenate([_ranges(f"sim:seed={s},scans=20,scene=open", (0, 19)) for s in (0, 1)])
    assert (lined < 5.0).mean() > 1.5 * (wide < 5.0).mean()
    assert (lined >= 20.0).mean() < 0.6 * (wide >= 20.0).mean()


def test_no_parked_cars_at_density_zero() -> None:
    quiet = SceneChoice(overrides=(("parked_cars", 0.0), ("traffic", 0.0)))
    assert semantic.CAR not in _world_labels(quiet)
    assert semantic.CAR in _world_labels(SceneChoice("lined"))
    with open_source("sim:seed=1,scans=1,parked_cars=0,traffic=0") as source:
        labels = source.scan(0).labels
    assert labels is not None
    classes = set((labels & 0xFFFF).tolist())
    assert not classes & {semantic.CAR, semantic.MOVING_CAR}
    assert semantic.ROAD in classes


def test_vegetation_and_clutter_can_be_removed() -> None:
    bare = SceneChoice(overrides=(("vegetation", 0.0), ("clutter", 0.0)))
    labels = _world_labels(bare)
    assert not labels & {semantic.VEGETATION, semantic.TRUNK, semantic.POLE, semantic.PERSON}
    assert not labels & {semantic.TRAFFIC_SIGN, semantic.BICYCLE}
    green = _world_labels(SceneChoice("green"))
    assert {semantic.VEGETATION, semantic.TRUNK, semantic.POLE} <= green


def test_front_hedges_put_vegetation_between_sidewalk_and_facade() -> None:
    counts = {}
    for share in (0.0, 0.8):
        with open_source(f"sim:seed=3,scans=1,urban=0.9,vegetation=0,front_hedges={share}") as s:
            scan = s.scan(0)
        assert scan.labels is not None
        classes = scan.labels & 0xFFFF
        counts[share] = int(np.count_nonzero(classes == semantic.VEGETATION))
        if share:  # the hedges stand in front of buildings: nearer than the facades behind
            near = np.linalg.norm(scan.points[:, :2], axis=1)
            hedge = near[classes == semantic.VEGETATION]
            assert np.median(hedge) < np.median(near[classes == semantic.BUILDING])
    assert counts[0.0] == 0 and counts[0.8] > 1000


def test_narrowest_sidewalks_still_carry_people() -> None:
    # sidewalks drawn down to 0 m wide (knob 1.0, spread 1 m) once crashed the people's draw
    narrow = SceneChoice(overrides=(("sidewalk", 1.0), ("clutter", 2.0)))
    assert all(semantic.PERSON in _world_labels(narrow, seed) for seed in range(4))


def test_presets_and_knobs_set_the_configs() -> None:
    scene, traffic = SCENES["lined"].configs(SceneConfig(), TrafficConfig())
    assert scene.parked_car_probability == 0.9 and scene.main_road_probability == 0.0
    assert scene.lane_width == (2.65, 3.15) and scene.bike_lane_probability == 0.0
    busy = SCENES["busy"].configs(SceneConfig(), TrafficConfig())[1]
    assert busy.oncoming_rate > 3 * TrafficConfig().oncoming_rate > 3 * traffic.oncoming_rate / 2
    choice = SceneChoice("lined", overrides=(("parked_cars", 0.3),))
    assert choice.scene(0, 0) == dataclasses.replace(SCENES["lined"], parked_cars=0.3)


def test_varied_drives_differ_and_reproduce() -> None:
    scenes = [varied(4, sequence) for sequence in range(8)]
    assert len(set(scenes)) == 8
    assert scenes[2] == varied(4, 2) and varied(5, 2) != scenes[2]
    for knob in KNOBS:
        values = [getattr(scene, knob.name) for scene in scenes]
        if knob.name not in VARY_RANGES:  # added later: kept, so varied drives stay the same
            assert set(values) == {getattr(Scene(), knob.name)}
            continue
        low, high = VARY_RANGES[knob.name]
        assert low <= min(values) < max(values) <= high
    assert min(s.parked_cars for s in scenes) < 0.25 and max(s.parked_cars for s in scenes) > 0.75
    override = SceneChoice(vary=True, overrides=(("traffic", 0.0),))
    assert override.scene(4, 3) == dataclasses.replace(scenes[3], traffic=0.0)
    first, again = (SimulatedSource.from_spec("sim:seed=4,scans=1,vary=1") for _ in range(2))
    np.testing.assert_array_equal(first.scan(0).points, again.scan(0).points)
    other = SimulatedSource.from_spec("sim:seed=4,scans=1,sequence=1,vary=1")
    assert other.simulator.config.scene != first.simulator.config.scene


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("sim:scene=lined,vary=1", "exclude each other"),
        ("sim:scene=sample,vary=1", "exclude each other"),
        ("sim:scene=downtown", "unknown scene"),
        ("sim:vary=yes", "vary must be 0 or 1"),
        ("sim:parked_cars=1.5", "parked_cars must be between 0 and 1"),
        ("sim:lane_width=wide", "lane_width must be a number"),
        ("sim:trees=2", "KNOB in"),
        ("sim:seed=1,seed=2", "seed given twice"),
    ],
)
def test_bad_scene_specs(spec: str, message: str) -> None:
    with pytest.raises(SourceError, match="simulated drive") as error:
        SimulatedSource.from_spec(spec)
    assert message in str(error.value) and "\n" not in str(error.value)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--parked-cars", "2"], "argument --parked-cars: parked_cars must be between 0 and 1"),
        (["--lane-width", "abc"], "argument --lane-width: expected a number, got 'abc'"),
        (["--vegetation", "-1"], "vegetation must be between 0 and 4, got -1"),
        (["--traffic", "inf"], "traffic must be between 0 and 5, got inf"),
        (["--scene", "downtown"], "argument --scene: invalid choice"),
        (["--scene", "lined", "--vary"], "argument --vary: not allowed with argument --scene"),
    ],
)
def test_cli_rejects_bad_scene_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], options: list[str], message: str
) -> None:
    argv = ["--out", str(tmp_path), "--sequences", "1", "--scans", "1", "--seed", "0", *options]
    with pytest.raises(SystemExit) as exit_info:
        simulate.main(argv)
    assert exit_info.value.code == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(errors) == 1 and errors[0].startswith("simulate: error: ") and message in errors[0]


def test_cli_writes_varied_drives_and_reads_them_per_drive(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "kitti"
    argv = ["--out", str(out), "--sequences", "2", "--scans", "1", "--seed", "6", "--vary"]
    assert simulate.main([*argv, "--sidewalk", "2"]) == 0
    printed = capsys.readouterr().out
    for sequence in (0, 1):
        expected = dataclasses.replace(varied(6, sequence), sidewalk=2.0).describe()
        assert f"scene of {sequence:02d}: {expected}" in printed
    drives = realism.read_drives(out)
    assert [name for name, _ in drives] == ["00", "01"]
    with SimulatedSource.from_spec("sim:seed=6,scans=1,sequence=1,vary=1,sidewalk=2") as source:
        np.testing.assert_array_equal(drives[1][1][0], source.scan(0).points)


def test_spread_table_lists_drives_and_their_range() -> None:
    def statistics(points: float, near: float) -> realism.ScanStatistics:
        histogram = np.array([near, 0.5 - near, 0.3, 0.15, 0.05])
        return realism.ScanStatistics(points, 0.7, histogram, np.full(64, 0.5))

    drives = [("00", statistics(100_000, 0.05)), ("01", statistics(120_000, 0.2))]
    drives.append(("02", statistics(110_000, 0.1)))
    table = realism.format_spread(drives, statistics(123_000, 0.07)).splitlines()
    rows = {line.split()[0]: line.split()[1:] for line in table[2:]}
    assert list(rows) == ["00", "01", "02", "min", "median", "max", "real"]
    assert [rows[name][2] for name in ("min", "median", "max", "real")] == [
        "0.050",
        "0.100",
        "0.200",
        "0.070",
    ]
    assert rows["max"][0] == "120.0" and len(rows["real"]) == 2 + 5 + 8
