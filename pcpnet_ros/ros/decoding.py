"""What the subscription callback makes of a cloud: a Scan (a view of the message's buffer) or
the reason it is refused, and the intake's queue item for either (refusals back to back merged
into one place, so a flood of bad clouds never pushes out a scan)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from pcpnet_ros.pointcloud2 import PointCloudError, to_scan
from pcpnet_ros.scan import Scan
from pcpnet_ros.window import ProjectedScan

__all__ = ["MERGED_REFUSALS", "Refusal", "Waiting", "decode", "merge_refusals"]

MERGED_REFUSALS = 1000
"""Refused clouds one queue place holds at most (a flood of bad clouds stays bounded)."""


@dataclass(frozen=True)
class Refusal:
    """Why a cloud is refused: the rejection reason counted, a detail for the log and the
    cause it is throttled by."""

    reason: str
    detail: str
    cause: str


def decode(message: Any, max_points: int, intensity: bool) -> Scan | Refusal:
    """The Scan of a PointCloud2 (x, y, z, and intensity when asked for), or why not: more than
    `max_points`, malformed, or empty."""
    points = int(message.height) * int(message.width)
    if points > max_points:
        detail = f"{points} points, more than max_points = {max_points}"
        return Refusal("oversized", detail, "oversized")
    try:
        scan = to_scan(message, intensity=intensity)
    except PointCloudError as error:
        return Refusal("malformed", str(error), error.cause)
    if not len(scan.points):
        return Refusal("empty", "the cloud has no points", "empty")
    return scan


@dataclass(frozen=True)
class Waiting:
    """A scan waiting in the intake's queue (decoded, with its arrival time) or in the odometry
    matcher's (projected), or clouds refused, each skipped in the window in its turn."""

    frame_id: str
    stamp_ns: int
    arrival: float = 0.0
    scan: Scan | None = None
    projected: ProjectedScan | None = None
    refused: tuple[tuple[int, str], ...] = ()


def merge_refusals(waiting: Waiting, refused: Waiting) -> Waiting | None:
    """The newest waiting item with the refused cloud added when it holds refusals of the same
    frame (and room), else None: each stamp is still skipped in turn and each reason counted."""
    if not waiting.refused or waiting.frame_id != refused.frame_id:
        return None
    if len(waiting.refused) >= MERGED_REFUSALS:
        return None
    return replace(refused, refused=waiting.refused + refused.refused)
