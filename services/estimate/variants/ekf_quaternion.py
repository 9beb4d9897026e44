"""``ekf_quaternion`` — 7-state quaternion EKF (thesis §3 "E-KF", after Marins and Yun).

State ``x = [ω, q]``: the body rate as a first-order Gauss–Markov process ``ω̇ = −ω/τ + w`` and
the quaternion with ``q̇ = ½·q⊗ω``. Measurements: the gyro (``h = ω``), the accelerometer
direction (``h = Rᵀ(q)·[0, 0, −1]``) and the magnetometer direction (``h = Rᵀ(q)·m₀`` with the
field's dip taken at start) — all nine fused one scalar at a time, linearised at the estimate
after the gyro rows (which equals the batch EKF update for a diagonal R).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from .. import kernels as K
from ..base import CommonParams, Variant
from ..jit import kernel
from ..layout import Derived, Var
from ..vector_obs import residual_jacobian, store_innovations

N = 7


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


STATE = (
    Var("x", N, "the EKF state [ω (rad/s, body), q (body→NED)]"),
    Var("P", (N, N), "its covariance (ω block 0:3, q block 3:7)"),
    Var("mag_ref", 3, "the reference field direction [cos dip, 0, sin dip] (NED), from the rest"),
    Var("dt_prev", (), "the interval the factors below are for (s)", public=False),
    Var("decay", (), "e^(−dt/rate_tau_s)", public=False),
    Var("q_rate", (), "the process noise of ω over dt", public=False),
)
WORK = (
    Var("T", (N, N), "Φ·P during the time update"),
    Var("xp", N, "the state the accel/mag rows are linearised at"),
    Var("U", (9, N), "P·h of each scalar measurement of a sample (kernels.gain_unit)"),
    Var("W", (9, N), "P·h / s of each"),
    Var("h", 4, "one measurement row on the quaternion states"),
    Var("acc_u", 3, "the accelerometer direction"),
    Var("mag_u", 3, "the magnetometer direction"),
)
DERIVED = (
    Derived("r_gyr", lambda p: p.gyro_noise_rad_s**2, "gyro variance (rad/s)²"),
    Derived("r_acc", lambda p: p.acc_noise**2, "accelerometer-direction variance"),
    Derived("r_mag", lambda p: p.mag_noise**2, "magnetometer-direction variance"),
    Derived("var_q0", lambda p: p.init_quat_std**2, "initial variance of each quaternion part"),
)


@kernel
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


@kernel(inline=True)
def _phi_rows(x, h, decay, A, out, upper):
    """``out = Φ·A`` without forming Φ: the ω rows scale, the q rows mix ω and q rows. With
    ``upper``, only the entries on and above the diagonal (of a symmetric product)."""
    w, qx, qy, qz = x[3], x[4], x[5], x[6]
    wx, wy, wz = x[0], x[1], x[2]
    for j in range(N):
        a0, a1, a2 = A[0, j], A[1, j], A[2, j]
        b0, b1, b2, b3 = A[3, j], A[4, j], A[5, j], A[6, j]
        out[0, j] = decay * a0
        if not upper or j >= 1:
            out[1, j] = decay * a1
        if not upper or j >= 2:
            out[2, j] = decay * a2
        if not upper or j >= 3:
            out[3, j] = b0 + h * (-qx * a0 - qy * a1 - qz * a2 - wx * b1 - wy * b2 - wz * b3)
        if not upper or j >= 4:
            out[4, j] = b1 + h * (w * a0 - qz * a1 + qy * a2 + wx * b0 + wz * b2 - wy * b3)
        if not upper or j >= 5:
            out[5, j] = b2 + h * (qz * a0 + w * a1 - qx * a2 + wy * b0 - wz * b1 + wx * b3)
        if not upper or j >= 6:
            out[6, j] = b3 + h * (-qy * a0 + qx * a1 + w * a2 + wz * b0 + wy * b1 - wx * b2)


@kernel(inline=True)
def _predict(x, P, T, decay, qw, dt):
    h = 0.5 * dt
    # P ← Φ (Φ P)ᵀ, P symmetric: the upper triangle computed and mirrored
    _phi_rows(x, h, decay, P, T, False)
    _phi_rows(x, h, decay, T.T, P, True)
    K.symmetrize_from_upper(P)
    for i in range(3):
        P[i, i] += qw
    K.quat_integrate(x[3:7], x[0], x[1], x[2], dt)
    for i in range(3):
        x[i] *= decay


@kernel
def predict(x, P, T, tau, psd, dt):
    """Time update: ``P ← Φ P Φᵀ + Q`` (Φ never formed; Q the exact Gauss–Markov noise of ω),
    ω decays, q integrates ω exactly."""
    decay = math.exp(-dt / tau)
    _predict(x, P, T, decay, psd * 0.5 * tau * (1.0 - decay * decay), dt)


@kernel
def init(s, p, w, q, acc_mean, mag_mean, has_mag):
    x, P = s.x, s.P
    for i in range(N):
        x[i] = 0.0
        for j in range(N):
            P[i, j] = 0.0
    x[3:7] = q
    for i in range(3):
        P[i, i] = p.r_gyr
    for i in range(3, N):
        P[i, i] = p.var_q0
    s.dt_prev = 0.0
    m0 = s.mag_ref
    m0[0], m0[1], m0[2] = 1.0, 0.0, 0.0
    if has_mag:
        # the reference field [cos dip, 0, sin dip] from the field seen at rest; the dip is
        # measured against the accelerometer (not the initial q, which may be given and wrong)
        c3 = w.acc_u
        for i in range(3):
            c3[i] = -acc_mean[i]
        K.normalize3(c3)
        n = K.norm3(mag_mean)
        d = (mag_mean[0] * c3[0] + mag_mean[1] * c3[1] + mag_mean[2] * c3[2]) / n
        d = min(1.0, max(-1.0, d))
        m0[0], m0[2] = math.sqrt(1.0 - d * d), d
    s.q[:] = q


def make_update(gain_triple=K.gain_triple, gain_block=K.gain_block, downdate=K.downdate):
    """The update built on the given measurement update (of :mod:`..kernels`; :mod:`..joseph`
    has the reference)."""

    @kernel
    def update(s, p, w, gyr, acc, mag, use_mag, dt):
        x, P, U, W, h, xp = s.x, s.P, w.U, w.W, w.h, w.xp
        flags = 0 if use_mag else K.F_NO_MAG
        if dt != s.dt_prev:  # the same dt sample after sample: exp() saved
            s.dt_prev = dt
            s.decay = math.exp(-dt / p.rate_tau_s)
            s.q_rate = p.ang_acc_psd * 0.5 * p.rate_tau_s * (1.0 - s.decay * s.decay)
        _predict(x, P, w.T, s.decay, s.q_rate, dt)
        gain_triple(x, P, U, W, 0, 0, -1, gyr[0], gyr[1], gyr[2], p.r_gyr)
        m = 3
        acc_u = w.acc_u
        acc_u[:] = acc
        if K.normalize3(acc_u) > 0.0:
            mag_u = w.mag_u
            if use_mag:
                mag_u[:] = mag
                K.normalize3(mag_u)
            xp[:] = x
            eps, J = residual_jacobian(x[3:7], acc_u, mag_u, s.mag_ref, use_mag)
            store_innovations(s, eps)
            rows = 6 if use_mag else 3
            for r in range(rows):
                # h is ∂h_r/∂q on the quaternion states 3..6 and zero on ω; the innovation is
                # that of the model linearised at xp, evaluated at the current estimate
                innov = -eps[r]
                for j in range(4):
                    h[j] = J[4 * r + j]
                    innov -= J[4 * r + j] * (x[3 + j] - xp[3 + j])
                gain_block(x, P, U, W, 3 + r, h, 3, innov, p.r_acc if r < 3 else p.r_mag)
            m = 3 + rows
        else:
            flags |= K.F_ACC_REJECTED
        downdate(P, U, W, m)
        q = x[3:7]
        K.normalize_quat(q)
        s.q[:] = q
        return flags

    return update


def measurement(q, acc_u, mag_u, m0, use_mag):
    """``(h, H)``: the predicted accel/mag directions and ∂h/∂q, for tests and inspection."""
    eps, J = residual_jacobian(np.asarray(q, float), np.zeros(3), np.zeros(3),
                               np.asarray(m0, float), use_mag)
    return np.array(eps), np.array(J).reshape(6, 4)


def transition_matrix(x, dt, tau):
    phi = np.empty((N, N))
    transition(np.asarray(x, float), float(dt), math.exp(-dt / tau), phi)
    return phi


VARIANT = Variant("ekf_quaternion", EkfQuaternionParams, init,
                  make_update(), state=STATE, work=WORK,
                  derived=DERIVED, order=3,
                  summary="7-state EKF [ω, q], ω as a first-order Gauss–Markov process; gyro, "
                  "accel and mag directions fused")
