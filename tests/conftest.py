"""Shared test fixtures.

``shared_data`` gives the path of ``../shared/data``. When it is absent the test is skipped with a
reason, unless ``STVO_REQUIRE_SHARED_DATA=1`` (set by ``.ci/run``), in which case it fails.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("STVO_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))
SHARED_REFERENCE = SHARED_DATA.parent / "reference"


def _require(path: Path) -> Path:
    if path.exists():
        return path
    msg = f"shared test data not found: {path}"
    if os.environ.get("STVO_REQUIRE_SHARED_DATA") == "1":
        pytest.fail(msg + " (STVO_REQUIRE_SHARED_DATA=1)")
    pytest.skip(msg)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (skip, or fail under STVO_REQUIRE_SHARED_DATA=1, when absent)."""
    return _require(SHARED_DATA)


@pytest.fixture(scope="session")
def shared_reference() -> Path:
    """``../shared/reference`` (DROID reference tensors), same skip/fail rule."""
    return _require(SHARED_REFERENCE)
