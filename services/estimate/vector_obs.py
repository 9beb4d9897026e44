"""The vector-observation residual shared by the complementary filters (thesis §3, G-N and GD).

``ε(q) = M(q)·ᴱy − ᴮy``: the earth-frame reference directions rotated into the body by the
estimate, minus the measured unit vectors. In NED the accelerometer (specific force) points up,
``d_g = [0, 0, −1]``; the magnetic reference ``b = [b_N, 0, b_D]`` is taken from the current
estimate each sample (Madgwick's trick), so no site-dependent field constant is needed.
"""

from __future__ import annotations

import math

from .jit import kernel


@kernel(inline=True)
def mag_reference_of(q, mag_u):
    """``b = (√(h_N² + h_E²), 0, h_D)`` with ``h = R(q)·m̂``: the field direction in the earth
    frame with its declination removed."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    mx, my, mz = mag_u[0], mag_u[1], mag_u[2]
    hx = (1 - 2 * (y * y + z * z)) * mx + 2 * (x * y - w * z) * my + 2 * (x * z + w * y) * mz
    hy = 2 * (x * y + w * z) * mx + (1 - 2 * (x * x + z * z)) * my + 2 * (y * z - w * x) * mz
    hz = 2 * (x * z - w * y) * mx + 2 * (y * z + w * x) * my + (1 - 2 * (x * x + y * y)) * mz
    return math.sqrt(hx * hx + hy * hy), 0.0, hz


@kernel
def mag_reference(q, mag_u, b):
    """:func:`mag_reference_of` into the array ``b``."""
    b[0], b[1], b[2] = mag_reference_of(q, mag_u)


@kernel(inline=True)
def unit(v):
    """``(v/|v|, |v|)`` as a 3-tuple and a float; ``((0, 0, 0), 0)`` for a zero vector."""
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if n > 0.0:
        return (v[0] / n, v[1] / n, v[2] / n), n
    return (0.0, 0.0, 0.0), 0.0


@kernel(inline=True)
def residual_jacobian(q, acc_u, mag_u, b, use_mag):
    """``(ε, J)`` with ``ε`` a 6-tuple and ``J = ∂ε/∂q`` a 24-tuple (6×4, row-major).

    ``Rᵀ(q)·[d_N, 0, d_D] = d_N·r1 + d_D·r3`` with r1, r3 the first and third rows of R(q).
    Without ``use_mag`` the magnetometer rows are zero. Returned as tuples so that the compiled
    callers keep everything in registers.
    """
    w, x, y, z = q[0], q[1], q[2], q[3]
    r30 = 2 * (x * z - w * y)
    r31 = 2 * (y * z + w * x)
    r32 = 1 - 2 * (x * x + y * y)
    # accel: predicted −r3, measured acc_u
    e0 = -r30 - acc_u[0]
    e1 = -r31 - acc_u[1]
    e2 = -r32 - acc_u[2]
    ja = (2 * y, -2 * z, 2 * w, -2 * x,
          -2 * x, -2 * w, -2 * z, -2 * y,
          0.0, 4 * x, 4 * y, 0.0)
    if not use_mag:
        return (e0, e1, e2, 0.0, 0.0, 0.0), ja + (0.0,) * 12
    bn, bd = b[0], b[2]
    r10 = 1 - 2 * (y * y + z * z)
    r11 = 2 * (x * y - w * z)
    r12 = 2 * (x * z + w * y)
    e3 = bn * r10 + bd * r30 - mag_u[0]
    e4 = bn * r11 + bd * r31 - mag_u[1]
    e5 = bn * r12 + bd * r32 - mag_u[2]
    jm = (-2 * bd * y, 2 * bd * z, -4 * bn * y - 2 * bd * w, -4 * bn * z + 2 * bd * x,
          -2 * bn * z + 2 * bd * x, 2 * bn * y + 2 * bd * w, 2 * bn * x + 2 * bd * z,
          -2 * bn * w + 2 * bd * y,
          2 * bn * y, 2 * bn * z - 4 * bd * x, 2 * bn * w - 4 * bd * y, 2 * bn * x)
    return (e0, e1, e2, e3, e4, e5), ja + jm


@kernel(inline=True)
def gradient(eps, J):
    """``Jᵀε`` (4-tuple)."""
    g0 = g1 = g2 = g3 = 0.0
    for r in range(6):
        g0 += J[4 * r] * eps[r]
        g1 += J[4 * r + 1] * eps[r]
        g2 += J[4 * r + 2] * eps[r]
        g3 += J[4 * r + 3] * eps[r]
    return g0, g1, g2, g3


@kernel(inline=True)
def store_innovations(s, eps):
    """The squared norms of the accel and mag parts of ``ε`` into the state record."""
    s.acc_innov_sq = eps[0] * eps[0] + eps[1] * eps[1] + eps[2] * eps[2]
    s.mag_innov_sq = eps[3] * eps[3] + eps[4] * eps[4] + eps[5] * eps[5]
