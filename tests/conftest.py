"""Shared pytest fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def locate_shared_data() -> Path | None:
    """The benchmark data directory: ``$SCANMATCH_DATA`` or ``<repo>/../shared/data``."""
    env = os.environ.get("SCANMATCH_DATA")
    candidates = [Path(env)] if env else []
    candidates.append(REPO.parent / "shared" / "data")
    for c in candidates:
        if c.is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of the read-only benchmark data; skips the test when it is absent."""
    path = locate_shared_data()
    if path is None:
        pytest.skip("benchmark data not found: set SCANMATCH_DATA or provide <repo>/../shared/data")
    return path
