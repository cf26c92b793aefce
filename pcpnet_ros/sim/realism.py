"""Realism check: statistics of simulated scans against real KITTI scans, and pictures of both.

Statistics per scan, averaged over the scans of each side: points per scan, the fraction of the
64 x 2048 range image's pixels that hold a point after PCPNet's projection, the fraction of points
in each of five range bins, and the fill of each of the 64 image rows. Each simulated value must
be within a factor of 1.5 of the real one; for row fill (which is near 0 in the last real rows) the
ratio is taken after flooring both values at 0.05, so rows that are almost empty in both agree.
Pictures: range images (colour by range) and bird's-eye views (colour by height, and the simulated
scan also by label), simulated and real side by side, written as PNG.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
from PIL import Image, ImageDraw

from pcpnet_ros.range_image import KITTI_HDL64, project
from pcpnet_ros.sim.labels import colour_table

__all__ = [
    "RANGE_BINS",
    "ROW_FLOOR",
    "TOLERANCE",
    "Comparison",
    "RealismReport",
    "ScanStatistics",
    "check",
    "compare",
    "format_table",
    "mean_statistics",
    "read_scans",
    "scan_statistics",
    "write_pictures",
]

RANGE_BINS = (0.0, 5.0, 10.0, 20.0, 40.0, 1000.0)
"""Edges (m) of the range histogram."""
ROW_FLOOR = 0.05
"""Row fills are floored at this before their ratio is taken."""
TOLERANCE = 1.5
"""Largest allowed ratio between a simulated and a real statistic (either way)."""

Float = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ScanStatistics:
    """Statistics of one scan, or means over scans."""

    points: float
    valid_fraction: float
    range_histogram: Float
    row_fill: Float


def scan_statistics(points: npt.NDArray[np.float32]) -> ScanStatistics:
    """Statistics of one scan (points [N, >=3])."""
    projection = project(points, KITTI_HDL64)
    ranges = np.linalg.norm(points[:, :3].astype(np.float64), axis=1)
    histogram = np.histogram(ranges, bins=RANGE_BINS)[0] / max(len(ranges), 1)
    return ScanStatistics(
        points=float(len(points)),
        valid_fraction=float(projection.valid.mean()),
        range_histogram=histogram.astype(np.float64),
        row_fill=projection.valid.mean(axis=1).astype(np.float64),
    )


def mean_statistics(statistics: Sequence[ScanStatistics]) -> ScanStatistics:
    """Mean of per-scan statistics."""
    if not statistics:
        raise ValueError("no scans to average")
    return ScanStatistics(
        points=float(np.mean([s.points for s in statistics])),
        valid_fraction=float(np.mean([s.valid_fraction for s in statistics])),
        range_histogram=np.mean([s.range_histogram for s in statistics], axis=0),
        row_fill=np.mean([s.row_fill for s in statistics], axis=0),
    )


@dataclass(frozen=True)
class Comparison:
    """One statistic, simulated against real, with its ratio and verdict."""

    name: str
    simulated: float
    real: float
    ratio: float

    @property
    def ok(self) -> bool:
        """Whether the ratio is within TOLERANCE either way."""
        return 1.0 / TOLERANCE <= self.ratio <= TOLERANCE


def _ratio(simulated: float, real: float, floor: float = 0.0) -> float:
    low = max(real, floor)
    return max(simulated, floor) / low if low > 0 else float("inf")


def compare(simulated: ScanStatistics, real: ScanStatistics) -> list[Comparison]:
    """All comparisons: points, valid fraction, the range bins, then the 64 row fills."""
    rows = [
        Comparison(
            "points per scan", simulated.points, real.points, _ratio(simulated.points, real.points)
        ),
        Comparison(
            "valid pixel fraction",
            simulated.valid_fraction,
            real.valid_fraction,
            _ratio(simulated.valid_fraction, real.valid_fraction),
        ),
    ]
    for index, (sim_bin, real_bin) in enumerate(
        zip(simulated.range_histogram, real.range_histogram, strict=True)
    ):
        low, high = RANGE_BINS[index], RANGE_BINS[index + 1]
        label = f"range {low:g}-{high:g} m" if high < RANGE_BINS[-1] else f"range >= {low:g} m"
        rows.append(
            Comparison(
                f"{label} (fraction)", float(sim_bin), float(real_bin), _ratio(sim_bin, real_bin)
            )
        )
    for row, (sim_fill, real_fill) in enumerate(
        zip(simulated.row_fill, real.row_fill, strict=True)
    ):
        rows.append(
            Comparison(
                f"row {row} fill",
                float(sim_fill),
                float(real_fill),
                _ratio(sim_fill, real_fill, ROW_FLOOR),
            )
        )
    return rows


def format_table(comparisons: Sequence[Comparison], simulated_scans: int, real_scans: int) -> str:
    """The comparison as a text table: the scalar statistics one per line, the row fills in
    bands of eight rows (worst ratio of the band), then a verdict line."""
    lines = [
        f"Realism check: {simulated_scans} simulated vs {real_scans} real scans "
        f"(each within a factor of {TOLERANCE:g})",
        f"{'statistic':<28} {'simulated':>12} {'real':>12} {'ratio':>7}  verdict",
    ]
    scalars = [c for c in comparisons if not c.name.startswith("row ")]
    rows = [c for c in comparisons if c.name.startswith("row ")]
    for c in scalars:
        number = "{:>12.0f}" if c.real > 10 else "{:>12.3f}"
        lines.append(
            f"{c.name:<28} {number.format(c.simulated)} {number.format(c.real)} {c.ratio:>7.2f}  "
            f"{'ok' if c.ok else 'FAIL'}"
        )
    for start in range(0, len(rows), 8):
        band = rows[start : start + 8]
        worst = max(band, key=lambda c: max(c.ratio, 1.0 / c.ratio))
        name = f"row fill, rows {start}-{start + len(band) - 1}"
        sim_mean = np.mean([c.simulated for c in band])
        real_mean = np.mean([c.real for c in band])
        verdict = "ok" if all(c.ok for c in band) else "FAIL"
        lines.append(
            f"{name:<28} {sim_mean:>12.3f} {real_mean:>12.3f} {worst.ratio:>7.2f}  {verdict} "
            f"(worst {worst.name.split(' fill')[0]})"
        )
    failed = [c.name for c in comparisons if not c.ok]
    lines.append(
        "verdict: all within tolerance" if not failed else f"verdict: FAIL ({', '.join(failed)})"
    )
    return "\n".join(lines)


def read_scans(root: Path, limit: int | None = None) -> list[npt.NDArray[np.float32]]:
    """Point clouds [N, 4] of the velodyne/*.bin files of all sequences under `root` (the KITTI
    Odometry layout), in name order, at most `limit`."""
    files = sorted((root / "sequences").glob("*/velodyne/*.bin"))
    if not files:
        raise FileNotFoundError(f"{root}: no sequences/*/velodyne/*.bin scans")
    return [np.fromfile(path, dtype=np.float32).reshape(-1, 4) for path in files[:limit]]


_TURBO = np.array(
    [
        [48, 18, 59],
        [70, 107, 227],
        [40, 187, 236],
        [50, 241, 152],
        [164, 252, 60],
        [238, 206, 58],
        [251, 128, 34],
        [208, 47, 5],
        [122, 4, 3],
    ],
    dtype=np.float64,
)


def _colour_map(values: Float) -> npt.NDArray[np.uint8]:
    """Values in [0, 1] to RGB along a rainbow from dark blue to dark red."""
    position = np.clip(values, 0.0, 1.0) * (len(_TURBO) - 1)
    anchors = np.arange(len(_TURBO))
    return np.stack([np.interp(position, anchors, _TURBO[:, c]) for c in range(3)], axis=-1).astype(
        np.uint8
    )


def _range_picture(points: npt.NDArray[np.float32]) -> Image.Image:
    """Range image of a scan, 4 x taller than the 64 rows, colour by log range, black empty."""
    ranges = project(points, KITTI_HDL64).range
    colour = _colour_map(np.log(np.maximum(ranges, 1.0)) / np.log(80.0))
    colour[ranges < 0] = 0
    image = Image.fromarray(colour)
    return image.resize((image.width, image.height * 4), Image.Resampling.NEAREST)


def _label_picture(points: npt.NDArray[np.float32], labels: npt.NDArray[np.uint32]) -> Image.Image:
    """Range image coloured by SemanticKITTI label."""
    projection = project(points, KITTI_HDL64)
    semantic = (labels & 0xFFFF).astype(np.intp)
    colours = colour_table()
    image = np.zeros((*projection.index.shape, 3), dtype=np.uint8)
    valid = projection.valid
    image[valid] = colours[np.minimum(semantic[projection.index[valid]], len(colours) - 1)]
    picture = Image.fromarray(image)
    return picture.resize((picture.width, picture.height * 4), Image.Resampling.NEAREST)


def _birds_eye(
    points: npt.NDArray[np.float32],
    colours: npt.NDArray[np.uint8],
    extent: float = 50.0,
    size: int = 800,
) -> Image.Image:
    """Top view of the square +-extent m around the sensor (x up, y left), black background."""
    scale = size / (2 * extent)
    column = np.floor((extent - points[:, 1]) * scale).astype(np.intp)
    row = np.floor((extent - points[:, 0]) * scale).astype(np.intp)
    inside = (row >= 0) & (row < size) & (column >= 0) & (column < size)
    order = np.argsort(points[inside, 2])  # higher points drawn last
    image = np.zeros((size, size, 3), dtype=np.uint8)
    image[row[inside][order], column[inside][order]] = colours[inside][order]
    return Image.fromarray(image)


def _titled(image: Image.Image, title: str) -> Image.Image:
    canvas = Image.new("RGB", (image.width, image.height + 18), (255, 255, 255))
    canvas.paste(image, (0, 18))
    ImageDraw.Draw(canvas).text((4, 3), title, fill=(0, 0, 0))
    return canvas


def _stack(images: Sequence[Image.Image], horizontal: bool) -> Image.Image:
    width = sum(i.width for i in images) if horizontal else max(i.width for i in images)
    height = max(i.height for i in images) if horizontal else sum(i.height for i in images)
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    offset = 0
    for image in images:
        canvas.paste(image, (offset, 0) if horizontal else (0, offset))
        offset += image.width if horizontal else image.height
    return canvas


def write_pictures(
    simulated: npt.NDArray[np.float32],
    simulated_labels: npt.NDArray[np.uint32],
    real: npt.NDArray[np.float32],
    folder: Path,
) -> list[Path]:
    """range_images.png (simulated by range and by label, real by range, stacked) and
    birds_eye.png (simulated by height, simulated by label, real by height, side by side)."""
    folder.mkdir(parents=True, exist_ok=True)
    ranges = _stack(
        [
            _titled(_range_picture(simulated), "simulated: range (log, 1-80 m)"),
            _titled(_label_picture(simulated, simulated_labels), "simulated: SemanticKITTI label"),
            _titled(_range_picture(real), "real KITTI: range (log, 1-80 m)"),
        ],
        horizontal=False,
    )

    def height(points: npt.NDArray[np.float32]) -> npt.NDArray[np.uint8]:
        return _colour_map((points[:, 2].astype(np.float64) + 2.0) / 5.0)

    label_colours = colour_table()[np.minimum(simulated_labels & 0xFFFF, 259).astype(np.intp)]
    birds = _stack(
        [
            _titled(
                _birds_eye(simulated, height(simulated)), "simulated: height -2 to 3 m, 100 x 100 m"
            ),
            _titled(_birds_eye(simulated, label_colours), "simulated: label"),
            _titled(_birds_eye(real, height(real)), "real KITTI: height -2 to 3 m"),
        ],
        horizontal=True,
    )
    paths = [folder / "range_images.png", folder / "birds_eye.png"]
    ranges.save(paths[0])
    birds.save(paths[1])
    return paths


@dataclass(frozen=True)
class RealismReport:
    """Outcome of `check`: the comparisons, the printed table and the files written."""

    comparisons: list[Comparison]
    table: str
    files: list[Path]

    @property
    def ok(self) -> bool:
        """Whether every statistic is within tolerance."""
        return all(c.ok for c in self.comparisons)


def check(
    simulated_root: Path, real_root: Path, report_dir: Path, limit: int = 50
) -> RealismReport:
    """Compare up to `limit` scans of the simulated KITTI folder with the real one; write
    realism.txt and the pictures (a simulated scan from the middle of the first sequence, the
    first real scan) into `report_dir`."""
    simulated = read_scans(simulated_root)
    step = max(1, len(simulated) // limit)
    simulated = simulated[::step][:limit]
    real = read_scans(real_root, limit)
    comparisons = compare(
        mean_statistics([scan_statistics(s) for s in simulated]),
        mean_statistics([scan_statistics(r) for r in real]),
    )
    table = format_table(comparisons, len(simulated), len(real))
    scan_files = sorted((simulated_root / "sequences").glob("*/velodyne/*.bin"))
    first_sequence = [p for p in scan_files if p.parent == scan_files[0].parent]
    picture_scan = first_sequence[len(first_sequence) // 2]
    label_file = picture_scan.parent.parent / "labels" / f"{picture_scan.stem}.label"
    points = np.fromfile(picture_scan, dtype=np.float32).reshape(-1, 4)
    labels = (
        np.fromfile(label_file, dtype=np.uint32)
        if label_file.is_file()
        else np.zeros(len(points), np.uint32)
    )
    files = write_pictures(points, labels, real[0], report_dir)
    text = report_dir / "realism.txt"
    text.write_text(table + "\n")
    return RealismReport(comparisons=comparisons, table=table, files=[text, *files])
