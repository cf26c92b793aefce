"""Pictures people would rather look at than read: coloured range images, bird's-eye views."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from PIL import Image, ImageDraw

__all__ = ["birds_eye", "colorize_range", "save_panels", "turbo"]

_TURBO_RED = (0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943)
_TURBO_GREEN = (0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604)
_TURBO_BLUE = (0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973)


def turbo(values: npt.NDArray[np.floating]) -> npt.NDArray[np.uint8]:
    """Google's Turbo colour map (polynomial fit) of values in [0, 1] -> uint8 RGB [..., 3]."""
    x = np.clip(values, 0.0, 1.0)[..., None]
    powers = x ** np.arange(6)
    rgb: npt.NDArray[np.float64] = np.concatenate(
        [powers @ np.array(c)[:, None] for c in (_TURBO_RED, _TURBO_GREEN, _TURBO_BLUE)], axis=-1
    )
    return (np.clip(rgb, 0.0, 1.0) * 255).astype(np.uint8)


def colorize_range(range_image: npt.NDArray[np.floating], max_range: float = 85.0) -> Image.Image:
    """Range image [H, W] as an RGB picture: near is blue, far is red, empty pixels (<= 0) black."""
    ranges = np.asarray(range_image, dtype=np.float32)
    rgb = turbo(np.sqrt(np.clip(ranges, 0.0, max_range) / max_range))
    rgb[ranges <= 0] = 0
    return Image.fromarray(rgb, mode="RGB")


def birds_eye(
    points: npt.NDArray[np.floating], extent: float = 50.0, pixels: int = 512
) -> Image.Image:
    """Top view of points (N, >=3) within +-extent metres, x up, coloured by height."""
    xyz = np.asarray(points, dtype=np.float32)[:, :3]
    scale = pixels / (2 * extent)
    rows = ((extent - xyz[:, 0]) * scale).astype(np.int64)
    cols = ((extent - xyz[:, 1]) * scale).astype(np.int64)
    inside = (rows >= 0) & (rows < pixels) & (cols >= 0) & (cols < pixels)
    canvas = np.zeros((pixels, pixels, 3), dtype=np.uint8)
    heights = (xyz[inside, 2] + 2.5) / 5.0
    canvas[rows[inside], cols[inside]] = turbo(heights)
    return Image.fromarray(canvas, mode="RGB")


def save_panels(
    path: Path, panels: Sequence[tuple[str, Image.Image]], columns: int = 1, scale_to: int = 1024
) -> Path:
    """Lay titled pictures out in a grid (each scaled to `scale_to` wide) and write a PNG."""
    titled = []
    for title, picture in panels:
        ratio = scale_to / picture.width
        resized = picture.resize(
            (scale_to, max(1, round(picture.height * ratio))), Image.Resampling.NEAREST
        )
        tile = Image.new("RGB", (resized.width, resized.height + 16), "white")
        tile.paste(resized, (0, 16))
        ImageDraw.Draw(tile).text((4, 2), title, fill="black")
        titled.append(tile)
    rows = -(-len(titled) // columns)
    cell_height = max(tile.height for tile in titled)
    sheet = Image.new("RGB", (columns * scale_to, rows * cell_height), "white")
    for number, tile in enumerate(titled):
        sheet.paste(tile, ((number % columns) * scale_to, (number // columns) * cell_height))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(path)
    return path
