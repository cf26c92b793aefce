"""`demo`, the README's main job: simulate, bag, node, replay, score against the baselines.

The node shares the CPU with the replay and the scoring, so it may drop windows while busy: the
tests assert what holds however busy the machine is (the demo's numbers add up, every window the
node published is scored beside the baselines on the same windows, none twice, none unmatched).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from PIL import Image

from pcpnet_ros.cli import demo
from pcpnet_ros.evaluation.methods import BASELINES
from pcpnet_ros.sources import open_source

PAST, FUTURE = 5, 5


def _stamps(spec: Path) -> list[int]:
    """The scan stamps of the source the demo played."""
    with open_source(str(spec)) as source:
        return [scan.stamp_ns for scan in source]


def _assert_consistent(record: dict[str, Any], scans: int, stamps: list[int]) -> None:
    """The node's windows add up to the source's, came back once each and whole, and exactly the
    published windows with true future scans were scored (`stamps`: the source's scan stamps)."""
    assert record["scans"] == scans and record["windows"] == scans - PAST + 1
    formed = record["windows_predicted"] + record["windows_dropped"] + record["windows_failed"]
    assert formed + record["windows_not_formed"] == record["windows"]
    assert record["scans_received"] <= scans
    if record["scans_received"] == scans:  # every scan arrived: every window was formed
        assert record["windows_not_formed"] == 0 and record["scans_lost"] == 0
    assert record["windows_failed"] == 0
    assert record["repeated"] == [] and record["unmatched"] == []
    assert len(record["complete"]) + len(record["incomplete"]) == record["windows_predicted"]
    window_lasts = stamps[PAST - 1 :]
    assert set(record["complete"]) <= set(window_lasts)
    scorable = stamps[PAST - 1 : scans - FUTURE]
    assert record["scored"] == [s for s in scorable if s in record["complete"]]
    assert record["missed"] == [s for s in scorable if s not in record["complete"]]
    assert stamps[PAST - 1] in record["scored"]  # the first window reaches an idle node


def test_demo_scores_the_node_on_a_simulated_drive(
    fast_model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    # 11 scans: two windows with true future scans, the second predicted only if the node was
    # done with the first in time
    assert demo.main(["--out", str(tmp_path), "--scans", "11", "--model", str(fast_model)]) == 0
    output = capsys.readouterr().out
    record = json.loads((tmp_path / "live.json").read_text())
    _assert_consistent(record, 11, _stamps(tmp_path / "drive_bag"))
    scored = len(record["scored"])
    assert "the source's 11 scans hold 7 windows of consecutive scans" in output
    assert (
        f"the node predicted {record['windows_predicted']} windows and dropped "
        f"{record['windows_dropped']} while busy" in output
    )
    assert f"scored the node on the {scored} of its windows with true future scans" in output
    published = record["diagnostics"]["odometry_published"]  # a KISS-ICP pose per scan
    assert 0 < int(published) <= record["scans_received"]
    assert f"its ego-motion: kiss_icp ({published} poses published on pcpnet/odometry" in output
    assert len(list((tmp_path / "drive" / "sequences" / "00" / "velodyne").glob("*.bin"))) == 11
    assert (tmp_path / "drive_bag" / "metadata.yaml").is_file()
    header = next(line for line in output.splitlines() if line.startswith("| Metric"))
    assert header.endswith(
        "| Node (live) | Repeat last | Constant velocity | Rigid world | Moving world |"
    )
    chamfer = next(line for line in output.splitlines() if line.startswith("| Chamfer"))
    assert len(re.findall(r"\d+\.\d{4}", chamfer)) == 5  # the node's predictions are not empty
    assert "Rigid world (a learned model is worth shipping only where it beats it" in output
    movers = output.split("## Moving objects", 1)[1]  # the bag keeps the drive's labels
    assert header in movers  # the same columns as Table I
    mover_chamfer = next(line for line in movers.splitlines() if line.startswith("| Mover Ch"))
    assert len(re.findall(r"\d+\.\d{4}", mover_chamfer)) == 5
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["methods"] == ["node", *BASELINES]
    assert len(metrics["windows"]) == scored
    for picture in tmp_path.glob("*.png"):
        assert Image.open(picture).width > 100
    assert {p.name for p in tmp_path.glob("*.png")} >= {"chamfer_per_step.png"}


def test_demo_takes_a_kitti_folder_and_says_when_the_model_is_a_placeholder(
    kitti_sample_dir: Path,
    placeholder_model: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
):
    sample = kitti_sample_dir
    arguments = [str(sample), "--out", str(tmp_path), "--model", str(placeholder_model)]
    assert demo.main(arguments) == 0
    output = capsys.readouterr().out
    record = json.loads((tmp_path / "live.json").read_text())
    _assert_consistent(record, 10, _stamps(sample))
    assert "scored the node on the 1 of its windows" in output
    assert "UNTRAINED placeholder" in output
    assert (tmp_path / "metrics.md").is_file()


def test_demo_refuses_too_short_a_drive(capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit):
        demo.main(["--scans", "9"])
    assert "at least 10" in capsys.readouterr().err
