"""Shared fixtures. Tests that need the real data root fail (not skip) under CI when it is missing."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def _real_data_root() -> Path | None:
    value = os.environ.get("DILONG_DATA_ROOT")
    if value and Path(value).is_dir():
        return Path(value)
    return None


@pytest.fixture(scope="session")
def data_root() -> Path:
    """The real data root (``$DILONG_DATA_ROOT``); a failure under CI, a skip elsewhere, if absent."""
    root = _real_data_root()
    if root is None:
        message = "real data root missing: set DILONG_DATA_ROOT to the shared data folder"
        if os.environ.get("CI"):
            pytest.fail(message + " (CI is set, so this is an error, not a skip)")
        pytest.skip(message)
    return root


@pytest.fixture()
def cache_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A private window cache for one test."""
    path = tmp_path / "cache"
    monkeypatch.setenv("DILONG_CACHE_DIR", str(path))
    return path
