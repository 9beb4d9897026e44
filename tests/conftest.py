"""Shared fixtures: where the BROAD reference trials are (``TRIAX_BROAD_DIR``)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# The property tests draw the same examples on every run, so that a failure in CI is the code's
# and is reproduced by running the test again; HYPOTHESIS_PROFILE=explore draws new ones.
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))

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
#: … and when it starts whole runs (every service of a pipeline as processes).
_PIPELINE_CALLS = ("UpRun(", "run_up(", "up_port_args(", '"bench", "pipeline"',
                   '"bench", "soak"', '"bench", "replay"')


def _calls(path: str, cache: dict[str, tuple[bool, bool]]) -> tuple[bool, bool]:
    if path not in cache:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError:
            text = ""
        cache[path] = (any(c in text for c in _BUS_CALLS),
                       any(c in text for c in _PIPELINE_CALLS))
    return cache[path]


def pytest_collection_modifyitems(config, items):
    """Mark ``bus`` every test of a module that starts services or sessions (so the bus tests
    run apart: ``-m bus``, ``-m 'not bus'``, ``-m 'slow and bus'``), and ``pipeline`` those of
    a module that starts whole runs. Under xdist (``--dist loadgroup``) the pipeline tests run
    one at a time on one worker: a whole run keeps both cores busy, and its services' rates
    and deadlines are what those tests check."""
    seen: dict[str, tuple[bool, bool]] = {}
    for item in items:
        bus, pipeline = _calls(str(item.path), seen)
        pipeline = pipeline or item.get_closest_marker("netns") is not None
        if bus or pipeline:
            item.add_marker(pytest.mark.bus)
        if pipeline:
            item.add_marker(pytest.mark.pipeline)
            item.add_marker(pytest.mark.xdist_group("pipeline"))
