"""Fixtures shared by every test package."""

from __future__ import annotations

from pathlib import Path

import pytest

import bridge  # noqa: F401  (before any kernel is defined: where they are cached, bridge.kernel_cache)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The project's shared data (``../shared/data`` next to the repository); skip when absent.

    A fresh clone has no ``../shared``, so every test that uses this skips cleanly there.
    """
    path = (REPO / ".." / "shared" / "data").resolve()
    if not path.is_dir():
        pytest.skip(f"shared data not found at {path}")
    return path
