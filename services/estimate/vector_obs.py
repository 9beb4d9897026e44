"""The vector-observation residual shared by the complementary filters (thesis §3, G-N and GD).

``ε(q) = M(q)·ᴱy − ᴮy``: the earth-frame reference directions rotated into the body by the
estimate, minus the measured unit vectors. In NED the accelerometer (specific force) points up,
``d_g = [0, 0, −1]``; the magnetic reference ``b = [b_N, 0, b_D]`` is taken from the current
estimate each sample (Madgwick's trick), so no site-dependent field constant is needed.
"""

from __future__ import annotations

import math

from numba import njit

from .kernels import JIT


@njit(**JIT)
def mag_reference(q, mag_u, b):
    """``b = [√(h_N² + h_E²), 0, h_D]`` with ``h = R(q)·m̂``: the field direction in the earth
    frame with its declination removed."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    mx, my, mz = mag_u[0], mag_u[1], mag_u[2]
    hx = (1 - 2 * (y * y + z * z)) * mx + 2 * (x * y - w * z) * my + 2 * (x * z + w * y) * mz
    hy = 2 * (x * y + w * z) * mx + (1 - 2 * (x * x + z * z)) * my + 2 * (y * z - w * x) * mz
    hz = 2 * (x * z - w * y) * mx + 2 * (y * z + w * x) * my + (1 - 2 * (x * x + y * y)) * mz
    b[0] = math.sqrt(hx * hx + hy * hy)
    b[1] = 0.0
    b[2] = hz


@njit(**JIT)
def residual_jacobian(q, acc_u, mag_u, b, use_mag, eps, J):
    """Fill ``eps`` (6,) and ``J = ∂ε/∂q`` (6, 4); rows 3..5 only when ``use_mag``.

    ``Rᵀ(q)·[d_N, 0, d_D] = d_N·r1 + d_D·r3`` with r1, r3 the first and third rows of R(q).
    """
    w, x, y, z = q[0], q[1], q[2], q[3]
    r30 = 2 * (x * z - w * y)
    r31 = 2 * (y * z + w * x)
    r32 = 1 - 2 * (x * x + y * y)
    # accel: predicted −r3, measured acc_u
    eps[0] = -r30 - acc_u[0]
    eps[1] = -r31 - acc_u[1]
    eps[2] = -r32 - acc_u[2]
    J[0, 0], J[0, 1], J[0, 2], J[0, 3] = 2 * y, -2 * z, 2 * w, -2 * x
    J[1, 0], J[1, 1], J[1, 2], J[1, 3] = -2 * x, -2 * w, -2 * z, -2 * y
    J[2, 0], J[2, 1], J[2, 2], J[2, 3] = 0.0, 4 * x, 4 * y, 0.0
    if not use_mag:
        return
    bn, bd = b[0], b[2]
    r10 = 1 - 2 * (y * y + z * z)
    r11 = 2 * (x * y - w * z)
    r12 = 2 * (x * z + w * y)
    eps[3] = bn * r10 + bd * r30 - mag_u[0]
    eps[4] = bn * r11 + bd * r31 - mag_u[1]
    eps[5] = bn * r12 + bd * r32 - mag_u[2]
    J[3, 0] = bd * -2 * y
    J[3, 1] = bd * 2 * z
    J[3, 2] = bn * -4 * y + bd * -2 * w
    J[3, 3] = bn * -4 * z + bd * 2 * x
    J[4, 0] = bn * -2 * z + bd * 2 * x
    J[4, 1] = bn * 2 * y + bd * 2 * w
    J[4, 2] = bn * 2 * x + bd * 2 * z
    J[4, 3] = bn * -2 * w + bd * 2 * y
    J[5, 0] = bn * 2 * y
    J[5, 1] = bn * 2 * z + bd * -4 * x
    J[5, 2] = bn * 2 * w + bd * -4 * y
    J[5, 3] = bn * 2 * x
