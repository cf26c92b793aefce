"""Shared test fixtures: the third-party data of ../shared, required in CI, optional elsewhere."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED_DIR = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """../shared beside the checkout; a test needing it fails in CI and is skipped elsewhere."""
    if SHARED_DIR.is_dir():
        return SHARED_DIR
    reason = f"{SHARED_DIR} (real KITTI scans, reference fixtures, models) is not present"
    if os.environ.get("CI", "").lower() in {"1", "true", "yes"}:
        pytest.fail(f"CI needs {reason}")
    pytest.skip(reason)
