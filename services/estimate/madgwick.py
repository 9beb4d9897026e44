"""``madgwick`` — complementary filter with gradient descent (Madgwick 2011; thesis §3 "GD").

``q̇ = ½·q⊗ω − β·∇f/|∇f|`` with ``∇f = Jᵀε`` from :mod:`.vector_obs`, integrated over dt.
"""

from __future__ import annotations

import math

from pydantic import Field

from . import kernels as K
from .base import AttitudeFilter, CommonParams
from .vector_obs import gradient, mag_reference_of, residual_jacobian, unit

STATE_SIZE = K.CORE

_BETA = K.P_CORE


class MadgwickParams(CommonParams):
    beta_rad_s: float = Field(
        0.041,
        ge=0,
        description="Gradient step β (rad/s); Madgwick's value for MARG sensors: √(3/4)·gyro "
        "error of ≈ 2.7°/s.",
    )

    def core_values(self):
        return [self.beta_rad_s]


@K.njit(**K.JIT)
def _init(state, prm, q, mag_mean, has_mag):
    state[0:4] = q


@K.njit(**K.JIT)
def _update(state, prm, gyr, acc, mag, use_mag, dt):
    q = state[0:4]
    w, x, y, z = q[0], q[1], q[2], q[3]
    # gyro rate of change ½·q⊗ω
    dw = 0.5 * (-x * gyr[0] - y * gyr[1] - z * gyr[2])
    dx = 0.5 * (w * gyr[0] + y * gyr[2] - z * gyr[1])
    dy = 0.5 * (w * gyr[1] - x * gyr[2] + z * gyr[0])
    dz = 0.5 * (w * gyr[2] + x * gyr[1] - y * gyr[0])
    flags = 0 if use_mag else K.F_NO_MAG
    acc_u, acc_n = unit(acc)
    if acc_n > 0.0:
        mag_u, _ = unit(mag)
        b = mag_reference_of(q, mag_u) if use_mag else (0.0, 0.0, 0.0)
        eps, J = residual_jacobian(q, acc_u, mag_u, b, use_mag)
        g0, g1, g2, g3 = gradient(eps, J)
        gn = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2 + g3 * g3)
        if gn > 0.0:
            beta = prm[_BETA] / gn
            dw -= beta * g0
            dx -= beta * g1
            dy -= beta * g2
            dz -= beta * g3
    else:
        flags |= K.F_ACC_REJECTED
    q[0] = w + dw * dt
    q[1] = x + dx * dt
    q[2] = y + dy * dt
    q[3] = z + dz * dt
    K.normalize_quat(q)
    return flags


_step, _run = K.make_kernels(_init, _update)


class Madgwick(AttitudeFilter):
    name = "madgwick"
    Params = MadgwickParams
    state_size = STATE_SIZE
    _step = staticmethod(_step)
    _run = staticmethod(_run)
