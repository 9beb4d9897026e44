"""``eskf``: its mechanisms on simulated data with known truth, and its Jacobians against finite
differences. (The interface, bad-input and run/update rules are in test_filters.py, which runs
every variant.)"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit
from test_filters import M_NED, RATE, TRUTH_EULER, random_motion, sensors, tilt_err_deg
from triax.services.estimate import Flag, make_filter
from triax.services.estimate.variants import eskf as E

from triax.conventions import (
    GRAVITY_M_S2,
    euler_to_quat,
    quat_conj,
    quat_from_rotvec,
    quat_multiply,
    quat_rotate,
    quat_to_matrix,
)

DEG = math.pi / 180.0


def heading_err_deg(q_est, q_true):
    """Error about the earth vertical (BROAD's heading error), degrees."""
    e = quat_multiply(np.atleast_2d(q_est), quat_conj(np.atleast_2d(q_true)))
    return np.degrees(2.0 * np.arctan2(np.abs(e[:, 3]), np.abs(e[:, 0])))


def motion(seconds, seed=0, rest_s=2.0):
    """Random smooth rotation after a rest, exact attitude, sensor noise; (gyr, acc, mag, q)."""
    rng = np.random.default_rng(seed)
    n_rest, n = int(rest_s * RATE), int(seconds * RATE)
    _, gyr, acc, mag, q = random_motion(n - n_rest, rng)
    q0 = q[0]
    acc0, mag0 = sensors(np.tile(q0, (n_rest, 1)), rng, 0.05, 0.005)
    gyr0 = rng.normal(scale=0.003, size=(n_rest, 3))
    return (np.vstack([gyr0, gyr]), np.vstack([acc0, acc]), np.vstack([mag0, mag]),
            np.vstack([np.tile(q0, (n_rest, 1)), q]))


# ---------------------------------------------------------------------------------------------
# gyro bias


@pytest.mark.parametrize("mode", ["6D", "9D"])
def test_bias_learned_at_rest(mode):
    """No initial calibration (gyro_bias_from_rest off): the filter's own rest detection
    learns a 0.5°/s bias within seconds; without it (rest_detect_min_s huge) it stays."""
    rng = np.random.default_rng(1)
    n = int(12 * RATE)
    q = np.tile(euler_to_quat(TRUTH_EULER), (n, 1))
    acc, mag = sensors(q, rng, 0.02, 0.002)
    bias = np.array([0.3, -0.5, 0.4]) * DEG
    gyr = bias + rng.normal(scale=0.002, size=(n, 3))
    m = mag if mode == "9D" else None
    f = make_filter("eskf", RATE, {"gyro_bias_from_rest": False})
    res = f.run(gyr, acc, m)
    np.testing.assert_allclose(f.gyro_bias_rad_s, bias, atol=0.01 * DEG)
    assert tilt_err_deg(res.quat[-1:], q[-1:])[0] < 0.2
    g = make_filter("eskf", RATE, {"gyro_bias_from_rest": False, "rest_detect_min_s": 1e9})
    g.run(gyr, acc, m)
    assert np.abs(g.gyro_bias_rad_s - bias).max() > 0.2 * DEG


def test_bias_learned_at_rest_from_a_noisy_gyro_at_1khz():
    """The same with an ADIS16405's gyro noise (0.05 °/s/√Hz) at 1 kHz, 1.0 °/s per sample:
    compared sample by sample with the 2 °/s threshold, the noise alone broke the rests, and
    after 12 s 0.22 °/s of the bias was left; the rest test's fast low-pass
    (rest_detect_fast_tau_s) averages it."""
    rate = 1000.0
    rng = np.random.default_rng(2)
    n = int(12 * rate)
    q = np.tile(euler_to_quat(TRUTH_EULER), (n, 1))
    acc, mag = sensors(q, rng, 0.02, 0.002)
    bias = np.array([0.3, -0.5, 0.4]) * DEG
    gyr = bias + rng.normal(scale=0.05 * DEG * np.sqrt(rate / 2), size=(n, 3))
    f = make_filter("eskf", rate, {"gyro_bias_from_rest": False})
    f.run(gyr, acc, mag)
    np.testing.assert_allclose(f.gyro_bias_rad_s, bias, atol=0.05 * DEG)


@pytest.mark.parametrize("mag_updates_gyro", [False, True])
def test_bias_learned_in_motion(mag_updates_gyro):
    """A 0.5°/s bias on every axis that appears after the rest calibration, while the sensor
    turns. By default only the tilt measurement reaches the bias (the magnetometer must not
    reach roll and pitch through it), so the bias is learned as the body turns each axis
    through the horizontal: after 60 s the error is under half; with mag_updates_gyro the
    heading measurement helps and every axis is within 0.1°/s. Tilt stays right either way.
    (Without bias states ekf_quaternion's tilt is off by 22° after 60 s of this.)"""
    gyr, acc, mag, q = motion(60.0, seed=2)
    bias = np.array([0.5, -0.5, 0.5]) * DEG
    n_rest = int(2 * RATE)
    g = gyr.copy()
    g[n_rest:] += bias
    f = make_filter("eskf", RATE, {"mag_updates_gyro": mag_updates_gyro})
    res = f.run(g, acc, mag)
    tail = slice(int(40 * RATE), None)
    err = f.gyro_bias_rad_s - bias
    if mag_updates_gyro:
        assert np.abs(err).max() < 0.1 * DEG
    else:
        assert np.linalg.norm(err) < 0.5 * np.linalg.norm(bias)
    assert tilt_err_deg(res.quat[tail], q[tail]).max() < 1.0


# ---------------------------------------------------------------------------------------------
# external acceleration


def test_external_acceleration_leaves_tilt_within_bound():
    """At rest, tilted, a 2 m/s² horizontal acceleration for 2 s (after the 10 s initial rest
    calibration): the accelerometer alone says 11.5°; the filter keeps tilt within 2.5°."""
    rng = np.random.default_rng(3)
    n = int(25 * RATE)
    t = np.arange(n) / RATE
    q = np.tile(euler_to_quat(TRUTH_EULER), (n, 1))
    a_ext = np.zeros((n, 3))
    a_ext[(t >= 15.0) & (t < 17.0), 0] = 2.0  # north, NED
    f_ned = a_ext + np.array([0.0, 0.0, -GRAVITY_M_S2])
    acc = quat_rotate(quat_conj(q), f_ned) + rng.normal(scale=0.02, size=(n, 3))
    _, mag = sensors(q, rng, 0.0, 0.002)
    gyr = rng.normal(scale=0.002, size=(n, 3))
    res = make_filter("eskf", RATE).run(gyr, acc, mag)
    raw = np.degrees(np.arctan2(2.0, GRAVITY_M_S2))
    assert raw > 11.0
    assert tilt_err_deg(res.quat, q).max() < 2.5


def test_a_shock_does_not_tilt_the_filter():
    """The simulated turntable (TN2-XYZ, 100 Hz) starts turning with a rate step, which its
    lever arm makes one ≈ 14 g accelerometer sample. Ungated, that sample entered the tilt
    low-pass and eskf's inclination reached 17° (5° RMS over the run); gated, it stays
    within 1.5°."""
    from triax.services.ingest.sim import simulate

    sim = simulate("TN2-XYZ", 100.0, 30.0, seed=1)
    dev = np.abs(np.linalg.norm(sim.acc, axis=1) - GRAVITY_M_S2)
    assert dev.max() > 100.0  # the shock is there
    mag = sim.mag_true / np.linalg.norm(sim.mag_true, axis=1, keepdims=True)

    def worst(params):
        res = make_filter("eskf", 100.0, params).run(sim.gyr, sim.acc, mag)
        return tilt_err_deg(res.quat, sim.quat_true_ned).max()

    assert worst(None) < 1.5
    assert worst({"acc_shock_m_s2": 1e9}) > 5.0  # what the gate prevents


# ---------------------------------------------------------------------------------------------
# magnetic disturbance


def _disturbed(field_of_t, seconds=50.0, seed=4):
    """Random motion whose magnetometer sees ``field_of_t(t)`` (NED) instead of M_NED."""
    gyr, acc, _, q = motion(seconds, seed)
    n = len(q)
    t = np.arange(n) / RATE
    fields = np.array([field_of_t(tt) for tt in t])
    mag = quat_rotate(quat_conj(q), fields)
    mag += np.random.default_rng(seed + 100).normal(scale=0.003, size=mag.shape)
    return gyr, acc, mag, q, t


def _clean_mag(q, seed):
    mag = quat_rotate(quat_conj(q), np.broadcast_to(M_NED, q.shape[:-1] + (3,)))
    return mag + np.random.default_rng(seed + 100).normal(scale=0.003, size=mag.shape)


def _rz(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("kind", ["magnet", "rotated"])
def test_magnetic_disturbance_leaves_roll_pitch_untouched(kind):
    """A 10 s disturbance: a magnet (the field's norm +60 %, dip +25°, detected) or the field
    turned 30° about the vertical (norm and dip unchanged: undetectable). Roll and pitch are
    those of the same run with a clean field, to 0.05°; heading stays within a bound."""
    magnet = np.array([0.3, 0.1, 0.35])

    def field(t):
        if not 20.0 <= t < 30.0:
            return M_NED
        return M_NED + magnet if kind == "magnet" else _rz(30.0) @ M_NED

    gyr, acc, mag, q, t = _disturbed(field)
    res = make_filter("eskf", RATE).run(gyr, acc, mag)
    clean = make_filter("eskf", RATE).run(gyr, acc, _clean_mag(q, 4))
    during = (t >= 20.0) & (t < 30.0)
    # roll/pitch: the body's gravity direction, disturbed run against clean run
    assert tilt_err_deg(res.quat, clean.quat).max() < 0.05
    bound = 2.0 if kind == "magnet" else 15.0
    assert heading_err_deg(res.quat, q).max() < bound
    if kind == "magnet":
        assert (res.flags[during] & Flag.MAG_DISTURBED).mean() > 0.9
    # recovery: a slow heading trust (the tuned heading noise) takes the turned field's error
    # back down over tens of seconds
    after = t > 45.0
    assert heading_err_deg(res.quat[after], q[after]).max() < (2.0 if kind == "magnet" else 7.0)


def test_turned_field_is_mostly_resisted():
    """The field turned 30° for 10 s, norm and dip unchanged (no detection can see it): the
    gyro is trusted, so the heading follows less than half of the turn."""
    def field(t):
        return _rz(30.0) @ M_NED if 20.0 <= t < 30.0 else M_NED

    gyr, acc, mag, q, t = _disturbed(field)
    during = (t >= 20.0) & (t < 30.0)
    res = make_filter("eskf", RATE).run(gyr, acc, mag)
    assert heading_err_deg(res.quat[during], q[during]).max() < 15.0


def test_permanent_field_change_is_accepted():
    """At 15 s the field changes for good (norm ×1.4, dip +12°) while the sensor keeps turning:
    first rejected (MAG_DISTURBED), accepted after mag_new_field_s of consistent rotation;
    then heading follows the new field again."""
    new = 1.4 * (np.array([[math.cos(12 * DEG), 0, -math.sin(12 * DEG)], [0, 1, 0],
                           [math.sin(12 * DEG), 0, math.cos(12 * DEG)]]) @ M_NED)

    def field(t):
        return new if t >= 15.0 else M_NED

    gyr, acc, mag, q, t = _disturbed(field, seconds=80.0)
    f = make_filter("eskf", RATE)
    res = f.run(gyr, acc, mag)
    dist = (res.flags & Flag.MAG_DISTURBED) != 0
    assert dist[(t > 16.0) & (t < 30.0)].mean() > 0.9
    accepted = t[(t > 16.0) & ~dist]
    assert accepted.size and 30.0 < accepted[0] < 45.0
    assert not dist[t > 50.0].any()
    late = t > 60.0
    assert heading_err_deg(res.quat[late], q[late]).max() < 2.0
    assert f.state().mag_ref[0] == pytest.approx(
        np.linalg.norm(new), rel=0.05)


# ---------------------------------------------------------------------------------------------
# 6D mode and the magnetometer delay


def test_6d_mode():
    gyr, acc, mag, q = motion(40.0, seed=5)
    res = make_filter("eskf", RATE).run(gyr, acc)
    assert np.all(res.flags & Flag.NO_MAG)
    assert tilt_err_deg(res.quat, q).max() < 1.0
    # heading from the gyro alone: the start's yaw is 0 (no magnetometer), then it drifts with
    # the gyro's noise and what the tilt corrections pass on through the bias correlations
    # (the optimal tilt update, kept by measurement: docs/filters.md) — slowly
    e = heading_err_deg(res.quat, q)
    assert e[0] == pytest.approx(np.degrees(TRUTH_EULER[2]), abs=1.0)
    assert np.abs(e - e[0]).max() < 3.0


def _delayed_mag(q, delay_s, seed=6):
    """The field of delay_s earlier, by interpolating the attitude history."""
    n = len(q)
    t = np.arange(n) / RATE
    src = np.clip((t - delay_s) * RATE, 0, n - 1)
    i0 = np.minimum(np.floor(src).astype(int), n - 2)
    f = src - i0
    m0 = quat_rotate(quat_conj(q[i0]), M_NED)
    m1 = quat_rotate(quat_conj(q[i0 + 1]), M_NED)
    m = m0 * (1 - f[:, None]) + m1 * f[:, None]
    return m + np.random.default_rng(seed).normal(scale=0.002, size=m.shape)


def test_online_delay_estimate_finds_a_known_delay():
    gyr, acc, _, q = motion(60.0, seed=7)
    d = 0.02
    mag = _delayed_mag(q, d)
    f = make_filter("eskf", RATE, {"mag_delay_adapt_s": 30.0})
    f.run(gyr, acc, mag)
    assert f.state().mag_delay_est_s == pytest.approx(d, abs=1.0 / RATE)
    g = make_filter("eskf", RATE, {"mag_delay_adapt_s": 30.0})
    g.run(gyr, acc, _delayed_mag(q, 0.0))
    assert abs(g.state().mag_delay_est_s) < 0.5 / RATE


# ---------------------------------------------------------------------------------------------
# Jacobians and the discrete covariance propagation


# the compiled pieces, called on one filter buffer (numba passes its records by reference)


@njit
def _predict(buf, gyr, dt):
    b = buf[0]
    E.coefficients(b.s, b.p, dt)
    E.predict(b.s, b.p, b.w, gyr, dt)


@njit
def _update_heading(buf, mx, my, mz, r):
    b = buf[0]
    E.update_heading(b.s, b.p, b.w, mx, my, mz, r)


@njit
def _inject(buf):
    b = buf[0]
    E.inject(b.s, b.p, b.w.dx)


def _setup(rng, params=None):
    """A buffer with a random attitude, bias and covariance; (params, buffer, q, state)."""
    p = E.EskfParams(**(params or {}))
    buf = E.VARIANT.layout.new_buffer(p)
    s = buf["s"][0]
    q = quat_from_rotvec(rng.normal(size=3))
    s["q"] = q
    s["bias_est"] = rng.normal(scale=0.01, size=3)
    A = rng.normal(size=(E.N, E.N))
    s["P"] = A @ A.T * 1e-3 + np.eye(E.N) * 1e-4
    return p, buf, q, s


@pytest.mark.parametrize("seed", range(5))
def test_predict_covariance_is_phi_p_phit_plus_q(seed):
    rng = np.random.default_rng(seed)
    p, buf, q, s = _setup(rng, {"gyro_rate_noise_rts": 0.01, "gyro_bias_walk": 1e-3})
    gyr = rng.normal(scale=2.0, size=3)
    dt = 0.01
    P0 = s["P"].copy()
    q0, b0 = q.copy(), s["bias_est"].copy()
    _predict(buf, gyr, dt)
    P = buf["s"][0]["P"]
    phi = E.transition_matrix(q0, b0, gyr, dt)
    Q = E.process_noise(p, q0, b0, gyr, dt)
    np.testing.assert_allclose(P, phi @ P0 @ phi.T + Q, rtol=1e-12, atol=1e-15)
    assert np.array_equal(P, P.T)


def _boxplus(q, b, dx):
    """The true state of a nominal state and an error: Exp(δθ) ⊗ q, b + δb."""
    return quat_multiply(quat_from_rotvec(dx[0:3]), q), b + dx[3:6]


def _boxminus(x, xn):
    """The error between a true and a nominal state."""
    e = quat_multiply(x[0], quat_conj(xn[0]))
    e = e if e[0] >= 0 else -e
    v = e[1:]
    sn = np.linalg.norm(v)
    th = v / sn * 2 * math.atan2(sn, e[0]) if sn > 1e-15 else 2 * v
    return np.concatenate([th, x[1] - xn[1]])


def _propagate(x, gyr, dt):
    """The nominal model, written independently: q ⊗ Exp((ω_m − b)dt)."""
    q, b = x
    return quat_multiply(q, quat_from_rotvec((gyr - b) * dt)), b


@pytest.mark.parametrize("seed", range(5))
def test_transition_matrix_vs_finite_differences(seed):
    """Φ against central differences of the nominal model through ⊞/⊟; first order in dt,
    so a small step, and the tolerance of the O(ω·dt²) terms Φ leaves out."""
    rng = np.random.default_rng(seed)
    q = quat_from_rotvec(rng.normal(size=3))
    b = rng.normal(scale=0.01, size=3)
    gyr, dt = rng.normal(scale=1.0, size=3), 1e-3
    xn = (q, b)
    xn1 = _propagate(xn, gyr, dt)

    def f(dx):
        return _boxminus(_propagate(_boxplus(*xn, dx), gyr, dt), xn1)

    eps = 1e-6
    J = np.empty((E.N, E.N))
    for j in range(E.N):
        d = np.zeros(E.N)
        d[j] = eps
        J[:, j] = (f(d) - f(-d)) / (2 * eps)
    phi = E.transition_matrix(q, b, gyr, dt)
    np.testing.assert_allclose(J, phi, atol=5 * np.abs(gyr).max() * dt * dt + 1e-8)


@pytest.mark.parametrize("seed", range(6))
def test_heading_measurement_jacobian(seed):
    """H of the heading update, ``[−tan dip, 0, 1, …, 1]``, against finite differences of
    −ψ(R̂·m_b) as a function of the attitude error (with the field fixed in the true frame)."""
    rng = np.random.default_rng(seed)
    q = quat_from_rotvec(rng.normal(size=3))
    dip = rng.uniform(-70, 70) * DEG
    m_e = np.array([math.cos(dip), 0.0, math.sin(dip)])

    def y(dth):
        # body field of the true attitude, seen through the nominal one
        R_true = quat_to_matrix(quat_multiply(quat_from_rotvec(dth), q))
        m_b = R_true.T @ m_e
        m = quat_to_matrix(q) @ m_b
        return -math.atan2(m[1], m[0])

    eps = 1e-7
    H = [(y(np.eye(3)[j] * eps) - y(-np.eye(3)[j] * eps)) / (2 * eps) for j in range(3)]
    np.testing.assert_allclose(H, [-math.tan(dip), 0.0, 1.0], atol=1e-6)
    # the filter uses exactly this row, h = e_θz − tan(dip)·e_θx, in a Schmidt update
    p, buf, qn, st = _setup(rng)
    st["q"] = q
    h = np.zeros(E.N)
    h[0], h[2] = -math.tan(dip), 1.0
    P0 = st["P"].copy()
    r = 0.01
    s = h @ P0 @ h + r
    # the earth-frame field the filter sees: where it should be, so the innovation is zero
    _update_heading(buf, m_e[0], m_e[1], m_e[2], r)
    P = buf["s"][0]["P"]
    k = P0 @ h / s
    k[0:2] = 0.0  # the Schmidt update: no gain on roll and pitch …
    k[3:6] = 0.0  # … nor on the gyro bias (mag_updates_gyro off)
    A = np.eye(E.N) - np.outer(k, h)
    np.testing.assert_allclose(P, A @ P0 @ A.T + r * np.outer(k, k), atol=1e-13)
    rest = [0, 1, 3, 4, 5]
    np.testing.assert_array_equal(P[np.ix_(rest, rest)], P0[np.ix_(rest, rest)])
    assert np.array_equal(buf["w"][0]["dx"], np.zeros(E.N))


@pytest.mark.parametrize("seed", range(6))
def test_tilt_measurement_jacobian(seed):
    """The tilt update measures δθx, δθy directly (H = unit rows): the rotation that takes the
    nominal earth-frame specific force to "up", as a function of the attitude error, has
    Jacobian [[1, 0, 0], [0, 1, 0]] at zero."""
    rng = np.random.default_rng(seed)
    q = quat_from_rotvec(rng.normal(size=3))
    up = np.array([0.0, 0.0, -1.0])

    def z(dth):
        R_true = quat_to_matrix(quat_multiply(quat_from_rotvec(dth), q))
        f_b = R_true.T @ up
        v = quat_to_matrix(q) @ f_b
        ax = np.cross(v, up)
        sn = np.linalg.norm(ax)
        ang = math.atan2(sn, float(v @ up))
        return (ax / sn * ang)[0:2] if sn > 1e-15 else np.zeros(2)

    eps = 1e-6
    J = np.array([(z(np.eye(3)[j] * eps) - z(-np.eye(3)[j] * eps)) / (2 * eps)
                  for j in range(3)]).T
    np.testing.assert_allclose(J, [[1, 0, 0], [0, 1, 0]], atol=1e-6)


def test_reset_jacobian_vs_finite_differences():
    """The reset ``P ← G P Gᵀ``, ``G = I + ½[δθ̂×]``: G is the derivative of the exact reset map
    δθ⁺(δθ) = log(Exp(δθ) ⊗ Exp(δθ̂)⁻¹) at δθ = δθ̂, to first order in δθ̂."""
    dth = np.array([0.01, -0.02, 0.015])

    def reset(d):
        e = quat_multiply(quat_from_rotvec(d), quat_conj(quat_from_rotvec(dth)))
        v = e[1:]
        sn = np.linalg.norm(v)
        return v / sn * 2 * math.atan2(sn, e[0]) if sn > 1e-15 else 2 * v

    eps = 1e-7
    G_fd = np.array([(reset(dth + np.eye(3)[j] * eps) - reset(dth - np.eye(3)[j] * eps))
                     / (2 * eps) for j in range(3)]).T
    rng = np.random.default_rng(0)
    p, buf, q, s = _setup(rng)
    P0 = s["P"].copy()
    buf["w"][0]["dx"][0:3] = dth
    _inject(buf)
    G = np.eye(E.N)
    G[0:3, 0:3] = G_fd
    np.testing.assert_allclose(buf["s"][0]["P"], G @ P0 @ G.T, atol=2e-4 * np.abs(P0).max())
    assert np.array_equal(buf["w"][0]["dx"], np.zeros(E.N))


def test_parameters_are_physical_one_set_for_any_rate():
    """The same motion sampled at 100 Hz and 400 Hz gives the same attitude (within what the
    sampling itself changes): no per-sample gains hide in the parameters."""
    out = {}
    for rate in (100.0, 400.0):
        n = int(30 * rate)
        t = np.arange(n) / rate
        w = np.stack([0.6 * np.sin(0.7 * t), 0.4 * np.cos(0.5 * t), 0.8 * np.sin(0.3 * t)], 1)
        q = np.empty((n, 4))
        q[0] = euler_to_quat(TRUTH_EULER)
        for k in range(1, n):
            q[k] = quat_multiply(q[k - 1], quat_from_rotvec(w[k] / rate))
        acc, mag = sensors(q)
        res = make_filter("eskf", rate).run(w, acc, mag)
        out[rate] = (res.quat[:: int(rate / 10)], q[:: int(rate / 10)])
    e100 = heading_err_deg(*out[100.0])
    e400 = heading_err_deg(*out[400.0])
    assert np.abs(e100 - e400).max() < 0.2


def test_state_snapshot_names_the_filter_estimates():
    """f.state(): the whole gyro bias (rest calibration + learned), the covariance, the field
    reference and the online delay, by name."""
    gyr, acc, mag, q = motion(20.0, seed=8)
    bias = np.array([0.2, -0.3, 0.1]) * DEG
    n_rest = int(2 * RATE)
    g = gyr.copy()
    g[n_rest:] += bias
    f = make_filter("eskf", RATE)
    f.run(g, acc, mag)
    st = f.state()
    learned = st.bias_est
    assert np.abs(learned).max() > 0.05 * DEG
    rest_bias = f._buf["s"][0]["bias"]
    np.testing.assert_allclose(st.gyro_bias_rad_s, rest_bias + learned)
    assert st.P.shape == (E.N, E.N) and np.all(np.linalg.eigvalsh(st.P) > 0)
    assert st.mag_ref[2] == 1.0 and 0.5 < st.mag_ref[0] / np.linalg.norm(M_NED) < 1.5
    assert "alpha_acc" not in st and "dx" not in st


def test_adaptive_tilt_trust_off_by_default_and_on_it_distrusts_a_sustained_acceleration():
    """``tilt_adapt_gain`` (Mehra's innovation-based tilt noise): 0 by default, and then the
    output is the one without the mechanism; on, a 10 s sustained 2 m/s² acceleration raises
    the innovation's mean square and tilts the filter less than the same noise floor alone."""
    rng = np.random.default_rng(5)
    n = int(40 * RATE)
    t = np.arange(n) / RATE
    q = np.tile(euler_to_quat(TRUTH_EULER), (n, 1))
    a_ext = np.zeros((n, 3))
    a_ext[(t >= 15.0) & (t < 25.0), 0] = 2.0  # north, NED, for 10 s
    f_ned = a_ext + np.array([0.0, 0.0, -GRAVITY_M_S2])
    acc = quat_rotate(quat_conj(q), f_ned) + rng.normal(scale=0.02, size=(n, 3))
    _, mag = sensors(q, rng, 0.0, 0.002)
    gyr = rng.normal(scale=0.002, size=(n, 3))
    assert E.EskfParams().tilt_adapt_gain == 0.0
    default = make_filter("eskf", RATE)
    res = default.run(gyr, acc, mag)
    assert default.state().tilt_innov_lp == 0.0
    off = make_filter("eskf", RATE, {"tilt_adapt_gain": 0.0, "tilt_adapt_tau_s": 0.5})
    np.testing.assert_array_equal(off.run(gyr, acc, mag).quat, res.quat)
    on = make_filter("eskf", RATE, {"tilt_adapt_gain": 1.0})
    k = int(20 * RATE)
    res_on = on.run(gyr[:k], acc[:k], mag[:k])
    assert on.state().tilt_innov_lp > 0.0
    during = (t[:k] >= 15.0)
    assert tilt_err_deg(res_on.quat[during], q[:k][during]).max() < \
        tilt_err_deg(res.quat[:k][during], q[:k][during]).max()
