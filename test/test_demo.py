"""`demo`, the README's main job: simulate, predict over DDS, compare, draw."""

from __future__ import annotations

from pathlib import Path

import pytest
from PIL import Image

from pcpnet_ros.cli import demo


def test_demo_predicts_a_simulated_drive_and_draws_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
):
    assert demo.main(["--out", str(tmp_path), "--scans", "10"]) == 0
    output = capsys.readouterr().out
    assert "predictor: 6 windows predicted, 0 dropped, 0 scans rejected" in output
    assert "UNTRAINED placeholder" in output
    rows = [line for line in output.splitlines() if line.startswith(" 0-4 ")]
    assert len(rows) == 1  # the one window whose five next scans exist
    assert len(sorted((tmp_path / "drive" / "sequences" / "00" / "velodyne").glob("*.bin"))) == 10
    picture = Image.open(tmp_path / "prediction.png")
    assert picture.width == 2048
    assert picture.height > 15 * 64  # five past scans, five predicted and five true steps


def test_demo_refuses_too_short_a_drive(capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit):
        demo.main(["--scans", "9"])
    assert "at least 10" in capsys.readouterr().err
