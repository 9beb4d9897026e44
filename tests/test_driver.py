"""The per-sample driver every variant shares: time jumps (dt capped), the magnetometer delay
compensated at the input, and the named state (``f.state()``)."""

from __future__ import annotations

import numpy as np
import pytest
from test_filters import M_NED, RATE, TRUTH_EULER, att_err_deg, sensors
from triax.services.estimate import VARIANTS, Flag, make_filter
from triax.services.estimate.kernels import compensate_mag_delay

from triax.conventions import (
    euler_to_quat,
    quat_conj,
    quat_from_rotvec,
    quat_multiply,
    quat_rotate,
    quat_to_euler,
)

NAMES = list(VARIANTS)


# ---------------------------------------------------------------------------------------------
# time jumps


def _jump_case(jump_s: float, n_before: int = 400, n_after: int = 200):
    """At rest at a tilted, yawed attitude; the gyro reads 0.05 rad/s about z (uncorrected);
    one sample arrives ``jump_s`` after the previous one (issue 10, item 4)."""
    rng = np.random.default_rng(21)
    n = n_before + n_after
    q_true = np.tile(euler_to_quat(TRUTH_EULER), (n, 1))
    acc, mag = sensors(q_true, rng, 0.02, 0.002)
    gyr = np.tile([0.0, 0.0, 0.05], (n, 1))
    t = np.arange(n) / RATE
    t[n_before:] += jump_s
    return t, gyr, acc, mag, q_true, n_before


@pytest.mark.parametrize("jump_s", [60.0, 2147.0])
@pytest.mark.parametrize("name", NAMES)
def test_time_jump_reinitialises(name, jump_s):
    t, gyr, acc, mag, q_true, k = _jump_case(jump_s)
    params = {"gyro_bias_from_rest": False}
    res = make_filter(name, RATE, params).run(gyr, acc, mag, timestamps_s=t)
    assert np.flatnonzero(res.flags & Flag.TIME_JUMP).tolist() == [k]
    after = slice(k, None)
    assert att_err_deg(res.quat[after], q_true[after]).max() < 5.0
    # control (the behaviour before the cap): the one step integrates 0.05 rad/s over the
    # whole gap, and the complementary filters are still far off 2 s later (the Kalman
    # variants, whose gyro is a measured state, recover by themselves)
    wrecked = make_filter(name, RATE, {**params, "max_dt_s": 1e9}).run(
        gyr, acc, mag, timestamps_s=t)
    assert not np.any(wrecked.flags & Flag.TIME_JUMP)
    if name in ("madgwick", "gauss_newton"):
        assert att_err_deg(wrecked.quat[-1:], q_true[-1:])[0] > 10.0


@pytest.mark.parametrize("name", NAMES)
def test_time_jump_keeps_the_learned_bias_and_counts(name):
    rng = np.random.default_rng(22)
    n = 800
    bias = np.array([0.01, -0.02, 0.015])
    q_true = np.tile(euler_to_quat(TRUTH_EULER), (n, 1))
    acc, mag = sensors(q_true, rng, 0.02, 0.002)
    gyr = bias + rng.normal(scale=0.002, size=(n, 3))
    t = np.arange(n) / RATE
    t[600:] += 30.0
    f = make_filter(name, RATE, {"rest_max_s": 2.0})
    res = f.run(gyr, acc, mag, timestamps_s=t)
    assert res.flags[600] & Flag.TIME_JUMP
    np.testing.assert_allclose(f.gyro_bias_rad_s, bias, atol=1e-3)
    st = f.state()
    assert st.time_jumps == 1 and st.phase == "running"
    assert att_err_deg(res.quat[600:], q_true[600:]).max() < 2.0


@pytest.mark.parametrize("name", NAMES)
def test_time_jump_during_the_rest_adds_no_rest_time(name):
    """A jump during the initial rest is flagged; the rest goes on (the gap is not rest)."""
    rng = np.random.default_rng(23)
    n = 300
    q_true = np.tile(euler_to_quat(TRUTH_EULER), (n, 1))
    acc, mag = sensors(q_true, rng, 0.02, 0.002)
    gyr = rng.normal(scale=0.002, size=(n, 3))
    t = np.arange(n) / RATE
    t[100:] += 100.0  # longer than rest_max_s: counted, the rest would end at once
    res = make_filter(name, RATE).run(gyr, acc, mag, timestamps_s=t)
    assert res.flags[100] & Flag.TIME_JUMP
    assert np.all(res.flags[1:n] & Flag.CALIBRATING)


# ---------------------------------------------------------------------------------------------
# the initial rest

REST_BIAS = np.radians([0.3, -0.2, 0.25])


def _rest_then_turn(rate: float, density_dps_rthz: float, alpha_dps2: float, seed: int = 41,
                    rest_s: float = 3.0, after_s: float = 1.0):
    """At rest for ``rest_s``, then turning about x at a rate that grows by ``alpha_dps2``
    per second; the gyro with REST_BIAS and white noise of that density (per sample
    ``density·√(rate/2)``, as the simulator's)."""
    rng = np.random.default_rng(seed)
    n = int((rest_s + after_s) * rate)
    t = np.arange(n) / rate
    w = np.zeros((n, 3))
    w[:, 0] = np.radians(alpha_dps2) * np.clip(t - rest_s, 0.0, None)
    q = np.empty((n, 4))
    q[0] = euler_to_quat(TRUTH_EULER)
    for k in range(1, n):
        q[k] = quat_multiply(q[k - 1], quat_from_rotvec(0.5 * (w[k - 1] + w[k]) / rate))
    acc, mag = sensors(q, rng, 0.02, 0.002)
    sigma = np.radians(density_dps_rthz) * np.sqrt(rate / 2.0)
    gyr = w + REST_BIAS + rng.normal(scale=sigma, size=(n, 3))
    return gyr, acc, mag


def _rest_bias_error_dps(name, rate, gyr, acc, mag):
    f = make_filter(name, rate)
    res = f.run(gyr, acc, mag)
    rest_s = np.count_nonzero(res.flags & Flag.CALIBRATING) / rate
    return rest_s, np.degrees(np.linalg.norm(f._buf["s"][0]["bias"] - REST_BIAS))


@pytest.mark.parametrize("name", NAMES)
def test_a_noisy_gyro_at_1khz_keeps_its_rest_calibration(name):
    """An ADIS16405's gyro (0.05 °/s/√Hz) at 1 kHz: its noise alone leaves the rest's tolerance
    every twentieth sample, which ended the rest within milliseconds, with no bias taken. The
    low-passed test keeps the whole rest; the bias is then the noise's mean over it
    (0.05/√6 ≈ 0.02 °/s per axis)."""
    rest_s, err = _rest_bias_error_dps(name, 1000.0, *_rest_then_turn(1000.0, 0.05, 20.0))
    assert 2.8 < rest_s < 3.3
    assert err < 0.08


@pytest.mark.parametrize("name", NAMES)
def test_the_start_of_a_motion_is_not_taken_for_bias(name):
    """A rotation starting at 20 °/s²: the rest's test sees it ~0.1 s late (the tolerance and
    the low-pass's lag), so the bias leaves out the rest's last 2–4 low-pass time constants.
    Before (a per-sample test, the rest's mean taken to its end) it was 0.067 °/s on x."""
    rest_s, err = _rest_bias_error_dps(name, RATE, *_rest_then_turn(RATE, 0.005, 20.0))
    assert 3.0 < rest_s < 3.3
    assert err < 0.01


# ---------------------------------------------------------------------------------------------
# magnetometer delay


def _turning(n: int, rate: float, delay_samples: int, seed: int = 31):
    """A tilted sensor turning about the vertical at 2 rad/s with a wobble; the magnetometer
    sample k measured the field of sample k − delay_samples."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    q0 = euler_to_quat([0.3, -0.2, 0.0])
    w = np.stack([0.4 * np.sin(2.1 * t), 0.3 * np.cos(1.3 * t), 2.0 + 0.5 * np.sin(0.7 * t)], 1)
    q = np.empty((n, 4))
    q[0] = q0
    for k in range(1, n):
        q[k] = quat_multiply(q[k - 1], quat_from_rotvec(w[k] / rate))
    acc, mag = sensors(q)
    gyr = w + rng.normal(scale=0.001, size=w.shape)
    delayed = np.concatenate([np.repeat(mag[:1], delay_samples, 0), mag[:n - delay_samples]])
    return t, gyr, acc, delayed, mag, q


def _angle(a, b):
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.arccos(np.clip(np.sum(a * b, 1), -1, 1))


def test_compensate_mag_delay_recovers_the_field():
    rate, d = 285.714, 4
    t, gyr, _, delayed, mag, _ = _turning(3000, rate, d)
    dts = np.full(len(t), 1.0 / rate)
    comp = compensate_mag_delay(gyr, delayed, dts, d / rate)
    tail = slice(50, None)
    before = _angle(delayed[tail], mag[tail])
    after = _angle(comp[tail], mag[tail])
    assert np.median(before) > 0.01  # ≈ 2 rad/s × 14 ms, less the part along the axis
    # what is left: the gyro noise and the rate's change within a sample
    assert np.max(after) < 0.02 * np.median(before), (np.max(after), np.median(before))
    # delay 0 is the identity, bit for bit
    np.testing.assert_array_equal(compensate_mag_delay(gyr, delayed, dts, 0.0), delayed)
    with pytest.raises(ValueError, match="mag_delay_s"):
        compensate_mag_delay(gyr, delayed, dts, 0.5)
    with pytest.raises(ValueError, match="gyro history"):
        compensate_mag_delay(gyr, delayed, np.full(len(t), 1e-4), 0.05)


def _heading_rms_deg(q_est, q_true, skip):
    yaw_err = quat_to_euler(quat_multiply(q_est, quat_conj(q_true)))[skip:, 2]
    return float(np.degrees(np.sqrt(np.mean(np.angle(np.exp(1j * yaw_err)) ** 2))))


FAST_MAG = {"gauss_newton": {"tau_s": 0.2}, "madgwick": {"beta_rad_s": 0.5},
            "ekf_quaternion": {"mag_noise": 0.05}, "ekf_dcm": {"mag_noise": 0.05},
            "ekf_dcm_ext": {"mag_noise": 0.05},
            "eskf": {"heading_noise_rad_rts": 0.01, "mag_delay_adapt_s": 0.0}}


@pytest.mark.parametrize("name", NAMES)
def test_mag_delay_compensated_at_the_input(name):
    """Heading error from a magnetometer 4 samples late, with and without ``mag_delay_s``
    (filters that trust the magnetometer, so that its lag shows in the heading)."""
    rate, d = 285.714, 4
    t, gyr, acc, delayed, _, q = _turning(4000, rate, d)
    base = {"gyro_bias_from_rest": False, **FAST_MAG.get(name, {})}
    q0 = q[0]
    late = make_filter(name, rate, base, quat0=q0).run(gyr, acc, delayed)
    fixed = make_filter(name, rate, {**base, "mag_delay_s": d / rate}, quat0=q0).run(
        gyr, acc, delayed)
    e_late = _heading_rms_deg(late.quat, q, 500)
    e_fixed = _heading_rms_deg(fixed.quat, q, 500)
    assert e_late > 0.3
    assert e_fixed < 0.3 * e_late, (e_late, e_fixed)


@pytest.mark.parametrize("name", NAMES)
def test_mag_delay_zero_is_bit_identical(name):
    rate = 200.0
    t, gyr, acc, _, mag, _ = _turning(600, rate, 0)
    a = make_filter(name, rate).run(gyr, acc, mag, timestamps_s=t)
    b = make_filter(name, rate, {"mag_delay_s": 0.0}).run(gyr, acc, mag, timestamps_s=t)
    np.testing.assert_array_equal(a.quat, b.quat)
    np.testing.assert_array_equal(a.flags, b.flags)


def test_mag_delay_validated():
    with pytest.raises(ValueError, match="mag_delay_s"):
        make_filter("madgwick", 100.0, {"mag_delay_s": 0.2})
    with pytest.raises(ValueError, match="gyro history"):
        make_filter("madgwick", 10_000.0, {"mag_delay_s": 0.05})


# ---------------------------------------------------------------------------------------------
# the named state


@pytest.mark.parametrize("name", NAMES)
def test_state_snapshot_is_named_and_documented(name):
    rng = np.random.default_rng(41)
    n = 600
    q_true = np.tile(euler_to_quat(TRUTH_EULER), (n, 1))
    acc, mag = sensors(q_true, rng, 0.02, 0.002)
    bias = np.array([0.01, 0.0, -0.01])
    gyr = bias + rng.normal(scale=0.001, size=(n, 3))
    f = make_filter(name, RATE, {"rest_max_s": 1.0})
    res = f.run(gyr, acc, mag)
    st = f.state()
    np.testing.assert_array_equal(st.quat, res.quat[-1])
    np.testing.assert_allclose(st.gyro_bias_rad_s, bias, atol=1e-3)
    assert st.phase == "running" and st.flags == res.flags[-1]
    assert st.acc_innovation < 0.05 and st.mag_innovation < 0.05
    assert all(st.doc(k) for k in st), [k for k in st if not st.doc(k)]
    assert "bias" in st.describe()
    # a snapshot: later samples do not change it
    before = {k: np.copy(st[k]) for k in st}
    f.run(gyr[:50] + 1.0, acc[:50], mag[:50])
    for k in st:
        np.testing.assert_array_equal(st[k], before[k])
    if name.startswith("ekf"):
        P = st.P if name == "ekf_quaternion" else st.P_tilt
        np.testing.assert_array_equal(P, P.T)
        assert np.linalg.eigvalsh(P).min() > 0
    if name in ("ekf_dcm", "ekf_dcm_ext"):
        dip = np.arcsin(M_NED[2] / np.linalg.norm(M_NED))
        assert st.mag_ref_dip == pytest.approx(dip, abs=0.01) and st.has_mag_ref
        # the tilt row is gravity's direction in the body
        down = quat_rotate(quat_conj(q_true[-1]), [0.0, 0.0, 1.0])
        np.testing.assert_allclose(st.x_tilt[0:3], down, atol=0.01)
