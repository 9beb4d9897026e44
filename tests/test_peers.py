"""Peer adapters: same interface as our filters, run() == update() loop, right attitude at rest."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import numpy as np
import pytest
from triax.services.estimate import PEERS, make_filter
from triax.services.estimate.base import Flag

from triax.conventions import (
    enu_to_ned,
    euler_to_quat,
    quat_angle,
    quat_conj,
    quat_multiply,
    quat_rotate,
    quat_to_euler,
)

_PACKAGE = {"vqf": "vqf", "fusion": "imufusion", "ahrs_madgwick": "ahrs"}


def _peer(name):
    if importlib.util.find_spec(_PACKAGE[name]) is None:
        pytest.skip(f"peer {name!r} needs the extra: pip install 'triax[peers]'")
    return name


@pytest.fixture(params=sorted(PEERS))
def peer(request):
    return _peer(request.param)


def _synthetic(n=400, rate=100.0, seed=1):
    """A body turning smoothly in NED; gyro from the true motion, accel/mag from the attitude."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    euler = np.stack([0.3 * np.sin(1.1 * t), 0.2 * np.sin(0.7 * t + 0.4), 0.5 * t], axis=1)
    q = euler_to_quat(euler)
    dq = quat_multiply(quat_conj(q[:-1]), q[1:])
    w = 2.0 * dq[:, 1:] * rate
    gyr = np.vstack([w, w[-1:]]) + 0.002 * rng.standard_normal((n, 3))
    acc = quat_rotate(quat_conj(q), [0.0, 0.0, -9.81]) + 0.05 * rng.standard_normal((n, 3))
    mag = quat_rotate(quat_conj(q), [20.0, 1.0, 40.0]) + 0.2 * rng.standard_normal((n, 3))
    return gyr, acc, mag, q


@pytest.mark.parametrize("use_mag", [True, False])
def test_run_equals_update_loop(peer, use_mag):
    gyr, acc, mag, _ = _synthetic(300)
    m = mag if use_mag else None
    batch = make_filter(peer, 100.0).run(gyr, acc, m)
    f = make_filter(peer, 100.0)
    loop = np.array([f.update(gyr[i], acc[i], None if m is None else m[i]).quat
                     for i in range(len(gyr))])
    assert batch.quat.shape == (300, 4)
    np.testing.assert_allclose(batch.quat, loop, atol=1e-9)
    expected = 0 if use_mag else int(Flag.NO_MAG)
    assert (batch.flags == expected).all()


@pytest.mark.parametrize("frame", ["NED", "ENU"])
def test_static_attitude(peer, frame):
    """At rest (tiny gyro noise) every peer settles on the true roll/pitch/yaw."""
    rng = np.random.default_rng(2)
    q_ned = euler_to_quat(np.radians([20.0, -10.0, 30.0]))
    n = 3000
    acc = np.tile(quat_rotate(quat_conj(q_ned), [0.0, 0.0, -9.81]), (n, 1))
    mag = np.tile(quat_rotate(quat_conj(q_ned), [20.0, 0.0, 40.0]), (n, 1))
    gyr = 1e-4 * rng.standard_normal((n, 3))
    f = make_filter(peer, 100.0, frame=frame)
    res = f.run(gyr, acc + 0.01 * rng.standard_normal((n, 3)), mag)
    q_last = res.quat[-1] if frame == "NED" else enu_to_ned(res.quat[-1])
    assert np.degrees(quat_angle(quat_multiply(q_last, quat_conj(q_ned)))) < 1.0
    np.testing.assert_allclose(np.degrees(quat_to_euler(q_last)), [20.0, -10.0, 30.0], atol=1.0)
    # update() agrees with the state, and reports euler of its own quaternion
    att = f.update(gyr[0], acc[0], mag[0])
    np.testing.assert_allclose(att.euler_rad, quat_to_euler(att.quat))


def test_tracks_motion(peer):
    gyr, acc, mag, q_true = _synthetic(1500)
    res = make_filter(peer, 100.0).run(gyr, acc, mag)
    err = np.degrees(quat_angle(quat_multiply(res.quat[-300:], quat_conj(q_true[-300:]))))
    assert err.max() < 5.0


def test_interface(peer):
    f = make_filter(peer, 50.0)
    assert f.name == peer
    assert isinstance(f.params_hash(), str) and len(f.params_hash()) == 12
    gyr, acc, mag, _ = _synthetic(50, rate=50.0)
    a = f.run(gyr, acc, mag).quat
    f.reset()
    b = f.run(gyr, acc, mag).quat
    np.testing.assert_allclose(a, b)
    # timestamps: the mean rate is used
    f.reset()
    c = f.run(gyr, acc, mag, timestamps_s=np.arange(50) / 50.0).quat
    np.testing.assert_allclose(a, c)
    # a non-finite sample is held and flagged
    gyr[10] = np.nan
    f.reset()
    res = f.run(gyr, acc, mag)
    assert res.flags[10] & Flag.HELD
    np.testing.assert_allclose(res.quat[10], res.quat[9])
    assert np.isfinite(res.quat).all()


def test_unknown_param():
    name = _peer("fusion")
    with pytest.raises(ValueError, match="unknown parameters"):
        make_filter(name, 100.0, {"gian": 1.0})


def test_import_without_extra():
    """peers.py imports (and names a clear error) without the peer packages installed."""
    code = (
        "import sys\n"
        "for p in ('vqf', 'imufusion', 'ahrs'): sys.modules[p] = None\n"
        "import triax.services.estimate.peers as P\n"
        "from triax.services.estimate import make_filter\n"
        "try:\n"
        "    make_filter('vqf', 100.0)\n"
        "except ImportError as e:\n"
        "    print('IMPORT-ERROR', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "IMPORT-ERROR" in out.stdout and "triax[peers]" in out.stdout
