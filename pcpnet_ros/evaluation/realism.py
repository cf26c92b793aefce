"""Realism check: statistics of simulated scans against real KITTI scans, and pictures of both.

Statistics per scan, averaged over the scans of each side: points per scan, the fraction of the
64 x 2048 range image's pixels that hold a point after PCPNet's projection, the fraction of points
in each of five range bins, and the fill of each of the 64 image rows. Each simulated value must
be within a factor of 1.5 of the real one; for row fill (which is near 0 in the last real rows) the
ratio is taken after flooring both values at 0.05, so rows that are almost empty in both agree.
The spread table shows the same statistics per drive (mean over its scans), their minimum, median
and maximum over the drives and the real value, since a mean can hide drives unlike any street.
Pictures: range images (colour by range) and bird's-eye views (colour by height, and the simulated
scan also by label), simulated and real side by side, written as PNG.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from pcpnet_ros.labels import colour_table
from pcpnet_ros.range_image import KITTI_HDL64, project
from pcpnet_ros.sources import ScanSource, open_source
from pcpnet_ros.sources.kitti import KittiSequence
from pcpnet_ros.visualize import birds_eye, colorize_indexed, colorize_range, save_panels

__all__ = [
    "RANGE_BINS",
    "ROW_FLOOR",
    "TOLERANCE",
    "Comparison",
    "RealismReport",
    "ScanStatistics",
    "check",
    "compare",
    "format_spread",
    "format_table",
    "mean_statistics",
    "open_all",
    "read_drives",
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


def open_all(spec: Path | str) -> list[ScanSource]:
    """Each sequence of a KITTI dataset root, in name order; else the one source of `spec` (a bag,
    a sequence folder or a simulated drive, see open_source)."""
    names = KittiSequence.sequences(spec)
    return [KittiSequence(spec, name) for name in names] if names else [open_source(spec)]


def read_drives(
    spec: Path | str, limit: int | None = None, *, spread: bool = False
) -> list[tuple[str, list[npt.NDArray[np.float32]]]]:
    """The scans `read_scans` picks, grouped by drive: (drive name, its point clouds) for each
    drive with at least one picked scan, in order."""
    sources = open_all(spec)
    try:
        chosen = [
            (number, index) for number, source in enumerate(sources) for index in range(len(source))
        ]
        if limit is not None:
            chosen = chosen[:: max(1, len(chosen) // limit) if spread else 1][:limit]
        drives: list[tuple[str, list[npt.NDArray[np.float32]]]] = []
        for number, source in enumerate(sources):
            scans = [source.scan(index).points for picked, index in chosen if picked == number]
            if scans:
                name = source.sequence if isinstance(source, KittiSequence) else str(source)
                drives.append((name, scans))
        return drives
    finally:
        for source in sources:
            source.close()


def read_scans(
    spec: Path | str, limit: int | None = None, *, spread: bool = False
) -> list[npt.NDArray[np.float32]]:
    """Point clouds [N, >=3] of up to `limit` scans of `spec` (see open_all) in order: the first
    ones, or with `spread` every k-th scan, so that they span all of them."""
    return [scan for _, scans in read_drives(spec, limit, spread=spread) for scan in scans]


def _spread_columns(statistics: ScanStatistics) -> list[float]:
    """The spread table's values: points (thousands), valid fraction, range bins, row-fill
    bands of eight rows."""
    bands = statistics.row_fill.reshape(-1, 8).mean(axis=1)
    return [
        statistics.points / 1000.0,
        statistics.valid_fraction,
        *statistics.range_histogram,
        *bands,
    ]


def format_spread(drives: Sequence[tuple[str, ScanStatistics]], real: ScanStatistics) -> str:
    """Per-drive statistics as a text table: one row per drive, then the minimum, median and
    maximum over the drives and the real value of each column."""
    bins = [f"{low:g}-{high:g}m" for low, high in itertools.pairwise(RANGE_BINS[:-1])]
    bands = [f"r{start}-{start + 7}" for start in range(0, len(real.row_fill), 8)]
    header = ["drive", "kpts", "valid", *bins, f">={RANGE_BINS[-2]:g}m", *bands]
    table = np.array([_spread_columns(statistics) for _, statistics in drives])
    rows = [(name, table[number]) for number, (name, _) in enumerate(drives)]
    rows += [
        ("min", table.min(axis=0)),
        ("median", np.median(table, axis=0)),
        ("max", table.max(axis=0)),
        ("real", np.array(_spread_columns(real))),
    ]
    width = max(8, *(len(name) for name, _ in rows))
    lines = [
        f"Spread over {len(drives)} simulated drive(s): mean per drive of points (thousands), "
        "valid pixels, range-bin fractions and row fill by band of 8 rows",
        f"{header[0]:<{width}}" + "".join(f" {name:>7}" for name in header[1:]),
    ]
    for name, values in rows:
        cells = [f"{values[0]:>7.1f}", *(f"{value:>7.3f}" for value in values[1:])]
        lines.append(f"{name:<{width}} " + " ".join(cells))
    return "\n".join(lines)


def write_pictures(
    simulated: npt.NDArray[np.float32],
    simulated_labels: npt.NDArray[np.uint32],
    real: npt.NDArray[np.float32],
    folder: Path,
) -> list[Path]:
    """range_images.png (simulated by range and by label, real by range, stacked) and
    birds_eye.png (simulated by height, simulated by label, real by height, side by side)."""
    simulated_projection = project(simulated, KITTI_HDL64)
    semantic = (simulated_labels & 0xFFFF).astype(np.intp)
    label_image = np.where(
        simulated_projection.valid, semantic[np.maximum(simulated_projection.index, 0)], -1
    )
    label_colours = colour_table()[np.minimum(semantic, 259)]
    range_images = save_panels(
        folder / "range_images.png",
        [
            ("simulated: range (log, 1-80 m)", colorize_range(simulated_projection.range)),
            ("simulated: SemanticKITTI label", colorize_indexed(label_image, colour_table())),
            ("real KITTI: range (log, 1-80 m)", colorize_range(project(real, KITTI_HDL64).range)),
        ],
    )
    views = save_panels(
        folder / "birds_eye.png",
        [
            ("simulated: height -2 to 3 m, 100 x 100 m", birds_eye(simulated)),
            ("simulated: label", birds_eye(simulated, label_colours)),
            ("real KITTI: height -2 to 3 m", birds_eye(real)),
        ],
        columns=3,
    )
    return [range_images, views]


@dataclass(frozen=True)
class RealismReport:
    """Outcome of `check`: the comparisons, the printed tables and the files written."""

    comparisons: list[Comparison]
    table: str
    files: list[Path]

    @property
    def ok(self) -> bool:
        """Whether every statistic is within tolerance."""
        return all(c.ok for c in self.comparisons)


def check(
    simulated_root: Path, real_root: Path | str, report_dir: Path, limit: int = 50
) -> RealismReport:
    """Compare up to `limit` scans spread over the simulated KITTI folder with the first `limit`
    scans of the real source (see open_all), in the mean and drive by drive (format_spread);
    write realism.txt and the pictures (a simulated scan
    from the middle of the first sequence, the first real scan) into `report_dir`."""
    drives = [
        (name, [scan_statistics(scan) for scan in scans])
        for name, scans in read_drives(simulated_root, limit, spread=True)
    ]
    simulated = [statistics for _, per_scan in drives for statistics in per_scan]
    real = read_scans(real_root, limit)
    real_statistics = mean_statistics([scan_statistics(r) for r in real])
    comparisons = compare(mean_statistics(simulated), real_statistics)
    spread = format_spread(
        [(name, mean_statistics(per_scan)) for name, per_scan in drives], real_statistics
    )
    table = format_table(comparisons, len(simulated), len(real)) + "\n\n" + spread
    with open_all(simulated_root)[0] as first_sequence:
        scan = first_sequence.scan(len(first_sequence) // 2)
    labels = scan.labels if scan.labels is not None else np.zeros(len(scan.points), np.uint32)
    files = write_pictures(scan.points, labels, real[0], report_dir)
    text = report_dir / "realism.txt"
    text.write_text(table + "\n")
    return RealismReport(comparisons=comparisons, table=table, files=[text, *files])
