"""``ekf_quaternion`` — 7-state quaternion EKF (thesis §3 "E-KF", after Marins and Yun).

State ``x = [ω, q]``: the body rate as a first-order Gauss–Markov process ``ω̇ = −ω/τ + w`` and
the quaternion with ``q̇ = ½·q⊗ω``. Measurements: the gyro (``h = ω``), the accelerometer
direction (``h = Rᵀ(q)·[0, 0, −1]``) and the magnetometer direction (``h = Rᵀ(q)·m₀`` with the
field's dip taken at start) — all nine fused one scalar at a time in Joseph form, linearised at
the prior, which equals the batch EKF update for a diagonal R.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from . import kernels as K
from .base import AttitudeFilter, CommonParams
from .vector_obs import residual_jacobian

N = 7
_X = K.CORE
_P = _X + N
_T = _P + N * N  # scratch 7×7
_H = _T + N * N
_U = _H + N
_XP = _U + N  # the prior, for linearised sequential updates
_ACC = _XP + N
_MAG = _ACC + 3
_M0 = _MAG + 3
STATE_SIZE = _M0 + 3

_TAU, _PSD, _R_GYR, _R_ACC, _R_MAG, _VAR_Q0 = range(K.P_CORE, K.P_CORE + 6)
_sparse, _block = K.sized_updates(N)


class EkfQuaternionParams(CommonParams):
    rate_tau_s: float = Field(
        10.0, gt=0, description="Correlation time τ of the body rate's Gauss–Markov model (s)."
    )
    ang_acc_psd: float = Field(
        1000.0, gt=0, description="Spectral density of the angular acceleration driving ω, "
        "(rad/s²)²/Hz."
    )
    gyro_noise_rad_s: float = Field(0.005, gt=0, description="Gyro std per sample (rad/s).")
    acc_noise: float = Field(
        0.3, gt=0, description="Std of the measured accelerometer direction (unit vector), "
        "including unmodelled motion acceleration."
    )
    mag_noise: float = Field(
        0.5, gt=0, description="Std of the measured magnetometer direction (unit vector)."
    )
    init_quat_std: float = Field(0.05, gt=0, description="Initial std of each quaternion part.")

    def core_values(self):
        return [
            self.rate_tau_s,
            self.ang_acc_psd,
            self.gyro_noise_rad_s**2,
            self.acc_noise**2,
            self.mag_noise**2,
            self.init_quat_std**2,
        ]


@K.njit(**K.JIT)
def transition(x, dt, decay, Phi):
    """First-order Jacobian Φ = I + F·dt of the state transition (dense, 7×7)."""
    for i in range(N):
        for j in range(N):
            Phi[i, j] = 0.0
    for i in range(3):
        Phi[i, i] = decay
    w, qx, qy, qz = x[3], x[4], x[5], x[6]
    wx, wy, wz = x[0], x[1], x[2]
    h = 0.5 * dt
    # ∂q̇/∂ω = ½·Ξ(q)
    Phi[3, 0], Phi[3, 1], Phi[3, 2] = -h * qx, -h * qy, -h * qz
    Phi[4, 0], Phi[4, 1], Phi[4, 2] = h * w, -h * qz, h * qy
    Phi[5, 0], Phi[5, 1], Phi[5, 2] = h * qz, h * w, -h * qx
    Phi[6, 0], Phi[6, 1], Phi[6, 2] = -h * qy, h * qx, h * w
    # ∂q̇/∂q = ½·Ω(ω)
    Phi[3, 3], Phi[3, 4], Phi[3, 5], Phi[3, 6] = 1.0, -h * wx, -h * wy, -h * wz
    Phi[4, 3], Phi[4, 4], Phi[4, 5], Phi[4, 6] = h * wx, 1.0, h * wz, -h * wy
    Phi[5, 3], Phi[5, 4], Phi[5, 5], Phi[5, 6] = h * wy, -h * wz, 1.0, h * wx
    Phi[6, 3], Phi[6, 4], Phi[6, 5], Phi[6, 6] = h * wz, h * wy, -h * wx, 1.0


@K.njit(**K.JIT)
def _phi_left(x, dt, decay, A, out):
    """``out = Φ·A`` without forming Φ: the ω rows scale, the q rows mix ω and q rows."""
    w, qx, qy, qz = x[3], x[4], x[5], x[6]
    wx, wy, wz = x[0], x[1], x[2]
    h = 0.5 * dt
    for j in range(N):
        a0, a1, a2 = A[0, j], A[1, j], A[2, j]
        b0, b1, b2, b3 = A[3, j], A[4, j], A[5, j], A[6, j]
        out[0, j] = decay * a0
        out[1, j] = decay * a1
        out[2, j] = decay * a2
        out[3, j] = b0 + h * (-qx * a0 - qy * a1 - qz * a2 - wx * b1 - wy * b2 - wz * b3)
        out[4, j] = b1 + h * (w * a0 - qz * a1 + qy * a2 + wx * b0 + wz * b2 - wy * b3)
        out[5, j] = b2 + h * (qz * a0 + w * a1 - qx * a2 + wy * b0 - wz * b1 + wx * b3)
        out[6, j] = b3 + h * (-qy * a0 + qx * a1 + w * a2 + wz * b0 + wy * b1 - wx * b2)


@K.njit(**K.JIT)
def _predict(x, P, T, prm, dt):
    tau = prm[_TAU]
    decay = math.exp(-dt / tau)
    # P ← Φ P Φᵀ = Φ (Φ P)ᵀ, P symmetric
    _phi_left(x, dt, decay, P, T)
    Tt = T.T
    _phi_left(x, dt, decay, Tt, P)
    for i in range(N):
        for j in range(i + 1, N):
            v = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = v
            P[j, i] = v
    # exact Gauss–Markov noise for ω
    qw = prm[_PSD] * 0.5 * tau * (1.0 - decay * decay)
    for i in range(3):
        P[i, i] += qw
    q = x[3:7]
    K.quat_integrate(q, x[0], x[1], x[2], dt)
    for i in range(3):
        x[i] *= decay


@K.njit(**K.JIT)
def _init(state, prm, q, mag_mean, has_mag):
    x = state[_X : _X + N]
    P = state[_P : _P + N * N].reshape((N, N))
    for i in range(N):
        x[i] = 0.0
        for j in range(N):
            P[i, j] = 0.0
    x[3:7] = q
    for i in range(3):
        P[i, i] = prm[_R_GYR]
    for i in range(3, N):
        P[i, i] = prm[_VAR_Q0]
    m0 = state[_M0 : _M0 + 3]
    m0[0], m0[1], m0[2] = 1.0, 0.0, 0.0
    if has_mag:
        # the reference field [cos dip, 0, sin dip] from the field seen at rest; the dip is
        # measured against the accelerometer (not the initial q, which may be given and wrong)
        c3 = np.empty(3)
        for i in range(3):
            c3[i] = -state[K.SUM_ACC + i]
        K.normalize3(c3)
        n = K.norm3(mag_mean)
        s = (mag_mean[0] * c3[0] + mag_mean[1] * c3[1] + mag_mean[2] * c3[2]) / n
        s = min(1.0, max(-1.0, s))
        m0[0], m0[2] = math.sqrt(1.0 - s * s), s
    state[0:4] = q


@K.njit(**K.JIT)
def _update(state, prm, gyr, acc, mag, use_mag, dt):
    x = state[_X : _X + N]
    P = state[_P : _P + N * N].reshape((N, N))
    T = state[_T : _T + N * N].reshape((N, N))
    h = state[_H : _H + N]
    u = state[_U : _U + N]
    xp = state[_XP : _XP + N]
    flags = 0 if use_mag else K.F_NO_MAG
    _predict(x, P, T, prm, dt)
    for i in range(3):
        _sparse(x, P, i, -1, gyr[i] - x[i], prm[_R_GYR], u)
    acc_u = state[_ACC : _ACC + 3]
    acc_u[:] = acc
    if K.normalize3(acc_u) > 0.0:
        mag_u = state[_MAG : _MAG + 3]
        if use_mag:
            mag_u[:] = mag
            K.normalize3(mag_u)
        xp[:] = x
        eps, J = residual_jacobian(x[3:7], acc_u, mag_u, state[_M0 : _M0 + 3], use_mag)
        rows = 6 if use_mag else 3
        for r in range(rows):
            # h is ∂h_r/∂q on the quaternion states 3..6 and zero on ω; the innovation is that
            # of the prior-linearised model at the current estimate
            innov = -eps[r]
            for j in range(4):
                h[j] = J[4 * r + j]
                innov -= J[4 * r + j] * (x[3 + j] - xp[3 + j])
            _block(x, P, h, 3, 4, innov, prm[_R_ACC] if r < 3 else prm[_R_MAG], u)
    else:
        flags |= K.F_ACC_REJECTED
    q = x[3:7]
    K.normalize_quat(q)
    state[0:4] = q
    return flags


def measurement(q, acc_u, mag_u, m0, use_mag):
    """``(h, H)``: the predicted accel/mag directions and ∂h/∂q, for tests and inspection."""
    eps, J = residual_jacobian(np.asarray(q, float), np.zeros(3), np.zeros(3),
                               np.asarray(m0, float), use_mag)
    return np.array(eps), np.array(J).reshape(6, 4)


def transition_matrix(x, dt, tau):
    phi = np.empty((N, N))
    transition(np.asarray(x, float), float(dt), math.exp(-dt / tau), phi)
    return phi


_step, _run = K.make_kernels(_init, _update)


class EkfQuaternion(AttitudeFilter):
    name = "ekf_quaternion"
    Params = EkfQuaternionParams
    state_size = STATE_SIZE
    _step = staticmethod(_step)
    _run = staticmethod(_run)
