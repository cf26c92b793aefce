"""Pictures people would rather look at than read: coloured range images, bird's-eye views."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
from PIL import Image, ImageDraw

__all__ = [
    "birds_eye",
    "colorize_indexed",
    "colorize_range",
    "height_colours",
    "save_panels",
    "tile",
    "turbo",
]

_TURBO_RED = (0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943)
_TURBO_GREEN = (0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604)
_TURBO_BLUE = (0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973)
ROW_STRETCH = 4
"""Range images are drawn this many times taller than their rows, so 64 rows stay readable."""
TITLE_HEIGHT = 18


def turbo(values: npt.ArrayLike) -> npt.NDArray[np.uint8]:
    """Google's Turbo colour map (polynomial fit) of values in [0, 1] -> uint8 RGB [..., 3]."""
    x = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)[..., None]
    powers = x ** np.arange(6)
    rgb: npt.NDArray[np.float64] = np.concatenate(
        [powers @ np.array(c)[:, None] for c in (_TURBO_RED, _TURBO_GREEN, _TURBO_BLUE)], axis=-1
    )
    return (np.clip(rgb, 0.0, 1.0) * 255).astype(np.uint8)


def _stretched(rgb: npt.NDArray[np.uint8]) -> Image.Image:
    return Image.fromarray(np.repeat(rgb, ROW_STRETCH, axis=0), mode="RGB")


def colorize_range(range_image: npt.ArrayLike, max_range: float = 80.0) -> Image.Image:
    """Range image [H, W] as a picture: colour by log range from 1 m (blue) to `max_range` (red),
    empty pixels (<= 0) black, rows stretched to stay readable."""
    ranges = np.asarray(range_image, dtype=np.float64)
    rgb = turbo(np.log(np.clip(ranges, 1.0, max_range)) / np.log(max_range))
    rgb[ranges <= 0] = 0
    return _stretched(rgb)


def colorize_indexed(
    index_image: npt.NDArray[np.integer], colours: npt.NDArray[np.uint8]
) -> Image.Image:
    """Image [H, W] of indices into a colour table [K, 3] (e.g. labels), negative = black."""
    index = np.asarray(index_image)
    rgb = np.zeros((*index.shape, 3), dtype=np.uint8)
    valid = index >= 0
    rgb[valid] = colours[np.minimum(index[valid], len(colours) - 1)]
    return _stretched(rgb)


def height_colours(
    points: npt.ArrayLike, low: float = -2.0, high: float = 3.0
) -> npt.NDArray[np.uint8]:
    """Turbo colours [N, 3] of points (N, >=3) by height z between `low` and `high` metres."""
    z = np.asarray(points, dtype=np.float64)[:, 2]
    return turbo((z - low) / (high - low))


def birds_eye(
    points: npt.ArrayLike,
    colours: npt.NDArray[np.uint8] | None = None,
    extent: float = 50.0,
    pixels: int = 800,
) -> Image.Image:
    """Top view of the square +-extent metres around the sensor (x up, y left) on black; points
    coloured by `colours` [N, 3] (default: by height), higher points drawn over lower ones."""
    xyz = np.asarray(points, dtype=np.float32)[:, :3]
    colours = height_colours(xyz) if colours is None else colours
    scale = pixels / (2 * extent)
    rows = np.floor((extent - xyz[:, 0]) * scale).astype(np.intp)
    cols = np.floor((extent - xyz[:, 1]) * scale).astype(np.intp)
    inside = (rows >= 0) & (rows < pixels) & (cols >= 0) & (cols < pixels)
    order = np.argsort(xyz[inside, 2], kind="stable")
    canvas = np.zeros((pixels, pixels, 3), dtype=np.uint8)
    canvas[rows[inside][order], cols[inside][order]] = colours[inside][order]
    return Image.fromarray(canvas, mode="RGB")


def tile(panels: Sequence[tuple[str, Image.Image]], columns: int = 1) -> Image.Image:
    """Titled pictures laid out in a grid, `columns` wide, each cell as large as the largest."""
    if not panels:
        raise ValueError("tile needs at least one picture")
    cell_width = max(picture.width for _, picture in panels)
    cell_height = max(picture.height for _, picture in panels) + TITLE_HEIGHT
    rows = -(-len(panels) // columns)
    sheet = Image.new("RGB", (columns * cell_width, rows * cell_height), "white")
    draw = ImageDraw.Draw(sheet)
    for number, (title, picture) in enumerate(panels):
        left, top = (number % columns) * cell_width, (number // columns) * cell_height
        sheet.paste(picture, (left, top + TITLE_HEIGHT))
        draw.text((left + 4, top + 3), title, fill="black")
    return sheet


def save_panels(path: Path, panels: Sequence[tuple[str, Image.Image]], columns: int = 1) -> Path:
    """Write `tile(panels, columns)` as a PNG (creating its folder) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tile(panels, columns).save(path)
    return path
