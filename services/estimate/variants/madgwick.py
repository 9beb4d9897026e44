"""``madgwick`` — complementary filter with gradient descent (Madgwick 2011; thesis §3 "GD").

``q̇ = ½·q⊗ω − β·∇f/|∇f|`` with ``∇f = Jᵀε`` from :mod:`..vector_obs`, integrated over dt.
"""

from __future__ import annotations

import math

from pydantic import Field

from .. import kernels as K
from ..base import CommonParams, Variant
from ..jit import kernel
from ..vector_obs import gradient, mag_reference_of, residual_jacobian, store_innovations, unit


class MadgwickParams(CommonParams):
    beta_rad_s: float = Field(
        0.01552,
        ge=0,
        description="Gradient step β (rad/s); Madgwick's value for MARG sensors: √(3/4)·gyro "
        "error of ≈ 2.7°/s.",
    )


@kernel
def init(s, p, w, q, acc_mean, mag_mean, has_mag):
    K.copy_into(s.q, q)


@kernel
def update(s, p, w, gyr, acc, mag, use_mag, dt):
    q = s.q
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    # gyro rate of change ½·q⊗ω
    dw = 0.5 * (-qx * gyr[0] - qy * gyr[1] - qz * gyr[2])
    dx = 0.5 * (qw * gyr[0] + qy * gyr[2] - qz * gyr[1])
    dy = 0.5 * (qw * gyr[1] - qx * gyr[2] + qz * gyr[0])
    dz = 0.5 * (qw * gyr[2] + qx * gyr[1] - qy * gyr[0])
    flags = 0 if use_mag else K.F_NO_MAG
    acc_u, acc_n = unit(acc)
    if acc_n > 0.0:
        mag_u, _ = unit(mag)
        b = mag_reference_of(q, mag_u) if use_mag else (0.0, 0.0, 0.0)
        eps, J = residual_jacobian(q, acc_u, mag_u, b, use_mag)
        store_innovations(s, eps)
        g0, g1, g2, g3 = gradient(eps, J)
        gn = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2 + g3 * g3)
        if gn > 0.0:
            beta = p.beta_rad_s / gn
            dw -= beta * g0
            dx -= beta * g1
            dy -= beta * g2
            dz -= beta * g3
    else:
        flags |= K.F_ACC_REJECTED
    q[0] = qw + dw * dt
    q[1] = qx + dx * dt
    q[2] = qy + dy * dt
    q[3] = qz + dz * dt
    K.normalize_quat(q)
    return flags


VARIANT = Variant("madgwick", MadgwickParams, init, update, order=2,
                  summary="Madgwick's gradient-descent filter, gain β")
