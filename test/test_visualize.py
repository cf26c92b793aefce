"""Pictures: colour maps, empty pixels, layout."""

from __future__ import annotations

import numpy as np
from PIL import Image

from pcpnet_ros.visualize import (
    ROW_STRETCH,
    birds_eye,
    colorize_indexed,
    colorize_range,
    save_panels,
    turbo,
)


def test_turbo_runs_from_blue_to_red():
    low, high = turbo([0.1, 0.9]).astype(int)
    assert low[2] > low[0] + 100
    assert high[0] > high[2] + 100
    assert turbo(np.linspace(0, 1, 7)).shape == (7, 3)


def test_range_picture_blacks_out_empty_pixels_and_stretches_rows():
    ranges = np.array([[-1.0, 1.0, 80.0]], np.float32)
    picture = np.asarray(colorize_range(ranges))
    assert picture.shape == (ROW_STRETCH, 3, 3)
    assert (picture[:, 0] == 0).all()
    assert not (picture[:, 1] == picture[:, 2]).all()


def test_indexed_picture_uses_the_colour_table():
    colours = np.array([[10, 20, 30], [200, 100, 0]], np.uint8)
    picture = np.asarray(colorize_indexed(np.array([[1, -1, 0]]), colours))
    assert (picture[0, 0] == colours[1]).all()
    assert (picture[0, 1] == 0).all()
    assert (picture[0, 2] == colours[0]).all()


def test_birds_eye_puts_points_in_front_at_the_top():
    points = np.array([[40.0, 0.0, 0.0], [-40.0, 0.0, 5.0]], np.float32)
    view = np.asarray(birds_eye(points, extent=50.0, pixels=100))
    lit = np.argwhere(view.any(axis=-1))
    assert sorted(lit[:, 0].tolist()) == [10, 90]
    assert (lit[:, 1] == 50).all()


def test_panels_are_tiled_with_titles(tmp_path):
    panels = [(f"panel {i}", Image.new("RGB", (30, 10), "red")) for i in range(3)]
    path = save_panels(tmp_path / "sub" / "sheet.png", panels, columns=2)
    sheet = Image.open(path)
    assert sheet.size == (60, 2 * (10 + 18))
