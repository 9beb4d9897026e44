"""The compiled kernels are cached once: a second start of every variant loads them all from
the cache and writes no file (issue 11: each warm start used to add 18–19 files)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import triax.services.estimate as estimate

PACKAGE = Path(estimate.__file__).resolve().parent

SCRIPT = r"""
import json, numpy as np
from triax.services.estimate import VARIANTS, make_filter
from triax.services.estimate.kernels import compensate_mag_delay, compensate_mag_delay_batch
g, a, m = np.zeros((5, 3)), np.tile([0.0, 0.0, -9.81], (5, 1)), np.tile([0.2, 0.0, 0.4], (5, 1))
entries = {}
for name, v in VARIANTS.items():
    f = make_filter(name, 100.0)
    f.update(g[0], a[0], m[0])
    f.run(g, a, m)
    entries[name + ".update"] = v.update_kernel
    entries[name + ".run"] = v.run_kernel
compensate_mag_delay(g, m, np.full(5, 0.01), 0.02)
entries["compensate_mag_delay"] = compensate_mag_delay_batch
print(json.dumps({k: [sum(d.stats.cache_hits.values()), sum(d.stats.cache_misses.values())]
                  for k, d in entries.items()}))
"""


def _cache_files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.suffix in (".nbi", ".nbc")}


def _own_cache(tmp: Path) -> dict[str, str]:
    """An environment whose numba cache is ``tmp``, seeded with the package's (another xdist
    worker may compile into the package's while this test watches its files)."""
    from numba.core.caching import UserProvidedCacheLocator as Locator

    for f in _cache_files(PACKAGE):
        dest = tmp / Locator.get_suitable_cache_subpath(str(f.parent.parent / "x.py")) / f.name
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, dest)
    return {**os.environ, "NUMBA_CACHE_DIR": str(tmp)}


def _run(env: dict[str, str]) -> dict:
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         timeout=900, check=True, env=env)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_second_start_loads_everything_and_writes_nothing(tmp_path):
    env = _own_cache(tmp_path)
    _run(env)  # compiles what is not cached yet
    before = {p: p.stat().st_mtime_ns for p in _cache_files(tmp_path)}
    assert before
    stats = _run(env)
    after = {p: p.stat().st_mtime_ns for p in _cache_files(tmp_path)}
    assert set(after) == set(before), sorted(str(p.name) for p in set(after) ^ set(before))
    assert after == before, "cache files rewritten"
    for entry, (hits, misses) in stats.items():
        assert misses == 0 and hits >= 1, (entry, hits, misses)
