"""Behaviour of every attitude filter variant against analytic truth.

Sensor data are generated from a known attitude history: the accelerometer measures specific
force ``Rᵀ·[0, 0, −g]`` (NED), the magnetometer ``Rᵀ·m_NED``, the gyro the body rate.
"""

from __future__ import annotations

import numpy as np
import pydantic
import pytest
from triax.services.estimate import VARIANTS, Flag, make_filter

from triax.conventions import (
    GRAVITY_M_S2,
    euler_to_quat,
    ned_to_enu,
    quat_angle,
    quat_conj,
    quat_from_rotvec,
    quat_multiply,
    quat_rotate,
)

RATE = 200.0
M_NED = np.array([0.2, 0.0, 0.45])
TRUTH_EULER = np.radians([20.0, -10.0, 30.0])


#: every variant (one module each in services/estimate/variants/)
NAMES = list(VARIANTS)
MODES = ["6D", "9D"]

#: faster corrections for the convergence-from-a-wrong-start test only (the defaults trust the
#: gyro for tens of seconds; ekf_quaternion has no process noise on q, so its gain decays ~1/t)
FAST = {
    "gauss_newton": {"tau_s": 0.5},
    "madgwick": {"beta_rad_s": 0.3},
    "ekf_quaternion": {"mag_noise": 0.1},
}


# ---------------------------------------------------------------------------------------------
# helpers


def sensors(q, rng=None, acc_std=0.0, mag_std=0.0):
    """Accelerometer (specific force) and magnetometer readings of body→NED attitudes q."""
    q = np.atleast_2d(q)
    qc = quat_conj(q)
    acc = quat_rotate(qc, np.broadcast_to([0.0, 0.0, -GRAVITY_M_S2], q.shape[:-1] + (3,)))
    mag = quat_rotate(qc, np.broadcast_to(M_NED, q.shape[:-1] + (3,)))
    if rng is not None:
        acc = acc + rng.normal(scale=acc_std, size=acc.shape)
        mag = mag + rng.normal(scale=mag_std, size=mag.shape)
    return acc, mag


def const_rate_truth(q0, w_body, t):
    """q(t) = q0 ⊗ exp(½·ω·t) for a constant body rate ω."""
    return quat_multiply(q0, quat_from_rotvec(np.asarray(w_body) * np.asarray(t)[:, None]))


def att_err_deg(q_est, q_true):
    return np.degrees(quat_angle(quat_multiply(quat_conj(q_est), q_true)))


def tilt_err_deg(q_est, q_true):
    """Angle between estimated and true gravity directions in the body (roll/pitch only)."""
    down = np.array([0.0, 0.0, 1.0])
    ge = quat_rotate(quat_conj(np.atleast_2d(q_est)), down)
    gt = quat_rotate(quat_conj(np.atleast_2d(q_true)), down)
    return np.degrees(np.arccos(np.clip(np.sum(ge * gt, axis=-1), -1.0, 1.0)))


def err_deg(mode, q_est, q_true):
    return att_err_deg(q_est, q_true) if mode == "9D" else tilt_err_deg(q_est, q_true)


def random_motion(n, rng):
    """Smooth, realistic motion: body rate a sum of sinusoids (≈ 1 rad/s), its exact attitude
    integrated finely, plus small sensor noise."""
    t = np.arange(n) / RATE
    w = np.zeros((n, 3))
    for axis in range(3):
        for _ in range(3):
            f, a, ph = rng.uniform(0.1, 1.5), rng.uniform(0.1, 0.5), rng.uniform(0, 2 * np.pi)
            w[:, axis] += a * np.sin(2 * np.pi * f * t + ph)
    q = np.empty((n, 4))
    q[0] = euler_to_quat(TRUTH_EULER)
    for k in range(1, n):
        q[k] = quat_multiply(q[k - 1], quat_from_rotvec(w[k] / RATE))
    acc, mag = sensors(q, rng, 0.05, 0.005)
    gyr = w + rng.normal(scale=0.003, size=w.shape)
    return t, gyr, acc, mag, q


def mag_or_none(mode, mag):
    return mag if mode == "9D" else None


# ---------------------------------------------------------------------------------------------
# convergence and tracking


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_static_convergence_from_wrong_start(name, mode):
    """At rest with a tilted, yawed attitude, starting from the identity (≈ 38° off).

    The start must be forgotten entirely: nothing derived from quat0 (e.g. a magnetic reference
    taken with the wrong tilt) may bias the converged attitude."""
    rng = np.random.default_rng(1)
    n = int(30 * RATE)
    q_true = np.tile(euler_to_quat(TRUTH_EULER), (n, 1))
    acc, mag = sensors(q_true, rng, 0.02, 0.002)
    gyr = rng.normal(scale=0.002, size=(n, 3))
    params = {"gyro_bias_from_rest": False, **FAST.get(name, {})}
    f = make_filter(name, RATE, params=params, quat0=[1.0, 0.0, 0.0, 0.0])
    res = f.run(gyr, acc, mag_or_none(mode, mag))
    assert np.all(np.isfinite(res.quat))
    assert err_deg(mode, res.quat[:1], q_true[:1])[0] > 10.0  # it really started off
    tail = slice(int(25 * RATE), n)
    assert err_deg(mode, res.quat[tail], q_true[tail]).max() < 1.0


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_static_default_init_from_rest(name, mode):
    """Default start (rest calibration, TRIAD from the mean accel/mag): right almost at once."""
    rng = np.random.default_rng(2)
    n = int(4 * RATE)
    q_true = np.tile(euler_to_quat(TRUTH_EULER), (n, 1))
    acc, mag = sensors(q_true, rng, 0.02, 0.002)
    gyr = rng.normal(scale=0.002, size=(n, 3))
    res = make_filter(name, RATE).run(gyr, acc, mag_or_none(mode, mag))
    after = slice(int(0.1 * RATE), n)
    assert err_deg(mode, res.quat[after], q_true[after]).max() < 1.0
    assert np.all(res.flags[after] & Flag.CALIBRATING)  # still at rest: calibrating


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("name", NAMES)
def test_constant_rate_rotation(name, mode, axis):
    """1 rad/s about one body axis for 5 s from a tilted start vs q0 ⊗ exp(½ωt).

    A sign error in the gyro integration or the accel/mag model gives tens of degrees; the
    tolerance leaves room for one sample of lead/lag (0.29° at 1 rad/s, 200 Hz)."""
    n = int(5 * RATE)
    t = np.arange(n) / RATE
    w = np.zeros(3)
    w[axis] = 1.0
    q0 = euler_to_quat(TRUTH_EULER)
    q_true = const_rate_truth(q0, w, t)
    acc, mag = sensors(q_true)
    gyr = np.tile(w, (n, 1))
    f = make_filter(name, RATE, params={"gyro_bias_from_rest": False}, quat0=q0)
    res = f.run(gyr, acc, mag_or_none(mode, mag))
    # with a perfect gyro and a correct start, yaw is right in 6D as well
    assert att_err_deg(res.quat, q_true).max() < 1.0


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_gyro_bias_from_rest(name, mode):
    """A constant gyro bias, 2 s at rest then rotation: the rest mean is the bias, and with it
    removed the rotation is tracked."""
    rng = np.random.default_rng(3)
    bias = np.array([0.012, -0.02, 0.008])
    n_rest, n_move = int(2 * RATE), int(3 * RATE)
    q0 = euler_to_quat(TRUTH_EULER)
    w = np.array([0.3, -0.6, 0.8])
    t_move = np.arange(1, n_move + 1) / RATE
    q_true = np.concatenate([np.tile(q0, (n_rest, 1)), const_rate_truth(q0, w, t_move)])
    acc, mag = sensors(q_true, rng, 0.02, 0.002)
    gyr_std = 0.004
    gyr = np.concatenate([np.zeros((n_rest, 3)), np.tile(w, (n_move, 1))]) + bias
    gyr = gyr + rng.normal(scale=gyr_std, size=gyr.shape)
    f = make_filter(name, RATE, params={"gyro_bias_from_rest": True})
    res = f.run(gyr, acc, mag_or_none(mode, mag))
    # the mean of n_rest noisy samples: std gyr_std/√n_rest ≈ 2e-4 rad/s
    np.testing.assert_allclose(f.gyro_bias_rad_s, bias, atol=5 * gyr_std / np.sqrt(n_rest))
    assert np.all(res.flags[1:n_rest] & Flag.CALIBRATING)
    assert not np.any(res.flags[n_rest:] & Flag.CALIBRATING)
    assert err_deg(mode, res.quat, q_true).max() < 1.5


@pytest.mark.parametrize("name", NAMES)
def test_uncorrected_bias_would_show(name):
    """Control for the bias test: without the rest calibration a 6D yaw drifts by bias·t
    (the test above can fail)."""
    n = int(4 * RATE)
    bias_z = 0.02
    q0 = euler_to_quat([0.0, 0.0, 0.0])
    acc, _ = sensors(np.tile(q0, (n, 1)))
    gyr = np.tile([0.0, 0.0, bias_z], (n, 1))
    f = make_filter(name, RATE, params={"gyro_bias_from_rest": False}, quat0=q0)
    res = f.run(gyr, acc)
    yaw_drift = np.degrees(res.euler_rad[-1, 2])
    assert yaw_drift == pytest.approx(np.degrees(bias_z * n / RATE), rel=0.05)


# ---------------------------------------------------------------------------------------------
# bad input


def _motion_with_faults(rng, n=600):
    t, gyr, acc, mag, q = random_motion(n, rng)
    gyr, acc, mag = gyr.copy(), acc.copy(), mag.copy()
    bad = {100, 101, 250, 333, 400}
    gyr[100, 0] = np.nan
    gyr[101] = np.inf
    acc[250, 2] = np.nan
    acc[333, 1] = -np.inf
    gyr[400, 1], acc[400, 0] = np.nan, np.nan
    return t, gyr, acc, mag, q, sorted(bad)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_nan_inf_gyro_accel_held(name, mode):
    rng = np.random.default_rng(4)
    _, gyr, acc, mag, _, bad = _motion_with_faults(rng)
    res = make_filter(name, RATE).run(gyr, acc, mag_or_none(mode, mag))
    assert np.all(np.isfinite(res.quat))
    np.testing.assert_allclose(np.linalg.norm(res.quat, axis=1), 1.0, atol=1e-9)
    held = np.flatnonzero(res.flags & Flag.HELD)
    assert held.tolist() == bad
    for k in bad:
        np.testing.assert_array_equal(res.quat[k], res.quat[k - 1])
    assert not np.any(res.flags & Flag.UNINITIALISED)


@pytest.mark.parametrize("name", NAMES)
def test_nan_mag_flags_no_mag(name):
    rng = np.random.default_rng(5)
    _, gyr, acc, mag, _ = random_motion(600, rng)
    mag = mag.copy()
    bad = [150, 151, 152, 300, 450]
    mag[150:153] = np.nan
    mag[300, 2] = np.inf
    mag[450] = 0.0  # a zero field has no direction either
    res = make_filter(name, RATE).run(gyr, acc, mag)
    assert np.all(np.isfinite(res.quat))
    no_mag = np.flatnonzero(res.flags & Flag.NO_MAG)
    assert no_mag.tolist() == bad
    assert not np.any(res.flags & Flag.HELD)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_zero_accel_is_finite(name, mode):
    rng = np.random.default_rng(6)
    _, gyr, acc, mag, q_true = random_motion(600, rng)
    acc = acc.copy()
    acc[300:305] = 0.0
    res = make_filter(name, RATE).run(gyr, acc, mag_or_none(mode, mag))
    assert np.all(np.isfinite(res.quat))
    assert np.all(res.flags[300:305] & Flag.ACC_REJECTED)
    assert not np.any(res.flags & Flag.HELD)
    # five samples of gyro alone change little
    assert err_deg(mode, res.quat[-1:], q_true[-1:])[0] < 3.0


@pytest.mark.parametrize("name", NAMES)
def test_first_samples_invalid_uninitialised(name):
    rng = np.random.default_rng(7)
    _, gyr, acc, mag, q_true = random_motion(400, rng)
    gyr, acc = gyr.copy(), acc.copy()
    gyr[0] = np.nan
    acc[1] = np.nan
    acc[2] = 0.0  # a zero accelerometer cannot initialise either
    res = make_filter(name, RATE).run(gyr, acc, mag)
    for k in range(3):
        assert res.flags[k] & Flag.UNINITIALISED
        assert res.flags[k] & Flag.HELD
        np.testing.assert_array_equal(res.quat[k], [1.0, 0.0, 0.0, 0.0])
    assert not np.any(res.flags[3:] & Flag.UNINITIALISED)
    assert np.all(np.isfinite(res.quat))
    assert att_err_deg(res.quat[-1:], q_true[-1:])[0] < 3.0


@pytest.mark.parametrize("name", NAMES)
def test_non_increasing_timestamp_held(name):
    rng = np.random.default_rng(8)
    t, gyr, acc, mag, _ = random_motion(300, rng)
    t = t.copy()
    t[150] = t[149]  # duplicate → dt = 0
    t[200] = t[199] - 0.001  # going back → dt < 0, and the next dt is larger
    res = make_filter(name, RATE).run(gyr, acc, mag, timestamps_s=t)
    assert np.flatnonzero(res.flags & Flag.HELD).tolist() == [150, 200]
    assert np.all(np.isfinite(res.quat))


# ---------------------------------------------------------------------------------------------
# run() and update() are the same computation


def _dts_like_run(t):
    dts = np.empty(len(t))
    dts[1:] = np.diff(t)
    dts[0] = np.median(dts[1:][dts[1:] > 0])
    return dts


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_run_equals_update_irregular_timestamps(name, mode):
    rng = np.random.default_rng(9)
    _, gyr, acc, mag, _, _ = _motion_with_faults(rng, n=500)
    mag = mag.copy()
    mag[222] = np.nan
    t = np.cumsum(rng.uniform(0.6, 1.4, size=len(gyr)) / RATE)
    m = mag_or_none(mode, mag)
    batch = make_filter(name, RATE).run(gyr, acc, m, timestamps_s=t)
    f = make_filter(name, RATE)
    dts = _dts_like_run(t)
    for k in range(len(gyr)):
        out = f.update(gyr[k], acc[k], None if m is None else m[k], dt=dts[k])
        np.testing.assert_allclose(out.quat, batch.quat[k], rtol=0, atol=1e-12)
        assert out.flags == batch.flags[k]


@pytest.mark.parametrize("name", NAMES)
def test_run_equals_update_constant_rate(name):
    rng = np.random.default_rng(10)
    _, gyr, acc, mag, _ = random_motion(400, rng)
    batch = make_filter(name, RATE).run(gyr, acc, mag)
    f = make_filter(name, RATE)
    singles = np.array([f.update(gyr[k], acc[k], mag[k]).quat for k in range(len(gyr))])
    np.testing.assert_allclose(singles, batch.quat, rtol=0, atol=1e-12)
    # the state carries over between batches
    g = make_filter(name, RATE)
    first = g.run(gyr[:150], acc[:150], mag[:150])
    second = g.run(gyr[150:], acc[150:], mag[150:])
    np.testing.assert_allclose(np.concatenate([first.quat, second.quat]), batch.quat,
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_reset_restarts(name):
    rng = np.random.default_rng(11)
    _, gyr, acc, mag, _ = random_motion(300, rng)
    f = make_filter(name, RATE)
    a = f.run(gyr, acc, mag)
    f.reset()
    b = f.run(gyr, acc, mag)
    np.testing.assert_array_equal(a.quat, b.quat)
    np.testing.assert_array_equal(a.flags, b.flags)


# ---------------------------------------------------------------------------------------------
# timestamps and frames


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_irregular_timestamps_use_real_dt(name, mode):
    """Rotation about the earth vertical from a tilted start: in 6D the heading comes from the
    gyro alone, so integrating with the nominal 1/rate instead of the real dt (mean 1/150 s)
    would be off by tens of degrees."""
    rng = np.random.default_rng(12)
    n = 800
    t = np.cumsum(rng.uniform(0.5, 1.5, size=n) / 150.0)
    t -= t[0]
    q0 = euler_to_quat(TRUTH_EULER)
    w_earth = np.array([0.0, 0.0, 1.2])
    w_body = quat_rotate(quat_conj(q0), w_earth)  # constant in the body for this motion
    q_true = const_rate_truth(q0, w_body, t)
    acc, mag = sensors(q_true)
    gyr = np.tile(w_body, (n, 1))
    f = make_filter(name, RATE, params={"gyro_bias_from_rest": False}, quat0=q0)
    res = f.run(gyr, acc, mag_or_none(mode, mag), timestamps_s=t)
    # the first sample integrates one median interval (run's convention); allow that lead
    assert att_err_deg(res.quat, q_true).max() < 1.5
    # control: with the nominal rate the 6D heading is far off
    if mode == "6D":
        g = make_filter(name, RATE, params={"gyro_bias_from_rest": False}, quat0=q0)
        wrong = g.run(gyr, acc)
        assert att_err_deg(wrong.quat[-1:], q_true[-1:])[0] > 20.0


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", NAMES)
def test_enu_output_is_ned_converted(name, mode):
    rng = np.random.default_rng(13)
    _, gyr, acc, mag, _ = random_motion(400, rng)
    m = mag_or_none(mode, mag)
    ned = make_filter(name, RATE, frame="NED").run(gyr, acc, m)
    enu = make_filter(name, RATE, frame="ENU").run(gyr, acc, m)
    np.testing.assert_allclose(enu.quat, ned_to_enu(ned.quat), atol=1e-12)
    np.testing.assert_array_equal(enu.flags, ned.flags)
    # quat0 is given in the filter's own frame
    q0_ned = euler_to_quat(TRUTH_EULER)
    p = {"gyro_bias_from_rest": False}
    a = make_filter(name, RATE, p, frame="NED", quat0=q0_ned).run(gyr, acc, m)
    b = make_filter(name, RATE, p, frame="ENU", quat0=ned_to_enu(q0_ned)).run(gyr, acc, m)
    # the same rotations (q and −q are one rotation)
    dot = np.abs(np.sum(b.quat * ned_to_enu(a.quat), axis=1))
    np.testing.assert_allclose(dot, 1.0, atol=1e-12)
    # and update() agrees with run() in ENU
    f = make_filter(name, RATE, frame="ENU")
    out = [f.update(gyr[k], acc[k], None if m is None else m[k]).quat for k in range(5)]
    np.testing.assert_allclose(out, enu.quat[:5], atol=1e-12)


def test_enu_physical_meaning():
    """A level sensor with body x pointing north: in ENU body x maps to +y (north)."""
    name = NAMES[0]
    n = 50
    q_true = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    acc, mag = sensors(q_true)
    res = make_filter(name, RATE, frame="ENU").run(np.zeros((n, 3)), acc, mag)
    x_enu = quat_rotate(res.quat[-1], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(x_enu, [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(quat_rotate(res.quat[-1], [0.0, 0.0, 1.0]), [0, 0, -1], atol=1e-6)


# ---------------------------------------------------------------------------------------------
# parameters


@pytest.mark.parametrize("name", NAMES)
def test_unknown_parameter_rejected(name):
    with pytest.raises(pydantic.ValidationError):
        make_filter(name, RATE, params={"no_such_parameter": 1.0})
    with pytest.raises(pydantic.ValidationError):
        make_filter(name, RATE, params={"rest_max_s": -1.0})


@pytest.mark.parametrize("name", NAMES)
def test_params_hash(name):
    a = make_filter(name, RATE)
    b = make_filter(name, RATE, params={})
    c = make_filter(name, RATE, params={"rest_max_s": 7.5})
    assert a.params_hash() == b.params_hash()
    assert a.params_hash() != c.params_hash()
    # every own parameter changes the hash
    for field, info in type(a.params).model_fields.items():
        value = getattr(a.params, field)
        if isinstance(value, bool):
            new = not value
        elif isinstance(value, int):
            new = value + 1 if info.metadata is None else value + 1
            try:
                type(a.params)(**{field: new})
            except pydantic.ValidationError:
                new = value - 1
        else:
            new = value * 1.5 + 0.01
        d = make_filter(name, RATE, params={field: new})
        assert d.params_hash() != a.params_hash(), field


def test_every_variant_tested():
    """The thesis's five variants are found (one module each) and in the thesis's order."""
    assert NAMES[:5] == ["gauss_newton", "madgwick", "ekf_quaternion", "ekf_dcm", "ekf_dcm_ext"]
