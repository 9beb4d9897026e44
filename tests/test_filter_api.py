"""The filters' Python interface after issue 17: ``run(dts=…)``, an ``update()`` that takes its
inputs as they are (and converts anything else), one shared driver for every variant, and a cold
start that says what it compiles."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from triax.services.estimate import PEERS, VARIANTS, make_filter
from triax.services.estimate.bench import synthetic_motion


@pytest.fixture(scope="module")
def motion():
    g, a, m = synthetic_motion(600, 200.0, seed=5)
    rng = np.random.default_rng(5)
    dts = 1 / 200.0 + rng.uniform(-2e-4, 2e-4, 600)  # a jittery clock
    dts[300] = 0.9  # a time jump
    dts[400] = -0.01  # a clock going back: held
    return g, a, m, dts


@pytest.mark.parametrize("name", list(VARIANTS))
def test_run_with_dts_is_update_with_each_dt(name, motion):
    g, a, m, dts = motion
    batch = make_filter(name, 200.0).run(g, a, m, dts=dts)
    f = make_filter(name, 200.0)
    one = [f.update(g[i], a[i], m[i], dt=dts[i]) for i in range(len(dts))]
    # to rounding, as test_filters' run-vs-update checks: the two entry points, compiled in
    # different processes (xdist workers, a cold cache), were seen to differ by 1.4e-17 —
    # fastmath's contraction rounds each compiled path its own way (services/estimate/jit.py)
    np.testing.assert_allclose(batch.quat, np.array([o.quat for o in one]), rtol=0, atol=1e-12)
    assert np.array_equal(batch.flags, np.array([o.flags for o in one]))


def test_run_with_dts_is_run_with_the_timestamps_they_make(motion):
    g, a, m, _ = motion
    t = np.arange(len(g)) * 0.005
    by_t = make_filter("eskf", 200.0).run(g, a, m, timestamps_s=t)
    by_dts = make_filter("eskf", 200.0).run(g, a, m, dts=np.full(len(g), 0.005))
    assert np.allclose(by_t.quat, by_dts.quat, atol=1e-12)


def test_run_dts_errors(motion):
    g, a, m, dts = motion
    f = make_filter("madgwick", 200.0)
    with pytest.raises(ValueError, match="dts has 5 entries for 600 samples"):
        f.run(g, a, m, dts=dts[:5])
    with pytest.raises(ValueError, match="not both"):
        f.run(g, a, m, dts=dts, timestamps_s=np.cumsum(dts))


def test_a_peer_takes_dts_too(motion):
    if "vqf" not in PEERS:
        pytest.skip("no peers")
    pytest.importorskip("vqf")
    g, a, m, _ = motion
    f = make_filter("vqf", 100.0)
    f.run(g, a, m, dts=np.full(len(g), 0.005))
    assert f.rate_hz == pytest.approx(200.0)


def test_update_converts_what_it_is_not_given_as_float64_arrays(motion):
    g, a, m, _ = motion
    ref = make_filter("ekf_quaternion", 200.0)
    got = make_filter("ekf_quaternion", 200.0)
    ro = m[0].copy()
    ro.flags.writeable = False
    G = np.asfortranarray(g)  # rows are strided views
    inputs = [
        (g[0].tolist(), a[0].tolist(), tuple(m[0]), 0.005),  # lists, a tuple
        (g[1].astype(np.float32), a[1], ro, 0.005),  # float32, read-only
        (G[2], a[2].reshape(1, 3), m[2], np.float64(0.005)),  # strided, (1, 3)
        (g[3], a[3], m[3], 1),  # an int dt (1 s: a time jump)
        (g[4], a[4], None, None),  # 6D, the nominal dt
    ]
    for gi, ai, mi, dt in inputs:
        want = ref.update(np.array(gi, dtype=float).reshape(3), np.array(ai).reshape(3),
                          None if mi is None else np.array(mi, dtype=float),
                          None if dt is None else float(dt))
        have = got.update(gi, ai, mi, dt)
        assert np.array_equal(have.quat, want.quat) and have.flags == want.flags
    v = VARIANTS["ekf_quaternion"]
    assert len(v.update_kernel.signatures) == 1  # nothing compiled for the odd inputs


def test_update_refuses_vectors_of_other_lengths():
    f = make_filter("madgwick", 100.0)
    with pytest.raises(ValueError, match="gyr must have 3 components"):
        f.update(np.zeros(4), np.array([0.0, 0.0, -9.81]))
    with pytest.raises(ValueError, match="mag must have 3 components"):
        f.update(np.zeros(3), np.array([0.0, 0.0, -9.81]), np.zeros(2))


def test_update_returns_a_result_of_its_own():
    f = make_filter("madgwick", 100.0)
    first = f.update(np.zeros(3), np.array([0.0, 0.0, -9.81]), np.array([0.2, 0, 0.4]))
    kept = first.quat.copy()
    f.update(np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -9.81]), np.array([0.2, 0, 0.4]))
    assert np.array_equal(first.quat, kept)


SHARED = r"""
import json, numpy as np
from triax.services.estimate import VARIANTS, make_filter
from triax.services.estimate import driver
lines = []
for name in ("madgwick", "gauss_newton"):
    VARIANTS[name].compile(lines.append)
    make_filter(name, 100.0).run(np.zeros((3, 3)), np.tile([0, 0, -9.81], (3, 1)))
print(json.dumps({"lines": lines, "start": len(driver.start.signatures),
                  "relocate": len(driver.relocate.signatures)}))
"""


@pytest.mark.slow
def test_a_cold_start_says_what_it_compiles_and_compiles_the_driver_once(tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", SHARED], capture_output=True, text=True,
                         env=env, timeout=900, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["start"] == 1 and got["relocate"] == 1  # one build serves both variants
    lines = got["lines"]
    assert lines[0].startswith("compiling madgwick, step 1 of 4: its filter (no cached build")
    assert lines[1:4] == [
        "compiling madgwick, step 2 of 4: the shared driver (compiling it once for every "
        "variant)", "compiling madgwick, step 3 of 4: update()",
        "compiling madgwick, step 4 of 4: run()"]
    assert lines[4].startswith("madgwick compiled in ")
    assert lines[6] == ("compiling gauss_newton, step 2 of 4: the shared driver (already "
                        "loaded by this process)")
    assert len(lines) == 10
    again = subprocess.run([sys.executable, "-c", SHARED], capture_output=True, text=True,
                           env=env, timeout=900, check=True)
    assert json.loads(again.stdout.strip().splitlines()[-1])["lines"] == []  # warm: silent


#: compiles madgwick with its progress on stdout as it goes, then runs it
ONE = r"""
import sys, numpy as np
from triax.services.estimate import VARIANTS, make_filter
VARIANTS["madgwick"].compile(lambda line: print(line, flush=True))
make_filter("madgwick", 100.0).run(np.zeros((3, 3)), np.tile([0, 0, -9.81], (3, 1)))
print("ran", flush=True)
"""


@pytest.mark.slow
def test_a_second_process_waits_for_the_first_ones_compile_and_loads_it(tmp_path):
    """Two processes starting one variant cold: the second, started while the first compiles
    (it has printed its step 1), waits for the first's files and loads them, compiling
    nothing."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    first = subprocess.Popen([sys.executable, "-c", ONE], stdout=subprocess.PIPE, text=True,
                             env=env)
    try:
        assert first.stdout.readline().startswith("compiling madgwick, step 1 of 4")
        second = subprocess.run([sys.executable, "-c", ONE], capture_output=True, text=True,
                                env=env, timeout=900, check=True)
        rest = first.communicate(timeout=900)[0].splitlines()
    finally:
        first.kill()
    assert first.returncode == 0
    assert rest[-2].startswith("madgwick compiled in ") and rest[-1] == "ran"
    assert second.stdout.splitlines() == ["madgwick: another process compiled it: loading it",
                                          "ran"]
