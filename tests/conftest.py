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


#: What a test module calls when it starts services, a whole run or Zenoh sessions.
_BUS_CALLS = ("UpRun(", "run_up(", "open_bus(", "open_router(", "triax_cmd(", "attack(")


def pytest_collection_modifyitems(config, items):
    """Mark ``bus`` every test of a module that starts services or sessions (so the bus tests
    run apart: ``-m bus``, ``-m 'not bus'``, ``-m 'slow and bus'``)."""
    seen: dict[str, bool] = {}
    for item in items:
        path = str(item.path)
        if path not in seen:
            try:
                text = Path(path).read_text(encoding="utf-8")
            except OSError:
                text = ""
            seen[path] = any(call in text for call in _BUS_CALLS)
        if seen[path]:
            item.add_marker(pytest.mark.bus)
