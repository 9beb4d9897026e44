"""Every analytic Jacobian of the estimators against central finite differences of an
independently written model function."""

from __future__ import annotations

import math

import numpy as np
import pytest
from triax.services.estimate import dcm_rows, joseph
from triax.services.estimate import kernels as K
from triax.services.estimate.variants import ekf_quaternion
from triax.services.estimate.vector_obs import mag_reference, residual_jacobian

from triax.conventions import quat_from_rotvec, quat_rotate, quat_to_matrix

STEP = 1e-6


def _random_unit(rng, n):
    v = rng.normal(size=n)
    return v / np.linalg.norm(v)


def _fd_jacobian(f, x, step=STEP):
    x = np.asarray(x, dtype=float)
    f0 = np.asarray(f(x))
    J = np.empty((f0.size, x.size))
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = step
        J[:, i] = (np.asarray(f(x + dx)) - np.asarray(f(x - dx))) / (2 * step)
    return J


def _rot_poly(q):
    """The body→earth matrix as the polynomial in (unnormalised) q that the residual uses."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _residual_model(q, acc_u, mag_u, b, use_mag):
    """ε(q) = Rᵀ(q)·ᴱy − ᴮy, ᴱy = [0, 0, −1] (specific force, NED) and b (fixed)."""
    rt = _rot_poly(q).T
    e_acc = rt @ np.array([0.0, 0.0, -1.0]) - acc_u
    e_mag = rt @ b - mag_u if use_mag else np.zeros(3)
    return np.concatenate([e_acc, e_mag])


# ---------------------------------------------------------------------------------------------
# vector_obs.residual_jacobian


@pytest.mark.parametrize("use_mag", [False, True])
@pytest.mark.parametrize("seed", range(8))
def test_residual_jacobian_vs_finite_differences(seed, use_mag):
    rng = np.random.default_rng(seed)
    q = _random_unit(rng, 4)
    acc_u = _random_unit(rng, 3)
    mag_u = _random_unit(rng, 3)
    b = np.array([rng.uniform(0.2, 1.0), 0.0, rng.uniform(-1.0, 1.0)])
    eps, J = residual_jacobian(q, acc_u, mag_u, b, use_mag)
    eps = np.array(eps)
    J = np.array(J).reshape(6, 4)
    np.testing.assert_allclose(eps, _residual_model(q, acc_u, mag_u, b, use_mag), atol=1e-14)
    J_fd = _fd_jacobian(lambda qq: _residual_model(qq, acc_u, mag_u, b, use_mag), q)
    np.testing.assert_allclose(J, J_fd, rtol=1e-6, atol=1e-8)
    if not use_mag:
        assert np.all(J[3:] == 0.0)


def test_residual_zero_at_truth():
    """With the measurements generated from q itself, ε(q) = 0 (and the mag reference is b)."""
    rng = np.random.default_rng(99)
    q = _random_unit(rng, 4)
    m_ned = np.array([0.2, 0.0, 0.45])
    r = quat_to_matrix(q)
    acc_u = r.T @ np.array([0.0, 0.0, -1.0])
    mag_u = r.T @ m_ned / np.linalg.norm(m_ned)
    b = np.empty(3)
    mag_reference(q, mag_u, b)
    np.testing.assert_allclose(b, m_ned / np.linalg.norm(m_ned), atol=1e-14)
    eps, _ = residual_jacobian(q, acc_u, mag_u, b, True)
    np.testing.assert_allclose(eps, 0.0, atol=1e-14)


def test_mag_reference_removes_declination():
    """b = [|h_horizontal|, 0, h_D] for h = R(q)·m̂ whatever the field's east component."""
    rng = np.random.default_rng(7)
    q = _random_unit(rng, 4)
    mag_u = _random_unit(rng, 3)
    b = np.empty(3)
    mag_reference(q, mag_u, b)
    h = quat_to_matrix(q) @ mag_u
    np.testing.assert_allclose(b, [math.hypot(h[0], h[1]), 0.0, h[2]], atol=1e-14)


# ---------------------------------------------------------------------------------------------
# dcm_rows: covariance time update and its Φ


def _row_state(rng, n):
    x = np.zeros(n)
    x[0:3] = _random_unit(rng, 3)
    x[3:6] = rng.normal(scale=1.5, size=3)
    if n > 6:
        x[6:9] = rng.normal(scale=0.1, size=3)
    return x


def _random_spd(rng, n):
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n) * 0.1


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _q_dense(x, q_alpha, q_ext, dt):
    """The documented process noise: q_α·[[dt³/3·[c×][c×]ᵀ, dt²/2·[c×]], [·ᵀ, dt·I]], q_ext·I."""
    n = x.shape[0]
    s = _skew(x[0:3])
    Q = np.zeros((n, n))
    Q[0:3, 0:3] = q_alpha * dt**3 / 3 * s @ s.T
    Q[0:3, 3:6] = q_alpha * dt**2 / 2 * s
    Q[3:6, 0:3] = Q[0:3, 3:6].T
    Q[3:6, 3:6] = q_alpha * dt * np.eye(3)
    Q[6:, 6:] = q_ext * np.eye(n - 6)
    return Q


@pytest.mark.parametrize("n", [6, 9])
@pytest.mark.parametrize("seed", range(5))
def test_row_predict_covariance_is_phi_p_phit(n, seed):
    rng = np.random.default_rng(100 + seed)
    x = _row_state(rng, n)
    P = _random_spd(rng, n)
    dt, tau = 0.01, 0.1
    decay = math.exp(-dt / tau) if n > 6 else 1.0
    phi = dcm_rows.row_jacobian(x, dt, tau if n > 6 else math.inf)
    M = np.zeros((3, 9))
    x1, P1 = x.copy(), P.copy()
    dcm_rows.row_predict(x1, P1, M, 0.0, decay, 0.0, dt)
    np.testing.assert_allclose(P1, phi @ P @ phi.T, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(P1, P1.T)  # one triangle kept and mirrored


@pytest.mark.parametrize("n", [6, 9])
@pytest.mark.parametrize("seed", range(5))
def test_row_predict_covariance_with_process_noise(n, seed):
    rng = np.random.default_rng(200 + seed)
    x = _row_state(rng, n)
    P = _random_spd(rng, n)
    dt, tau, q_alpha, var_e = 0.005, 0.1, 50.0, 0.01
    decay = math.exp(-dt / tau) if n > 6 else 1.0
    q_ext = var_e * (1 - decay**2) if n > 6 else 0.0
    phi = dcm_rows.row_jacobian(x, dt, tau if n > 6 else math.inf)
    x1, P1 = x.copy(), P.copy()
    dcm_rows.row_predict(x1, P1, np.zeros((3, 9)), q_alpha, decay, q_ext, dt)
    expected = phi @ P @ phi.T + _q_dense(x, q_alpha, q_ext, dt)
    np.testing.assert_allclose(P1, expected, rtol=1e-12, atol=1e-12)


def _exact_transition(x, dt, tau):
    """ċ = c × ω (c rotated by −ω·dt), ω̇ = 0, ȧe = −ae/τ — written independently."""
    out = x.copy()
    out[0:3] = quat_rotate(quat_from_rotvec(-x[3:6] * dt), x[0:3])
    if x.shape[0] > 6:
        out[6:] = x[6:] * math.exp(-dt / tau)
    return out


@pytest.mark.parametrize("n", [6, 9])
@pytest.mark.parametrize("seed", range(5))
def test_row_predict_state_is_exact_rotation(n, seed):
    rng = np.random.default_rng(300 + seed)
    x = _row_state(rng, n)
    dt, tau = 0.02, 0.1
    decay = math.exp(-dt / tau) if n > 6 else 1.0
    x1 = x.copy()
    dcm_rows.row_predict(x1, np.eye(n), np.zeros((3, 9)), 0.0, decay, 0.0, dt)
    np.testing.assert_allclose(x1, _exact_transition(x, dt, tau), atol=1e-14)
    # and the continuous model itself: dc/dt = c × ω at t = 0
    h = 1e-6
    dc = (_exact_transition(x, h, tau)[0:3] - _exact_transition(x, -h, tau)[0:3]) / (2 * h)
    np.testing.assert_allclose(dc, np.cross(x[0:3], x[3:6]), rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("n", [6, 9])
@pytest.mark.parametrize("seed", range(5))
def test_row_jacobian_vs_finite_differences_of_transition(n, seed):
    rng = np.random.default_rng(400 + seed)
    x = _row_state(rng, n)
    dt, tau = 1e-3, 0.1
    phi = dcm_rows.row_jacobian(x, dt, tau)
    J_fd = _fd_jacobian(lambda xx: _exact_transition(xx, dt, tau), x)
    np.testing.assert_allclose(phi, J_fd, atol=1e-4)
    # the linearisation error is O(dt²): the off-identity part agrees to a small fraction
    off = phi - np.eye(n)
    assert np.abs(off).max() > 1e-3  # the test is not vacuous
    assert np.abs(phi - J_fd).max() < 0.05 * np.abs(off).max()


def test_rotate_row_by_rate_matches_matrix_exponential():
    from scipy.linalg import expm

    rng = np.random.default_rng(5)
    for _ in range(10):
        c = _random_unit(rng, 3)
        w = rng.normal(scale=2.0, size=3)
        dt = 0.05
        out = c.copy()
        K.rotate_row_by_rate(out, w[0], w[1], w[2], dt)
        # ċ = c × ω = −[ω×]c
        np.testing.assert_allclose(out, expm(-_skew(w) * dt) @ c, atol=1e-13)


# ---------------------------------------------------------------------------------------------
# Kalman building blocks (the measurement side of the DCM filters: H rows are unit vectors)


def _dense_joseph(x, P, h, innov, r):
    s = h @ P @ h + r
    k = P @ h / s
    ikh = np.eye(len(x)) - np.outer(k, h)
    return x + k * innov, ikh @ P @ ikh.T + r * np.outer(k, k)


def _dense_sequence(x, P, rows, innovations, variances):
    """Dense Joseph updates one after another, each innovation taken at the current state
    (``innovations[k]`` is z_k; the innovation is z_k − h_k·x)."""
    for h, z, r in zip(rows, innovations, variances, strict=True):
        x, P = _dense_joseph(x, P, h, z - h @ x, r)
    return x, P


@pytest.mark.parametrize("seed", range(5))
def test_batched_updates_vs_dense_joseph(seed):
    """A batch of scalar measurements (gain_unit/gain_block, then one downdate) equals dense
    Joseph updates one after another; P comes out symmetric to the last bit."""
    rng = np.random.default_rng(500 + seed)
    n, c0 = 9, 3
    x = rng.normal(size=n)
    P = _random_spd(rng, n)
    rows, z, r = [], rng.normal(size=5), rng.uniform(0.01, 1.0, size=5)
    for i, j in ((3, -1), (4, -1), (0, 6), (1, 7)):
        h = np.zeros(n)
        h[i] = 1.0
        if j >= 0:
            h[j] = 1.0
        rows.append(h)
    hb = rng.normal(size=4)
    h = np.zeros(n)
    h[c0:c0 + 4] = hb
    rows.append(h)
    xe, Pe = _dense_sequence(x, P, rows, z, r)
    x1, P1 = x.copy(), P.copy()
    U, W = np.zeros((5, n)), np.zeros((5, n))
    for k, (i, j) in enumerate(((3, -1), (4, -1), (0, 6), (1, 7))):
        hk = rows[k]
        assert K.gain_unit(x1, P1, U, W, k, i, j, z[k] - hk @ x1, r[k])
    assert K.gain_block(x1, P1, U, W, 4, hb, c0, z[4] - rows[4] @ x1, r[4])
    np.testing.assert_array_equal(P1, P)  # P waits for the downdate
    K.downdate(P1, U, W, 5)
    np.testing.assert_allclose(x1, xe, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(P1, Pe, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(P1, P1.T)
    # the kept Joseph form, one measurement at a time
    x2, P2 = x.copy(), P.copy()
    for k in range(5):
        assert joseph.joseph_update(x2, P2, rows[k], z[k] - rows[k] @ x2, r[k])
    np.testing.assert_allclose(x2, xe, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(P2, Pe, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("k0, i, j", [(0, 3, -1), (3, 0, 6), (3, 0, -1)])
def test_gain_triple_equals_three_scalar_gains(k0, i, j):
    """The 3×3-block form of three unit measurements (the gyro axes, a measured row of C)."""
    rng = np.random.default_rng(700 + k0 + i)
    n = 9
    x = rng.normal(size=n)
    P = _random_spd(rng, n)
    z = rng.normal(size=3)
    U1, W1 = np.zeros((6, n)), np.zeros((6, n))
    x1 = x.copy()
    for k in range(k0):  # earlier measurements of the batch
        assert K.gain_unit(x1, P, U1, W1, k, 3 + k, -1, 0.1 * k, 0.05)
    U2, W2, x2 = U1.copy(), W1.copy(), x1.copy()
    for t in range(3):
        hx = x1[i + t] + (x1[j + t] if j >= 0 else 0.0)
        K.gain_unit(x1, P, U1, W1, k0 + t, i + t, j + t if j >= 0 else -1, z[t] - hx, 0.02)
    K.gain_triple(x2, P, U2, W2, k0, i, j, z[0], z[1], z[2], 0.02)
    np.testing.assert_allclose(x2, x1, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(U2, U1, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(W2, W1, rtol=1e-12, atol=1e-13)


def test_non_positive_innovation_variance_drops_the_measurement():
    rng = np.random.default_rng(601)
    n = 6
    x = rng.normal(size=n)
    P = _random_spd(rng, n)
    U, W = np.zeros((2, n)), np.zeros((2, n))
    x1, P1 = x.copy(), P.copy()
    assert not K.gain_unit(x1, P1, U, W, 0, 2, -1, 0.5, -10.0 * P[2, 2] - 10.0)
    assert K.gain_unit(x1, P1, U, W, 1, 3, -1, 0.5, 0.1)
    K.downdate(P1, U, W, 2)
    xe, Pe = _dense_joseph(x, P, np.eye(n)[3], 0.5, 0.1)
    np.testing.assert_allclose(x1, xe, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(P1, Pe, rtol=1e-10, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# ekf_quaternion (when its module exists)

def _ekf_q():
    return ekf_quaternion


def _ekf_h_model(q, m0, use_mag):
    """Predicted accel and mag directions: Rᵀ(q)·[0, 0, −1] and Rᵀ(q)·m0 (zeros without mag)."""
    rt = _rot_poly(q).T
    return np.concatenate([rt @ [0.0, 0.0, -1.0], rt @ m0 if use_mag else np.zeros(3)])


@pytest.mark.parametrize("use_mag", [False, True])
@pytest.mark.parametrize("seed", range(6))
def test_ekf_quaternion_measurement_jacobian(seed, use_mag):
    mod = _ekf_q()
    rng = np.random.default_rng(700 + seed)
    q = _random_unit(rng, 4)
    dip = rng.uniform(-1.2, 1.2)
    m0 = np.array([math.cos(dip), 0.0, math.sin(dip)])
    h, H = mod.measurement(q, _random_unit(rng, 3), _random_unit(rng, 3), m0, use_mag)
    np.testing.assert_allclose(h, _ekf_h_model(q, m0, use_mag), atol=1e-14)
    H_fd = _fd_jacobian(lambda qq: _ekf_h_model(qq, m0, use_mag), q)
    np.testing.assert_allclose(H, H_fd, rtol=1e-6, atol=1e-8)
    # and the accel prediction is the physical one for a unit quaternion
    np.testing.assert_allclose(h[0:3], quat_to_matrix(q).T @ [0.0, 0.0, -1.0], atol=1e-14)


def _ekf_exact_transition(x, dt, tau):
    """ω ← e^{−dt/τ}·ω, q ← q ⊗ exp(½·ω·dt) (ω constant over the step; q not renormalised)."""
    from triax.conventions import quat_multiply

    out = np.empty(7)
    out[0:3] = x[0:3] * math.exp(-dt / tau)
    out[3:7] = quat_multiply(x[3:7], quat_from_rotvec(x[0:3] * dt))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_ekf_quaternion_transition_jacobian(seed):
    mod = _ekf_q()
    rng = np.random.default_rng(800 + seed)
    x = np.concatenate([rng.normal(scale=1.5, size=3), _random_unit(rng, 4)])
    dt, tau = 1e-3, 10.0
    phi = mod.transition_matrix(x, dt, tau)
    J_fd = _fd_jacobian(lambda xx: _ekf_exact_transition(xx, dt, tau), x)
    np.testing.assert_allclose(phi, J_fd, atol=1e-5)
    off = phi - np.diag(np.diag(phi))
    assert np.abs(off).max() > 1e-4  # not vacuous
    assert np.abs(phi - J_fd).max() < 0.05 * np.abs(off).max()


@pytest.mark.parametrize("seed", range(4))
def test_ekf_quaternion_predict_covariance(seed):
    """predict: P ← Φ P Φᵀ + diag(q_ω, q_ω, q_ω, 0, 0, 0, 0) with Φ = transition_matrix."""
    mod = _ekf_q()
    rng = np.random.default_rng(900 + seed)
    x = np.concatenate([rng.normal(scale=1.5, size=3), _random_unit(rng, 4)])
    P = _random_spd(rng, 7)
    dt = 0.005
    params = mod.EkfQuaternionParams()
    tau, psd = params.rate_tau_s, params.ang_acc_psd
    phi = mod.transition_matrix(x, dt, tau)
    decay = math.exp(-dt / tau)
    Q = np.zeros((7, 7))
    Q[0:3, 0:3] = psd * 0.5 * tau * (1 - decay**2) * np.eye(3)
    x1, P1 = x.copy(), P.copy()
    mod.predict(x1, P1, np.empty((7, 7)), tau, psd, dt)
    np.testing.assert_allclose(P1, phi @ P @ phi.T + Q, rtol=1e-12, atol=1e-10)
    expected_x = _ekf_exact_transition(x, dt, tau)
    expected_x[3:7] /= np.linalg.norm(expected_x[3:7])
    np.testing.assert_allclose(x1, expected_x, atol=1e-14)


@pytest.mark.parametrize("ext", [False, True])
@pytest.mark.parametrize("seed", range(4))
def test_acc_nis_equals_the_dense_innovation_test(ext, seed):
    """``dcm_rows.acc_nis``: νᵀS⁻¹ν of the accelerometer triple after the gyro rows of the
    batch, against the dense form: P' = P − Σ u wᵀ (the gyro's update), H = [I, 0, I] (or
    [I, 0]), S = H P' Hᵀ + r I, ν = z − H x."""
    rng = np.random.default_rng(900 + seed)
    n = 9 if ext else 6
    x = rng.normal(size=n)
    x[0:3] = _random_unit(rng, 3)
    P = _random_spd(rng, n) * 0.1
    U, W = np.zeros((6, n)), np.zeros((6, n))
    K.gain_triple(x, P, U, W, 0, 3, -1, *rng.normal(size=3), 0.01)  # the gyro rows
    z, r = rng.normal(size=3), 0.05
    got = dcm_rows.acc_nis(x, P, U, W, z, r, ext)
    Pp = P - U[0:3].T @ W[0:3]
    H = np.zeros((3, n))
    H[:, 0:3] = np.eye(3)
    if ext:
        H[:, 6:9] = np.eye(3)
    S = H @ Pp @ H.T + r * np.eye(3)
    nu = z - H @ x
    assert got == pytest.approx(float(nu @ np.linalg.solve(S, nu)), rel=1e-10)
    assert math.isnan(dcm_rows.acc_nis(x, -np.eye(n), np.zeros((6, n)), np.zeros((6, n)), z,
                                       0.0, ext))
