"""``ekf_dcm_ext``'s external-acceleration states under a sustained acceleration: a bounded
Gauss–Markov process (its variance never above the stationary σ_e², its estimate never beyond
what was applied plus 3σ_e), a tilt error no larger than the accelerometer alone would give,
and back to the truth once the acceleration stops."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_filters import TRUTH_EULER, sensors, tilt_err_deg
from triax.services.estimate import make_filter
from triax.services.estimate.variants.ekf_dcm_ext import DcmExtParams

from triax.conventions import GRAVITY_M_S2, euler_to_quat, quat_conj, quat_rotate

RATE = 200.0
A_M_S2 = 2.0  # north, for 10 s: a vehicle's or a lift's sustained acceleration (0.2 g)
ON, OFF = 15.0, 25.0


def _run(params=None, every=10):
    rng = np.random.default_rng(5)
    n = int(40 * RATE)
    t = np.arange(n) / RATE
    q = np.tile(euler_to_quat(TRUTH_EULER), (n, 1))
    a_ext = np.zeros((n, 3))
    a_ext[(t >= ON) & (t < OFF), 0] = A_M_S2
    acc = quat_rotate(quat_conj(q), a_ext + [0.0, 0.0, -GRAVITY_M_S2])
    acc += rng.normal(scale=0.02, size=(n, 3))
    _, mag = sensors(q, rng, 0.0, 0.002)
    gyr = rng.normal(scale=0.002, size=(n, 3))
    f = make_filter("ekf_dcm_ext", RATE, params)
    quat = np.empty((n, 4))
    a_e, var_e, spd = [], [], []
    for i in range(n):
        quat[i] = f.update(gyr[i], acc[i], mag[i]).quat
        if i % every == 0:
            st = f.state()
            a_e.append(st.x_tilt[6:9])
            p = np.asarray(st.P_tilt)
            var_e.append(np.diag(p)[6:9])
            if st.phase == "running":  # (P is set when the initial rest ends)
                spd.append(np.allclose(p, p.T) and np.linalg.eigvalsh(p).min() > 0)
    return t, tilt_err_deg(quat, q), t[::every], np.array(a_e), np.array(var_e), spd


def test_external_acceleration_states_stay_bounded_under_a_sustained_acceleration():
    p = DcmExtParams()
    t, err, ts, a_e, var_e, spd = _run()
    assert len(spd) > 0.7 * len(ts) and all(spd)
    assert var_e.max() <= p.ext_acc_std_g**2 * (1 + 1e-9)  # never above the stationary variance
    assert np.abs(a_e).max() <= A_M_S2 / GRAVITY_M_S2 + 3 * p.ext_acc_std_g
    during = (ts >= ON) & (ts < OFF)
    assert np.abs(a_e[during]).max() > 0.05  # the states do take part of it
    # the accelerometer alone would tilt by atan(A/g): the filter may follow it, never exceed
    assert err.max() < math.degrees(math.atan(A_M_S2 / GRAVITY_M_S2)) + 0.5
    assert err[t < ON].max() < 0.5
    after = t >= OFF + 10.0  # back to the truth
    assert err[after].max() < 3.0 and err[t >= 39.0].max() < 1.0
    assert np.abs(a_e[ts >= OFF + 5.0]).max() < 3 * p.ext_acc_std_g


def test_a_longer_correlation_time_carries_more_of_the_acceleration_in_the_states():
    """τ is the model's statement of how long an external acceleration lasts: a longer one
    keeps more of a sustained acceleration in a_e (and so out of the tilt) while it lasts."""
    short = _run()
    long_tau = _run({"ext_acc_tau_s": 2.0, "ext_acc_std_g": 0.2})
    first_s = (short[0] >= ON) & (short[0] < ON + 1.0)
    assert long_tau[1][first_s].mean() < short[1][first_s].mean()
    assert long_tau[4].max() <= 0.2**2 * (1 + 1e-9)


def _at_rest(rate_hz, seconds, acc_std, gyr_std, seed):
    """``(gyr, acc, mag)`` of a sensor at rest at TRUTH_EULER, white noise of those
    per-sample std's (m/s², rad/s)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * rate_hz)
    q = np.tile(euler_to_quat(TRUTH_EULER), (n, 1))
    acc = quat_rotate(quat_conj(q), np.tile([0.0, 0.0, -GRAVITY_M_S2], (n, 1)))
    acc += rng.normal(scale=acc_std, size=(n, 3))
    gyr = rng.normal(scale=gyr_std, size=(n, 3))
    _, mag = sensors(q, rng, 0.0, 0.002)
    return gyr, acc, mag


def _steady_tilt_var(variant, rate_hz, params=None, seconds=30.0):
    """The c3 block of P_tilt (its trace) after ``seconds`` at rest, the sensors' white noise
    of one density (so its per-sample std grows as √rate): 3 mm/s²/√Hz, 2e-4 rad/s/√Hz."""
    f = make_filter(variant, rate_hz, params)
    f.run(*_at_rest(rate_hz, seconds, 0.003 * math.sqrt(rate_hz), 2e-4 * math.sqrt(rate_hz),
                    seed=11))
    return float(np.trace(np.asarray(f.state().P_tilt)[0:3, 0:3]))


#: the white-noise part alone: no detected-acceleration switch, no norm-adaptive term, and an
#: angular-acceleration density whose ω bandwidth is well below 100 Hz (the shipped 56 puts it
#: near 200 Hz, beyond a 100-Hz filter's Nyquist, so no discrete filter is rate-free there)
WHITE_ONLY = {"acc_threshold": 1e9, "acc_adaptive_gain": 0.0, "ang_acc_psd": 1e-3}


@pytest.mark.parametrize("variant", ["ekf_dcm", "ekf_dcm_ext"])
def test_the_tilt_covariance_does_not_grow_confident_with_the_rate(variant):
    """The gyro's and accelerometer's variances are white noise given at noise_rate_hz: the
    same sensor sampled 10 × faster leaves the filter as confident as before, where std's
    taken per sample at any rate (noise_rate_hz 0) make it far more confident."""
    slow = _steady_tilt_var(variant, 100.0, WHITE_ONLY)
    fast = _steady_tilt_var(variant, 1000.0, WHITE_ONLY)
    assert 0.9 < fast / slow < 1.1
    per_sample = {**WHITE_ONLY, "noise_rate_hz": 0.0}
    ratio_old = (_steady_tilt_var(variant, 1000.0, per_sample)
                 / _steady_tilt_var(variant, 100.0, per_sample))
    assert ratio_old < 0.6


@pytest.mark.parametrize("variant", ["ekf_dcm", "ekf_dcm_ext"])
def test_at_its_noise_rate_the_filter_is_the_per_sample_one(variant):
    """At noise_rate_hz itself (BROAD's rate, where the std's were tuned) the scaling is 1:
    the estimate is the one with every std per sample."""
    rate = 2000.0 / 7.0
    gyr, acc, mag = _at_rest(rate, 20.0, 0.05, 0.003, seed=3)
    a = make_filter(variant, rate).run(gyr, acc, mag).quat
    b = make_filter(variant, rate, {"noise_rate_hz": 0.0}).run(gyr, acc, mag).quat
    np.testing.assert_allclose(a, b, atol=1e-9)
