"""Shared fixtures: where the BROAD reference trials are (``TRIAX_BROAD_DIR``)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

_DEFAULT_BROAD = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "broad"


@pytest.fixture(scope="session")
def broad_dir() -> Path:
    """The BROAD trial directory; skips the test when it is absent."""
    path = Path(os.environ.get("TRIAX_BROAD_DIR") or _DEFAULT_BROAD)
    if not path.is_dir() or not any(path.glob("*.hdf5")) or not any(path.glob("*.mat")):
        pytest.skip(f"BROAD trials not found in {path} (set TRIAX_BROAD_DIR to their directory)")
    return path
