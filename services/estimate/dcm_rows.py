"""Kalman filters on rows of the DCM (thesis §3 "DCM" and "Improved EKF-DCM"), shared by
``ekf_dcm`` and ``ekf_dcm_ext``.

A *row filter* estimates one row ``c`` of ``C_b^n`` (body→NED) and the body rate ``ω``:

- ``ċ = c × ω = [c×]·ω`` (``Ċ = C·[ω×]``, row by row); ``ω̇ = w`` with white angular-acceleration
  noise of spectral density ``q_α``; optionally external-acceleration states ``ȧ_e = −a_e/τ + w``.
- Prediction rotates ``c`` exactly by ``−ω·dt``; the covariance uses the Jacobian
  ``Φ = [[I − [ω×]dt, [c×]dt, 0], [0, I, 0], [0, 0, e^{−dt/τ}·I]]`` (the thesis keeps only the
  ``[c×]dt`` block; the ``−[ω×]dt`` block is the rest of the same linearisation) and the exact
  discretisation of the white noise, ``Q = q_α·[[dt³/3·[c×][c×]ᵀ, dt²/2·[c×]], [dt²/2·[c×]ᵀ,
  dt·I]]``; the external acceleration is a first-order Gauss–Markov process of stationary
  variance ``σ_e²``, so ``Q_e = σ_e²·(1 − e^{−2dt/τ})·I``.
- Measurements are fused one scalar at a time (R is diagonal) in Joseph form; their rows of H are
  unit vectors (or the sum of two), so no product with a dense H is ever formed.

KF1 (tilt) estimates row 3 (gravity direction in the body; the accelerometer, as specific force,
measures ``−g·c3`` plus external acceleration). KF2 (heading) estimates row 2 from the
tilt-compensated magnetometer. Row 1 is ``c2 × c3``.
"""

from __future__ import annotations

import math

from . import kernels as K
from .kernels import JIT, njit


@njit(inline="always", **JIT)
def _skew_mul_left(c, wx, wy, wz, dt, P, r0, M, m0, n):
    """``M[:, m0:m0+3·…] = (I − [ω×]dt)·P[0:3, r0:r0+n] + [c×]dt·P[3:6, r0:r0+n]``.

    Rows 0..2 of ΦP restricted to the columns r0..r0+n; M is 3×9 scratch."""
    for j in range(n):
        p0, p1, p2 = P[0, r0 + j], P[1, r0 + j], P[2, r0 + j]
        q0, q1, q2 = P[3, r0 + j], P[4, r0 + j], P[5, r0 + j]
        # (I − [ω×]dt)·p  with [ω×]p = ω × p
        a0 = p0 - dt * (wy * p2 - wz * p1)
        a1 = p1 - dt * (wz * p0 - wx * p2)
        a2 = p2 - dt * (wx * p1 - wy * p0)
        # [c×]dt·q = dt·(c × q)
        M[0, m0 + j] = a0 + dt * (c[1] * q2 - c[2] * q1)
        M[1, m0 + j] = a1 + dt * (c[2] * q0 - c[0] * q2)
        M[2, m0 + j] = a2 + dt * (c[0] * q1 - c[1] * q0)


@njit(**JIT)
def row_predict(x, P, M, q_alpha, decay, q_ext, dt):
    """Time update of a row filter with state ``[c, ω]`` or ``[c, ω, a_e]`` (n = 6 or 9).

    ``decay`` = e^{−dt/τ} and ``q_ext`` = σ_e²(1 − decay²) apply to the a_e block only.
    Costs a handful of 3×3 products: Φ is never formed.
    """
    _row_predict(x, P, M, q_alpha, decay, q_ext, dt, x.shape[0])


@njit(inline="always", **JIT)
def _row_predict(x, P, M, q_alpha, decay, q_ext, dt, n):
    wx, wy, wz = x[3], x[4], x[5]
    c0, c1, c2 = x[0], x[1], x[2]
    # M = rows 0..2 of Φ·P (all n columns), from the prior c and ω
    _skew_mul_left(x, wx, wy, wz, dt, P, 0, M, 0, n)
    # P11 = M[:, 0:3]·Aᵀ + M[:, 3:6]·Bᵀ, A = I − [ω×]dt, B = [c×]dt:
    # (X·Aᵀ) row i = A·(row i of X), (X·Bᵀ) row i = B·(row i of X) = dt·(c × row)
    for i in range(3):
        p0, p1, p2 = M[i, 0], M[i, 1], M[i, 2]
        r0, r1, r2 = M[i, 3], M[i, 4], M[i, 5]
        P[i, 0] = p0 - dt * (wy * p2 - wz * p1) + dt * (c1 * r2 - c2 * r1)
        P[i, 1] = p1 - dt * (wz * p0 - wx * p2) + dt * (c2 * r0 - c0 * r2)
        P[i, 2] = p2 - dt * (wx * p1 - wy * p0) + dt * (c0 * r1 - c1 * r0)
    # P12 = M[:, 3:6] (Φ's second block row is [0, I, 0]); P13 = decay·M[:, 6:9]
    for i in range(3):
        for j in range(3, 6):
            P[i, j] = M[i, j]
            P[j, i] = M[i, j]
        for j in range(6, n):
            v = decay * M[i, j]
            P[i, j] = v
            P[j, i] = v
    for i in range(3, 6):
        for j in range(6, n):
            v = decay * P[i, j]
            P[i, j] = v
            P[j, i] = v
    for i in range(6, n):
        for j in range(6, n):
            P[i, j] *= decay * decay
    # process noise
    h2 = q_alpha * dt * dt * 0.5
    h3 = q_alpha * dt * dt * dt / 3.0
    # [c×][c×]ᵀ = |c|²I − c cᵀ
    cc = c0 * c0 + c1 * c1 + c2 * c2
    P[0, 0] += h3 * (cc - c0 * c0)
    P[1, 1] += h3 * (cc - c1 * c1)
    P[2, 2] += h3 * (cc - c2 * c2)
    P[0, 1] -= h3 * c0 * c1
    P[1, 0] -= h3 * c0 * c1
    P[0, 2] -= h3 * c0 * c2
    P[2, 0] -= h3 * c0 * c2
    P[1, 2] -= h3 * c1 * c2
    P[2, 1] -= h3 * c1 * c2
    # dt²/2·[c×] in the (c, ω) block and its transpose in (ω, c)
    P[0, 4] -= h2 * c2
    P[4, 0] -= h2 * c2
    P[0, 5] += h2 * c1
    P[5, 0] += h2 * c1
    P[1, 3] += h2 * c2
    P[3, 1] += h2 * c2
    P[1, 5] -= h2 * c0
    P[5, 1] -= h2 * c0
    P[2, 3] -= h2 * c1
    P[3, 2] -= h2 * c1
    P[2, 4] += h2 * c0
    P[4, 2] += h2 * c0
    qw = q_alpha * dt
    P[3, 3] += qw
    P[4, 4] += qw
    P[5, 5] += qw
    for i in range(6, n):
        P[i, i] += q_ext
    # the state: exact rotation of c, constant ω, decaying a_e
    K.rotate_row_by_rate(x, wx, wy, wz, dt)
    for i in range(6, n):
        x[i] *= decay


def row_jacobian(x, dt, tau=math.inf):
    """Φ of :func:`row_predict`, formed densely (NumPy) — for tests and finite-difference
    checks, never on the hot path."""
    import numpy as np

    n = x.shape[0]
    c, w = x[0:3], x[3:6]
    phi = np.eye(n)
    phi[0:3, 0:3] -= dt * _skew(w)
    phi[0:3, 3:6] = dt * _skew(c)
    if n > 6:
        phi[6:, 6:] *= math.exp(-dt / tau)
    return phi


def _skew(v):
    import numpy as np

    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def row_fusers(n):
    """``(predict, fuse_rate, fuse_row)`` for a row filter of n states, sized at compile time."""
    sparse, _ = K.sized_updates(n)
    ext = n == 9

    @njit(**JIT)
    def predict(x, P, M, q_alpha, decay, q_ext, dt):
        _row_predict(x, P, M, q_alpha, decay, q_ext, dt, n)

    @njit(**JIT)
    def fuse_rate(x, P, gyr, r_gyr, u):
        """The gyro measures ω directly: three unit-H updates."""
        for i in range(3):
            sparse(x, P, 3 + i, -1, gyr[i] - x[3 + i], r_gyr, u)

    @njit(**JIT)
    def fuse_row(x, P, z, r, u):
        """A measured row ``z`` of C: ``z = c`` (+ ``a_e`` with the external-acceleration
        states), three scalar updates."""
        for i in range(3):
            if ext:
                sparse(x, P, i, 6 + i, z[i] - x[i] - x[6 + i], r, u)
            else:
                sparse(x, P, i, -1, z[i] - x[i], r, u)

    return predict, fuse_rate, fuse_row


@njit(**JIT)
def init_row(x, P, c, var_c, var_w, var_e):
    n = x.shape[0]
    for i in range(n):
        x[i] = 0.0
        for j in range(n):
            P[i, j] = 0.0
    x[0], x[1], x[2] = c[0], c[1], c[2]
    for i in range(3):
        P[i, i] = var_c
        P[3 + i, 3 + i] = var_w
    for i in range(6, n):
        P[i, i] = var_e


@njit(**JIT)
def orthonormal_rows(c3, c2, c1):
    """Normalise c3, make c2 orthogonal to it (Gram–Schmidt) and unit, and set c1 = c2 × c3."""
    K.normalize3(c3)
    d = c2[0] * c3[0] + c2[1] * c3[1] + c2[2] * c3[2]
    c2[0] -= d * c3[0]
    c2[1] -= d * c3[1]
    c2[2] -= d * c3[2]
    K.normalize3(c2)
    K.cross_into(c2, c3, c1)


@njit(**JIT)
def mag_disturbed(mag, c3, dip_ref, norm_ref, dip_tol, norm_tol):
    """The two invariants of the earth field, its magnitude and its dip (angle below the
    horizon, ``asin(m̂·c3)``), compared with their values at start."""
    n = K.norm3(mag)
    s = (mag[0] * c3[0] + mag[1] * c3[1] + mag[2] * c3[2]) / n
    dip = math.asin(min(1.0, max(-1.0, s)))
    return abs(dip - dip_ref) > dip_tol or abs(n / norm_ref - 1.0) > norm_tol


@njit(**JIT)
def mag_invariants(mag, c3):
    n = K.norm3(mag)
    s = (mag[0] * c3[0] + mag[1] * c3[1] + mag[2] * c3[2]) / n
    return math.asin(min(1.0, max(-1.0, s))), n


# ---------------------------------------------------------------------------------------------
# The cascade KF1 (tilt) → KF2 (heading), for a KF1 of n1 = 6 or 9 states

# parameter slots after kernels.P_CORE, filled by DcmParams.core_values()
_R_GYR, _Q_ALPHA, _R_ACC, _R_ACC_DYN, _ACC_THR, _EXT_TAU, _EXT_VAR = range(K.P_CORE, K.P_CORE + 7)
_R_MAG, _R_MAG_DIST, _DIP_TOL, _NORM_TOL, _VAR_TILT0, _VAR_HEAD0 = range(
    K.P_CORE + 7, K.P_CORE + 13
)
_ACC_ADAPT, _ACC_ADAPT_TAU = K.P_CORE + 13, K.P_CORE + 14


def layout(n1):
    """Offsets of the cascade's states in the flat state array."""
    x1 = K.CORE
    p1 = x1 + n1
    x2 = p1 + n1 * n1
    p2 = x2 + 6
    m = p2 + 36
    u = m + 27
    z = u + 9
    c1 = z + 3
    ref = c1 + 3  # dip_ref, norm_ref, has_ref, low-passed (‖a/g‖ − 1)²
    return x1, p1, x2, p2, m, u, z, c1, ref, ref + 4


def make_cascade(n1):
    x1o, p1o, x2o, p2o, mo, uo, zo, c1o, refo, size = layout(n1)
    ext = n1 == 9
    predict1, fuse_rate1, fuse_row1 = row_fusers(n1)
    predict2, fuse_rate2, fuse_row2 = row_fusers(6)

    @njit(**JIT)
    def init(state, prm, q, mag_mean, has_mag):
        x1 = state[x1o : x1o + n1]
        P1 = state[p1o : p1o + n1 * n1].reshape((n1, n1))
        x2 = state[x2o : x2o + 6]
        P2 = state[p2o : p2o + 36].reshape((6, 6))
        c1 = state[c1o : c1o + 3]
        z = state[zo : zo + 3]
        K.rows_from_quat(q, c1, z, x1[0:3])  # z holds c2 for a moment
        init_row(x1, P1, x1[0:3].copy(), prm[_VAR_TILT0], prm[_R_GYR], prm[_EXT_VAR])
        init_row(x2, P2, z, prm[_VAR_HEAD0] if has_mag else 1.0, prm[_R_GYR], 0.0)
        state[refo + 2] = 0.0
        state[refo + 3] = 0.0
        if has_mag:
            dip, nrm = mag_invariants(mag_mean, x1[0:3])
            state[refo], state[refo + 1], state[refo + 2] = dip, nrm, 1.0
        state[0:4] = q

    @njit(**JIT)
    def update(state, prm, gyr, acc, mag, use_mag, dt):
        x1 = state[x1o : x1o + n1]
        P1 = state[p1o : p1o + n1 * n1].reshape((n1, n1))
        x2 = state[x2o : x2o + 6]
        P2 = state[p2o : p2o + 36].reshape((6, 6))
        M = state[mo : mo + 27].reshape((3, 9))
        u = state[uo : uo + 9]
        z = state[zo : zo + 3]
        c1 = state[c1o : c1o + 3]
        flags = 0
        decay = math.exp(-dt / prm[_EXT_TAU]) if ext else 1.0
        q_ext = prm[_EXT_VAR] * (1.0 - decay * decay)
        # KF1: tilt
        predict1(x1, P1, M, prm[_Q_ALPHA], decay, q_ext, dt)
        fuse_rate1(x1, P1, gyr, prm[_R_GYR], u)
        g = prm[K.P_GRAVITY]
        z[0], z[1], z[2] = -acc[0] / g, -acc[1] / g, -acc[2] / g
        nz2 = z[0] * z[0] + z[1] * z[1] + z[2] * z[2]
        if nz2 > 0.0:
            # external acceleration of magnitude A changes ‖a/g‖ by about A·cos(angle), so the
            # squared norm deviation estimates the per-axis variance of that acceleration;
            # its low-pass keeps the estimate when A happens to be orthogonal to gravity.
            e2 = (math.sqrt(nz2) - 1.0) ** 2
            lp = state[refo + 3]
            lp += (1.0 - math.exp(-dt / prm[_ACC_ADAPT_TAU])) * (e2 - lp)
            state[refo + 3] = lp
            r_acc = prm[_R_ACC] + prm[_ACC_ADAPT] * max(e2, lp)
            if abs(nz2 - 1.0) > prm[_ACC_THR]:
                r_acc = prm[_R_ACC_DYN]
                flags |= K.F_ACC_DISTURBED
            fuse_row1(x1, P1, z, r_acc, u)
        else:
            flags |= K.F_ACC_REJECTED
        K.normalize3(x1[0:3])
        # KF2: heading, from the tilt-compensated magnetometer
        predict2(x2, P2, M, prm[_Q_ALPHA], 1.0, 0.0, dt)
        fuse_rate2(x2, P2, gyr, prm[_R_GYR], u)
        c3 = x1[0:3]
        if use_mag and K.north_row(mag, c3, c1) > 1e-9:
            if state[refo + 2] == 0.0:
                dip, nrm = mag_invariants(mag, c3)
                state[refo], state[refo + 1], state[refo + 2] = dip, nrm, 1.0
            r_mag = prm[_R_MAG]
            if mag_disturbed(mag, c3, state[refo], state[refo + 1], prm[_DIP_TOL],
                             prm[_NORM_TOL]):
                r_mag = prm[_R_MAG_DIST]
                flags |= K.F_MAG_DISTURBED
            K.cross_into(c3, c1, z)  # measured row 2 = c3 × c1
            fuse_row2(x2, P2, z, r_mag, u)
        else:
            flags |= K.F_NO_MAG
        orthonormal_rows(x1[0:3], x2[0:3], c1)
        K.quat_from_rows(c1, x2[0:3], x1[0:3], state[0:4])
        return flags

    return init, update, size
