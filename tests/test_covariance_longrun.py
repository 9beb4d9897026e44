"""The Kalman variants' covariance over a long, fast run stays symmetric and positive definite,
and the production update (P − c cᵀ, batched) gives the Joseph form's results on a BROAD
trial."""

from __future__ import annotations

import math

import numpy as np
import pytest
from triax.services.estimate import kernels as K
from triax.services.estimate import make_filter
from triax.services.estimate.jit import kernel
from triax.services.estimate.joseph import reference_variant

from triax.conventions import GRAVITY_M_S2, quat_conj, quat_multiply, quat_rotate

KALMAN = ["ekf_quaternion", "ekf_dcm", "ekf_dcm_ext"]
#: with the error-state filter, whose own updates (Schmidt heading, fused tilt) have no Joseph
#: reference variant
LONG_RUN = [*KALMAN, "eskf"]
RATE = 1000.0
N = 1_000_000
CHUNK = 20_000


@kernel
def _integrate(w, dt, q_out):
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for k in range(w.shape[0]):
        K.quat_integrate(q, w[k, 0], w[k, 1], w[k, 2], dt)
        q_out[k] = q


def fast_motion(n: int, rate: float, seed: int = 0):
    """Body rates up to ≈ 6 rad/s (sums of sinusoids, 0.2–3 Hz), external acceleration bursts,
    sensor noise; accel/mag consistent with the integrated attitude (NED)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    w = np.zeros((n, 3))
    for axis in range(3):
        for _ in range(4):
            f, a, ph = rng.uniform(0.2, 3.0), rng.uniform(0.3, 1.5), rng.uniform(0, 2 * np.pi)
            w[:, axis] += a * np.sin(2 * np.pi * f * t + ph)
    q = np.empty((n, 4))
    _integrate(w, 1.0 / rate, q)
    qc = quat_conj(q)
    acc = quat_rotate(qc, np.broadcast_to([0.0, 0.0, -GRAVITY_M_S2], (n, 3)))
    burst = (np.sin(2 * np.pi * 0.05 * t) > 0.9)[:, None]
    acc = acc + burst * 3.0 * np.sin(2 * np.pi * 1.7 * t)[:, None] * [1.0, -0.5, 0.3]
    mag = quat_rotate(qc, np.broadcast_to([0.2, 0.02, 0.45], (n, 3)))
    gyr = w + rng.normal(scale=0.003, size=w.shape)
    acc = acc + rng.normal(scale=0.05, size=acc.shape)
    mag = mag + rng.normal(scale=0.003, size=mag.shape)
    return gyr, acc, mag, q


def _covariances(st, name):
    return [st.P] if name in ("ekf_quaternion", "eskf") else [st.P_tilt, st.P_head]


@pytest.fixture(scope="module")
def motion():
    return fast_motion(N, RATE)


@pytest.mark.slow
@pytest.mark.parametrize("name", LONG_RUN)
def test_covariance_symmetric_positive_definite_over_a_million_samples(name, motion):
    gyr, acc, mag, q = motion
    f = make_filter(name, RATE)
    worst_asym, worst_eig = 0.0, math.inf
    for k0 in range(0, N, CHUNK):
        sl = slice(k0, k0 + CHUNK)
        res = f.run(gyr[sl], acc[sl], mag[sl])
        assert np.isfinite(res.quat).all()
        for P in _covariances(f.state(), name):
            asym = np.abs(P - P.T).max() / np.abs(P).max()
            eig = np.linalg.eigvalsh(0.5 * (P + P.T)).min()
            worst_asym, worst_eig = max(worst_asym, asym), min(worst_eig, eig)
            assert asym <= 1e-12, (k0, asym)
            assert eig > 0.0, (k0, eig)
    # and it tracked the motion (the run was not degenerate)
    err = quat_multiply(quat_conj(res.quat), q[N - CHUNK:])
    tilt = np.degrees(2 * np.arccos(np.clip(np.abs(err[:, 0]), 0, 1)))
    assert np.median(tilt) < 10.0


#: ekf_dcm's cascade is ekf_dcm_ext's without the a_e states (dcm_rows.make_cascade): the
#: latter's run takes both forms of the update (h = e_i, and e_i + e_j with the a_e states), and
#: a third Joseph variant would add a cold compile of ~40 s to the suite for no new path
JOSEPH = ["ekf_quaternion", "ekf_dcm_ext"]


@pytest.mark.slow
@pytest.mark.data
@pytest.mark.parametrize("name", JOSEPH)
def test_outputs_equal_the_joseph_form_on_broad(name, broad_dir):
    from triax.datasets import load_broad

    trial = load_broad(broad_dir / "07_undisturbed_fast_rotation_B.hdf5")
    args = (trial.gyr, trial.acc, trial.mag)
    kw = {"rate_hz": trial.rate_hz, "timestamps_s": trial.timestamps_s}
    ours = make_filter(name, trial.rate_hz, frame="ENU").run(*args, **kw).quat
    joseph = reference_variant(name)(trial.rate_hz, frame="ENU").run(*args, **kw).quat
    d = quat_multiply(quat_conj(joseph), ours)
    angle = 2 * np.arctan2(np.linalg.norm(d[:, 1:], axis=1), np.abs(d[:, 0]))
    assert np.isfinite(angle).all()
    assert angle.max() < 1e-9, angle.max()
