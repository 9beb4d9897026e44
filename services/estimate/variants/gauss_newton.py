"""``gauss_newton`` — complementary filter with a Gauss–Newton observation (thesis §3 "G-N").

Each sample: the gyro predicts ``q⁻ = q ⊗ exp(½·ω·dt)``; Gauss–Newton steps
``q ← q − (JᵀJ + λI)⁻¹·Jᵀε`` from ``q⁻`` turn the accelerometer (+ magnetometer) into an attitude
observation ``q_obs``; the two are blended, ``q = q⁻ + k·(q_obs − q⁻)`` with
``k = 1 − exp(−dt/τ)`` so the blend does not depend on the sample rate. The small damping λ makes
the step defined in 6D, where yaw is unobservable and JᵀJ is singular: the step then leaves yaw
alone.
"""

from __future__ import annotations

import math

from pydantic import Field

from .. import kernels as K
from ..base import CommonParams, Variant
from ..jit import kernel
from ..layout import Var
from ..vector_obs import mag_reference_of, residual_jacobian, store_innovations, unit


class GaussNewtonParams(CommonParams):
    tau_s: float = Field(
        69.78, gt=0, description="Time constant of the accel/mag correction (s): larger trusts "
        "the gyro longer."
    )
    iterations: int = Field(1, ge=1, le=10, description="Gauss–Newton steps per sample.")
    damping: float = Field(
        1e-3, gt=0, description="Levenberg damping λ added to JᵀJ (dimensionless)."
    )


WORK = (Var("q_obs", 4, "the Gauss–Newton attitude observation"),)


@kernel
def init(s, p, w, q, acc_mean, mag_mean, has_mag):
    K.copy_into(s.q, q)


@kernel(inline=True)
def solve4(a00, a01, a02, a03, a11, a12, a13, a22, a23, a33, b0, b1, b2, b3):
    """Solve the symmetric positive definite 4×4 system ``A·x = b`` (Cholesky, unrolled)."""
    l00 = math.sqrt(a00)
    l10 = a01 / l00
    l20 = a02 / l00
    l30 = a03 / l00
    l11 = math.sqrt(a11 - l10 * l10)
    l21 = (a12 - l20 * l10) / l11
    l31 = (a13 - l30 * l10) / l11
    l22 = math.sqrt(a22 - l20 * l20 - l21 * l21)
    l32 = (a23 - l30 * l20 - l31 * l21) / l22
    l33 = math.sqrt(a33 - l30 * l30 - l31 * l31 - l32 * l32)
    y0 = b0 / l00
    y1 = (b1 - l10 * y0) / l11
    y2 = (b2 - l20 * y0 - l21 * y1) / l22
    y3 = (b3 - l30 * y0 - l31 * y1 - l32 * y2) / l33
    x3 = y3 / l33
    x2 = (y2 - l32 * x3) / l22
    x1 = (y1 - l21 * x2 - l31 * x3) / l11
    x0 = (y0 - l10 * x1 - l20 * x2 - l30 * x3) / l00
    return x0, x1, x2, x3


@kernel(inline=True)
def gn_observation(s, qo, acc_u, mag_u, b, use_mag, iterations, damping):
    """Refine ``qo`` in place by Gauss–Newton steps on ``|ε(q)|²``; the first step's residual
    is the sample's innovation."""
    for it in range(iterations):
        e, J = residual_jacobian(qo, acc_u, mag_u, b, use_mag)
        if it == 0:
            store_innovations(s, e)
        a00 = a01 = a02 = a03 = a11 = a12 = a13 = a22 = a23 = a33 = 0.0
        g0 = g1 = g2 = g3 = 0.0
        for r in range(6):
            j0, j1, j2, j3 = J[4 * r], J[4 * r + 1], J[4 * r + 2], J[4 * r + 3]
            a00 += j0 * j0
            a01 += j0 * j1
            a02 += j0 * j2
            a03 += j0 * j3
            a11 += j1 * j1
            a12 += j1 * j2
            a13 += j1 * j3
            a22 += j2 * j2
            a23 += j2 * j3
            a33 += j3 * j3
            g0 += j0 * e[r]
            g1 += j1 * e[r]
            g2 += j2 * e[r]
            g3 += j3 * e[r]
        d0, d1, d2, d3 = solve4(a00 + damping, a01, a02, a03, a11 + damping, a12, a13,
                                a22 + damping, a23, a33 + damping, g0, g1, g2, g3)
        qo[0] -= d0
        qo[1] -= d1
        qo[2] -= d2
        qo[3] -= d3
        K.normalize_quat(qo)


@kernel
def update(s, p, w, gyr, acc, mag, use_mag, dt):
    q = s.q
    K.quat_integrate(q, gyr[0], gyr[1], gyr[2], dt)
    flags = 0 if use_mag else K.F_NO_MAG
    acc_u, acc_n = unit(acc)
    if acc_n == 0.0:
        return flags | K.F_ACC_REJECTED
    mag_u, _ = unit(mag)
    b = mag_reference_of(q, mag_u) if use_mag else (0.0, 0.0, 0.0)
    qo = w.q_obs
    K.copy_into(qo, q)
    gn_observation(s, qo, acc_u, mag_u, b, use_mag, p.iterations, p.damping)
    # blend towards the observation's nearest sign (q and −q are one rotation)
    sign = 1.0 if qo[0] * q[0] + qo[1] * q[1] + qo[2] * q[2] + qo[3] * q[3] >= 0.0 else -1.0
    k = K.lowpass_alpha(dt, p.tau_s)
    for i in range(4):
        q[i] += k * (sign * qo[i] - q[i])
    K.normalize_quat(q)
    return flags


VARIANT = Variant("gauss_newton", GaussNewtonParams, init, update, work=WORK, order=1,
                  summary="complementary filter: gyro prediction blended (time constant tau_s) "
                  "with a Gauss–Newton attitude from accel + mag")
