"""Compiled vector, quaternion and DCM algebra shared by every filter: norms, the exact gyro
step of a quaternion and of a DCM row, DCM ↔ quaternion, TRIAD from one accelerometer (and
magnetometer) sample, and the output conversion (ENU, Euler angles). Nothing here allocates.
"""

from __future__ import annotations

import math

from .jit import kernel


@kernel(inline=True)
def lowpass_alpha(dt, tau):
    """The gain of a first-order low-pass of time constant ``tau`` over one step ``dt`` (1: no
    low-pass)."""
    return 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)


@kernel(inline=True)
def norm3(v):
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


@kernel(inline=True)
def copy_into(dst, src):
    """``dst[:] = src`` for arrays of one length, without the shape check (and the error
    message numba compiles for it in every function that slices)."""
    for i in range(dst.shape[0]):
        dst[i] = src[i]


@kernel(inline=True)
def normalize_quat(q):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if n > 0.0 and math.isfinite(n):
        q[0] /= n
        q[1] /= n
        q[2] /= n
        q[3] /= n
    else:
        q[0], q[1], q[2], q[3] = 1.0, 0.0, 0.0, 0.0


@kernel(inline=True)
def normalize3(v):
    n = norm3(v)
    if n > 0.0:
        v[0] /= n
        v[1] /= n
        v[2] /= n
    return n


@kernel(inline=True)
def quat_integrate(q, wx, wy, wz, dt):
    """``q ← q ⊗ exp(½·ω·dt)``: exact for a constant body rate over the step."""
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    half = 0.5 * n * dt
    if n > 1e-12:
        c, s = cos_sin(half)
        s /= n
    else:
        s = 0.5 * dt
        c = 1.0
    dw, dx, dy, dz = c, wx * s, wy * s, wz * s
    w, x, y, z = q[0], q[1], q[2], q[3]
    q[0] = w * dw - x * dx - y * dy - z * dz
    q[1] = w * dx + x * dw + y * dz - z * dy
    q[2] = w * dy - x * dz + y * dw + z * dx
    q[3] = w * dz + x * dy - y * dx + z * dw
    normalize_quat(q)


@kernel(inline=True)
def cos_sin(th):
    """``(cos θ, sin θ)``; for |θ| < 0.1 (a rotation in one sample) by their Taylor series, whose
    truncation error (< θ¹¹/11! ≈ 3e-19) is below the rounding of the library functions, at a
    fraction of their cost."""
    if abs(th) < 0.1:
        t2 = th * th
        c = 1.0 - t2 * (1 / 2 - t2 * (1 / 24 - t2 * (1 / 720 - t2 * (1 / 40320 - t2 / 3628800))))
        s = th * (1.0 - t2 * (1 / 6 - t2 * (1 / 120 - t2 * (1 / 5040 - t2 / 362880))))
        return c, s
    return math.cos(th), math.sin(th)


@kernel(inline=True)
def rotate_row_by_rate(c, wx, wy, wz, dt):
    """Propagate one row ``c`` of ``C_b^n`` through ``ċ = c × ω`` exactly (a rotation by −ω·dt).

    Rodrigues: ``c ← c·cosθ + (k × c)·sinθ + k(k·c)(1 − cosθ)`` with ``k = −ω/|ω|``, θ = |ω|dt.
    Any body-frame vector fixed in the earth frame (the field, gravity) obeys the same equation.
    """
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    if n < 1e-12:
        return
    th = n * dt
    kx, ky, kz = -wx / n, -wy / n, -wz / n
    ct, st = cos_sin(th)
    kc = kx * c[0] + ky * c[1] + kz * c[2]
    x = c[0] * ct + (ky * c[2] - kz * c[1]) * st + kx * kc * (1.0 - ct)
    y = c[1] * ct + (kz * c[0] - kx * c[2]) * st + ky * kc * (1.0 - ct)
    z = c[2] * ct + (kx * c[1] - ky * c[0]) * st + kz * kc * (1.0 - ct)
    c[0], c[1], c[2] = x, y, z


@kernel(inline=True)
def quat_from_rows(c1, c2, c3, q):
    """Quaternion of the DCM with rows c1, c2, c3 (body→earth), Shepperd's method."""
    r00, r01, r02 = c1[0], c1[1], c1[2]
    r10, r11, r12 = c2[0], c2[1], c2[2]
    r20, r21, r22 = c3[0], c3[1], c3[2]
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q[0], q[1], q[2], q[3] = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(max(1.0 + r00 - r11 - r22, 1e-300))
        q[0], q[1], q[2], q[3] = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r00 - r22, 1e-300))
        q[0], q[1], q[2], q[3] = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r00 - r11, 1e-300))
        q[0], q[1], q[2], q[3] = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    if q[0] < 0.0:
        q[0], q[1], q[2], q[3] = -q[0], -q[1], -q[2], -q[3]
    normalize_quat(q)


@kernel
def rows_from_quat(q, c1, c2, c3):
    w, x, y, z = q[0], q[1], q[2], q[3]
    c1[0], c1[1], c1[2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    c2[0], c2[1], c2[2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    c3[0], c3[1], c3[2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)


@kernel(inline=True)
def cross_into(a, b, out):
    x = a[1] * b[2] - a[2] * b[1]
    y = a[2] * b[0] - a[0] * b[2]
    z = a[0] * b[1] - a[1] * b[0]
    out[0], out[1], out[2] = x, y, z


@kernel(inline=True)
def north_row(mag, c3, c1):
    """Tilt-compensated magnetometer: the horizontal part of ``mag`` (unit), i.e. row 1 of C.

    This is the thesis's ``Xh, Yh`` heading formula written without Euler angles (and so without
    their singularity): ``m_b = m_N·c1 + m_D·c3`` in NED, so ``c1 ∝ m_b − (m_b·c3)·c3``.
    Returns the horizontal norm (0 when the field is vertical and no heading exists).
    """
    d = mag[0] * c3[0] + mag[1] * c3[1] + mag[2] * c3[2]
    c1[0] = mag[0] - d * c3[0]
    c1[1] = mag[1] - d * c3[1]
    c1[2] = mag[2] - d * c3[2]
    return normalize3(c1)


@kernel(shared=True)
def triad(acc, mag, use_mag, q, rows):
    """Attitude from one accelerometer (+ magnetometer) sample; yaw 0 without a magnetometer.
    ``rows`` (3×3) is scratch for the DCM rows."""
    c1, c2, c3 = rows[0], rows[1], rows[2]
    c3[0], c3[1], c3[2] = -acc[0], -acc[1], -acc[2]
    if normalize3(c3) == 0.0:
        q[0], q[1], q[2], q[3] = 1.0, 0.0, 0.0, 0.0
        return
    h = 0.0
    if use_mag:
        h = north_row(mag, c3, c1)
    if h < 1e-9:
        # no heading: put body x (or y, near pitch ±90°) in the north-down plane, i.e. yaw 0
        c2[0], c2[1], c2[2] = 1.0, 0.0, 0.0
        if abs(c3[0]) > 0.95:
            c2[0], c2[1] = 0.0, 1.0
        north_row(c2, c3, c1)
    cross_into(c3, c1, c2)
    quat_from_rows(c1, c2, c3, q)


@kernel(inline=True)
def output(q, enu, out_q, out_euler):
    """``out_q`` = the estimate (converted to ENU when ``enu``), ``out_euler`` = its Z-Y-X Euler
    angles — what ``update()`` returns."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    if enu:
        # Q_ENU_FROM_NED ⊗ q with Q_ENU_FROM_NED = [0, s, s, 0], s = √½
        s = math.sqrt(0.5)
        w, x, y, z = s * (-x - y), s * (w + z), s * (w - z), s * (y - x)
    out_q[0], out_q[1], out_q[2], out_q[3] = w, x, y, z
    out_euler[0] = math.atan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    out_euler[1] = -math.asin(min(1.0, max(-1.0, 2 * (x * z - w * y))))
    out_euler[2] = math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
