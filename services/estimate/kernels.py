"""Compiled building blocks shared by every filter: quaternion/DCM algebra, the scalar Kalman
update, TRIAD initialisation, the magnetometer-delay compensation, and the per-sample driver that
handles bad input, time jumps, the initial rest (gyro-bias) calibration and the ``run`` loop.

A variant writes two functions, ``init(s, p, w, q, acc_mean, mag_mean, has_mag)`` and
``update(s, p, w, gyr, acc, mag, use_mag, dt) -> flags``; :func:`make_driver` wraps them into the
compiled entry points ``update`` (one sample, then the output), ``run`` (a batch loop over the
same ``step``) and ``output``, so the batch result is by construction the result of successive
single updates. ``s``, ``p``, ``w`` are the records of :mod:`.layout`: the state (the driver's
fields below plus the variant's), the parameters and the scratch. Nothing here allocates per
sample.
"""

from __future__ import annotations

import math

import numpy as np

from .jit import kernel
from .layout import Var

# Flags returned per sample (a bitmask); documented in base.Flag.
F_HELD = 1
F_NO_MAG = 2
F_ACC_REJECTED = 4
F_CALIBRATING = 8
F_UNINITIALISED = 16
F_MAG_DISTURBED = 32
F_ACC_DISTURBED = 64
F_TIME_JUMP = 128

PHASE_UNINITIALISED, PHASE_CALIBRATING, PHASE_RUNNING = 0, 1, 2

#: Gyro samples the magnetometer-delay compensation remembers (0.1 s at up to 2.5 kHz).
DELAY_SAMPLES = 256
#: The largest ``mag_delay_s`` accepted (s).
MAX_MAG_DELAY_S = 0.1

#: The driver's own state, first in every variant's state record.
DRIVER_STATE = (
    Var("q", 4, "the estimate: body→NED quaternion, scalar first"),
    Var("phase", (), "0: no valid sample yet, 1: initial rest (calibrating), 2: running", "i8"),
    Var("flags", (), "the last sample's Flag bits", "i8"),
    Var("bias", 3, "gyro bias subtracted before the filter sees the gyro (rad/s)"),
    Var("acc_innov_sq", (), "squared norm of the last accelerometer innovation (the "
        "variant's measurement units: unit vector or g)"),
    Var("mag_innov_sq", (), "squared norm of the last magnetometer innovation (unit vector)"),
    Var("time_jumps", (), "samples whose dt exceeded max_dt_s (re-initialised)", "i8"),
    Var("has_q0", (), "an initial quaternion was given", "?", public=False),
    Var("q0", 4, "the initial quaternion given, body→NED", public=False),
    Var("rest_n", (), "samples in the initial rest", public=False),
    Var("rest_t", (), "seconds in the initial rest", public=False),
    Var("rest_gyr_sum", 3, "sum of the gyro over the rest", public=False),
    Var("rest_acc_sum", 3, "sum of the accelerometer over the rest", public=False),
    Var("rest_mag_sum", 3, "sum of the magnetometer over the rest", public=False),
    Var("rest_mag_n", (), "magnetometer samples in the rest", public=False),
    Var("delay_head", (), "index of the newest entry of the gyro history", "i8", public=False),
    Var("delay_count", (), "entries in the gyro history", "i8", public=False),
    Var("delay_gyr", (DELAY_SAMPLES, 3), "recent bias-corrected gyro samples (ring)",
        public=False),
    Var("delay_dt", DELAY_SAMPLES, "their intervals (s)", public=False),
)

#: The driver's scratch, first in every variant's scratch record.
DRIVER_WORK = (
    Var("gyr_in", 3, "the sample's gyro (rad/s)"),
    Var("acc_in", 3, "the sample's accelerometer (m/s², specific force)"),
    Var("mag_in", 3, "the sample's magnetometer"),
    Var("gyr_c", 3, "the bias-corrected gyro handed to the variant"),
    Var("mag_c", 3, "the delay-compensated magnetometer handed to the variant"),
    Var("acc_mean", 3, "mean accelerometer over the rest"),
    Var("mag_mean", 3, "mean magnetometer over the rest"),
    Var("q_init", 4, "the attitude handed to the variant's init"),
    Var("rows", (3, 3), "DCM rows for TRIAD"),
)

# ---------------------------------------------------------------------------------------------
# Small vector / quaternion algebra


@kernel(inline=True)
def norm3(v):
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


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


@kernel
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


@kernel
def output(q, enu, out):
    """``out[0:4]`` = the estimate (converted to ENU when ``enu``), ``out[4:7]`` = its Z-Y-X
    Euler angles — what ``update()`` returns."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    if enu:
        # Q_ENU_FROM_NED ⊗ q with Q_ENU_FROM_NED = [0, s, s, 0], s = √½
        s = math.sqrt(0.5)
        w, x, y, z = s * (-x - y), s * (w + z), s * (w - z), s * (y - x)
    out[0], out[1], out[2], out[3] = w, x, y, z
    out[4] = math.atan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    out[5] = -math.asin(min(1.0, max(-1.0, 2 * (x * z - w * y))))
    out[6] = math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


# ---------------------------------------------------------------------------------------------
# The Kalman measurement update, one scalar at a time, P written once per batch
#
# For a scalar measurement z = h·x + v, v ~ N(0, r), with u = P h and s = hᵀ P h + r, the
# optimal update is x ← x + u·ν/s and P ← P − u uᵀ/s. This equals the Joseph form
# (I − k hᵀ) P (I − k hᵀ)ᵀ + r k kᵀ algebraically for the optimal gain k = u/s (joseph.py keeps
# the Joseph form; the long-run test compares whole runs). A sample's m measurements are fused
# in order, each against the state the previous ones left (sequential = batch for a diagonal
# R), but P is written once: measurement k's u_k = P_{k−1} h_k = P h_k − Σ_{l<k} u_l (w_l·h_k)
# with w_l = u_l/s_l, and the batch ends with P ← P − Σ_k u_k w_kᵀ, computed on the upper
# triangle and written to both (P stays symmetric to the last bit). One division per measurement
# and one pass over P, instead of m passes.


@kernel(inline=True)
def _gain_tail(x, U, W, k, s, innov):
    """``U[k]`` holds u_k: finish measurement k (``W[k]``, the state). A non-positive ``s``
    drops the measurement (zero row)."""
    n = x.shape[0]
    uk, wk = U[k], W[k]
    if not (s > 0.0) or not math.isfinite(s):
        for a in range(n):
            uk[a] = 0.0
            wk[a] = 0.0
        return False
    inv = 1.0 / s
    g = innov * inv
    for a in range(n):
        wk[a] = uk[a] * inv
        x[a] += uk[a] * g
    return True


@kernel(inline=True)
def gain_unit(x, P, U, W, k, i, j, innov, r):
    """Measurement ``k`` of a batch with ``h = e_i`` (one state measured directly; ``j < 0``)
    or ``h = e_i + e_j``; ``innov`` = z − h·x at the current x. Updates x; P waits for
    :func:`downdate`. False if dropped (innovation variance not positive)."""
    n = x.shape[0]
    uk = U[k]
    if j >= 0:
        for a in range(n):
            uk[a] = P[i, a] + P[j, a]  # = (P h)_a, P symmetric
        for l in range(k):
            d = W[l, i] + W[l, j]
            for a in range(n):
                uk[a] -= U[l, a] * d
        s = uk[i] + uk[j] + r
    else:
        for a in range(n):
            uk[a] = P[i, a]
        for l in range(k):
            d = W[l, i]
            for a in range(n):
                uk[a] -= U[l, a] * d
        s = uk[i] + r
    return _gain_tail(x, U, W, k, s, innov)


@kernel(inline=True)
def gain_triple(x, P, U, W, k0, i, j, z0, z1, z2, r):
    """Measurements ``k0 .. k0+2`` (k0 = 0 or 3) of a batch: ``h_t = e_{i+t}`` (+ ``e_{j+t}``
    when j ≥ 0) for t = 0, 1, 2, each of variance ``r``, measured ``z_t`` — the three gyro axes,
    or one measured row of C. Equal to three :func:`gain_unit` calls, but the three gains are
    solved on their 3×3 block in registers and the state and batch rows written in two passes.
    """
    n = x.shape[0]
    jj = j if j >= 0 else i  # h_t·v = v[i+t] + wj·v[jj+t]
    wj = 1.0 if j >= 0 else 0.0
    U0, U1, U2 = U[k0], U[k0 + 1], U[k0 + 2]
    W0, W1, W2 = W[k0], W[k0 + 1], W[k0 + 2]
    # P_{k0} h_t: the rows of P, less the batch's earlier three measurements (k0 = 3)
    if k0 > 0:
        d00 = W[0, i] + wj * W[0, jj]
        d01 = W[1, i] + wj * W[1, jj]
        d02 = W[2, i] + wj * W[2, jj]
        d10 = W[0, i + 1] + wj * W[0, jj + 1]
        d11 = W[1, i + 1] + wj * W[1, jj + 1]
        d12 = W[2, i + 1] + wj * W[2, jj + 1]
        d20 = W[0, i + 2] + wj * W[0, jj + 2]
        d21 = W[1, i + 2] + wj * W[1, jj + 2]
        d22 = W[2, i + 2] + wj * W[2, jj + 2]
        for a in range(n):
            p0, p1, p2 = U[0, a], U[1, a], U[2, a]
            U0[a] = P[i, a] + wj * P[jj, a] - p0 * d00 - p1 * d01 - p2 * d02
            U1[a] = P[i + 1, a] + wj * P[jj + 1, a] - p0 * d10 - p1 * d11 - p2 * d12
            U2[a] = P[i + 2, a] + wj * P[jj + 2, a] - p0 * d20 - p1 * d21 - p2 * d22
    else:
        for a in range(n):
            U0[a] = P[i, a] + wj * P[jj, a]
            U1[a] = P[i + 1, a] + wj * P[jj + 1, a]
            U2[a] = P[i + 2, a] + wj * P[jj + 2, a]
    # the block h_t·P_{k0}·h_t' and the innovations at the current state
    b00 = U0[i] + wj * U0[jj]
    b01 = U0[i + 1] + wj * U0[jj + 1]
    b02 = U0[i + 2] + wj * U0[jj + 2]
    b11 = U1[i + 1] + wj * U1[jj + 1]
    b12 = U1[i + 2] + wj * U1[jj + 2]
    b22 = U2[i + 2] + wj * U2[jj + 2]
    v0 = z0 - (x[i] + wj * x[jj])
    v1 = z1 - (x[i + 1] + wj * x[jj + 1])
    v2 = z2 - (x[i + 2] + wj * x[jj + 2])
    # measurement 0, then 1 and 2 against what the earlier ones left (a dropped one: inverse 0)
    s0 = b00 + r
    i0 = 1.0 / s0 if s0 > 0.0 and math.isfinite(s0) else 0.0
    a1, a2, g0 = b01 * i0, b02 * i0, v0 * i0
    s1 = b11 - b01 * a1 + r
    i1 = 1.0 / s1 if s1 > 0.0 and math.isfinite(s1) else 0.0
    e12 = b12 - b02 * a1
    c2, g1 = e12 * i1, (v1 - b01 * g0) * i1
    s2 = b22 - b02 * a2 - e12 * c2 + r
    i2 = 1.0 / s2 if s2 > 0.0 and math.isfinite(s2) else 0.0
    g2 = (v2 - b02 * g0 - e12 * g1) * i2
    for a in range(n):
        u0 = U0[a]
        u1 = U1[a] - u0 * a1
        u2 = U2[a] - u0 * a2 - u1 * c2
        U1[a] = u1
        U2[a] = u2
        W0[a] = u0 * i0
        W1[a] = u1 * i1
        W2[a] = u2 * i2
        x[a] += u0 * g0 + u1 * g1 + u2 * g2


@kernel(inline=True)
def gain_block(x, P, U, W, k, h, c0, innov, r):
    """As :func:`gain_unit` for an ``h`` that is zero outside ``c0 .. c0+len(h)`` (``h`` holds
    those entries)."""
    n = x.shape[0]
    m = h.shape[0]
    uk = U[k]
    for a in range(n):
        acc = 0.0
        for j in range(m):
            acc += P[c0 + j, a] * h[j]
        uk[a] = acc
    for l in range(k):
        d = 0.0
        for j in range(m):
            d += W[l, c0 + j] * h[j]
        for a in range(n):
            uk[a] -= U[l, a] * d
    s = r
    for j in range(m):
        s += h[j] * uk[c0 + j]
    return _gain_tail(x, U, W, k, s, innov)


@kernel(inline=True)
def _downdate3(P, U, W, k0):
    """``P ← P − Σ_{k0 ≤ k < k0+3} u_k w_kᵀ`` on the upper triangle, mirrored. The u entries of
    row a are held in locals: P's stores could alias them (one record), so the compiler would
    reload them for every entry."""
    n = P.shape[0]
    for a in range(n):
        u0, u1, u2 = U[k0, a], U[k0 + 1, a], U[k0 + 2, a]
        for b in range(a, n):
            v = P[a, b] - u0 * W[k0, b] - u1 * W[k0 + 1, b] - u2 * W[k0 + 2, b]
            P[a, b] = v
            P[b, a] = v


@kernel(inline=True)
def _downdate6(P, U, W):
    n = P.shape[0]
    for a in range(n):
        u0, u1, u2 = U[0, a], U[1, a], U[2, a]
        u3, u4, u5 = U[3, a], U[4, a], U[5, a]
        for b in range(a, n):
            v = (P[a, b] - u0 * W[0, b] - u1 * W[1, b] - u2 * W[2, b]
                 - u3 * W[3, b] - u4 * W[4, b] - u5 * W[5, b])
            P[a, b] = v
            P[b, a] = v


@kernel(inline=True)
def downdate(P, U, W, m):
    """End of a batch of ``m`` measurements: ``P ← P − Σ_k u_k w_kᵀ`` (unrolled for the
    batches of whole triples the variants make)."""
    if m == 6 or m == 9:
        _downdate6(P, U, W)
        if m == 9:
            _downdate3(P, U, W, 6)
    elif m == 3:
        _downdate3(P, U, W, 0)
    else:
        n = P.shape[0]
        for a in range(n):
            for b in range(a, n):
                v = P[a, b]
                for k in range(m):
                    v -= U[k, a] * W[k, b]
                P[a, b] = v
                P[b, a] = v


@kernel
def symmetrize_from_upper(P):
    n = P.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            P[j, i] = P[i, j]


# ---------------------------------------------------------------------------------------------
# Magnetometer delay: the sample measured the field ``delay`` seconds ago; rotate it forward by
# the body's rotation since then. A body vector fixed in the earth frame obeys ṁ = m × ω, so m is
# propagated through the gyro samples of the last ``delay`` seconds, oldest first (the oldest in
# part), each with its own interval.


@kernel
def delay_push(hist_gyr, hist_dt, head, count, gyr, dt):
    """Add one gyro sample to the ring; returns the new ``(head, count)``."""
    size = hist_dt.shape[0]
    head = (head + 1) % size
    hist_gyr[head, 0] = gyr[0]
    hist_gyr[head, 1] = gyr[1]
    hist_gyr[head, 2] = gyr[2]
    hist_dt[head] = dt
    return head, min(count + 1, size)


@kernel
def delay_compensate(hist_gyr, hist_dt, head, count, delay, mag, out):
    """``out`` = ``mag`` carried forward over the last ``delay`` seconds of the ring."""
    size = hist_dt.shape[0]
    out[0], out[1], out[2] = mag[0], mag[1], mag[2]
    # how far back the delay reaches: k samples in full before the partial oldest one
    covered = 0.0
    k = 0
    while k < count and covered + hist_dt[(head - k) % size] < delay:
        covered += hist_dt[(head - k) % size]
        k += 1
    if k < count:
        i = (head - k) % size
        rotate_row_by_rate(out, hist_gyr[i, 0], hist_gyr[i, 1], hist_gyr[i, 2], delay - covered)
    for back in range(k - 1, -1, -1):
        i = (head - back) % size
        rotate_row_by_rate(out, hist_gyr[i, 0], hist_gyr[i, 1], hist_gyr[i, 2], hist_dt[i])


@kernel(entry="compensate_mag_delay")
def compensate_mag_delay_batch(gyr, mag, dts, delay, out):
    hist_gyr = np.zeros((DELAY_SAMPLES, 3))
    hist_dt = np.zeros(DELAY_SAMPLES)
    head, count = 0, 0
    for k in range(gyr.shape[0]):
        ok = math.isfinite(gyr[k, 0] + gyr[k, 1] + gyr[k, 2] + dts[k]) and dts[k] > 0.0
        if ok:
            head, count = delay_push(hist_gyr, hist_dt, head, count, gyr[k], dts[k])
        delay_compensate(hist_gyr, hist_dt, head, count, delay if ok else 0.0, mag[k], out[k])


def compensate_mag_delay(gyr, mag, dts, delay_s: float) -> np.ndarray:
    """The magnetometer (N, 3) carried forward by ``delay_s`` through the gyro (N, 3, rad/s;
    bias not removed) with per-sample intervals ``dts`` (N,): the compensation every variant
    applies at its input with ``mag_delay_s``, for filters that have none (the peers).
    Causal; samples with a non-finite gyro or dt add no rotation."""
    gyr = np.ascontiguousarray(gyr, dtype=np.float64)
    mag = np.ascontiguousarray(mag, dtype=np.float64)
    dts = np.ascontiguousarray(dts, dtype=np.float64).reshape(-1)
    if gyr.shape != mag.shape or gyr.ndim != 2 or gyr.shape[1] != 3 or dts.shape[0] != len(gyr):
        raise ValueError(f"gyr and mag must be (N, 3) with dts (N,), got {gyr.shape}, "
                         f"{mag.shape}, {dts.shape}")
    check_mag_delay(delay_s, float(np.median(dts[dts > 0])) if np.any(dts > 0) else None)
    out = np.empty_like(mag)
    compensate_mag_delay_batch(gyr, mag, dts, float(delay_s), out)
    return out


def check_mag_delay(delay_s: float, dt_s: float | None) -> None:
    """A clear error when the gyro history cannot cover ``delay_s`` at intervals of ``dt_s``."""
    if not (0.0 <= delay_s <= MAX_MAG_DELAY_S):
        raise ValueError(f"mag_delay_s must be within [0, {MAX_MAG_DELAY_S}] s, got {delay_s}")
    if delay_s > 0 and dt_s is not None and delay_s / dt_s > DELAY_SAMPLES - 1:
        raise ValueError(
            f"mag_delay_s {delay_s} s spans {delay_s / dt_s:.0f} samples at {1 / dt_s:g} Hz; "
            f"the gyro history holds {DELAY_SAMPLES - 1}")


# ---------------------------------------------------------------------------------------------
# The per-sample driver


@kernel
def _rest_reset(s):
    s.rest_n = 0.0
    s.rest_t = 0.0
    s.rest_mag_n = 0.0
    for i in range(3):
        s.rest_gyr_sum[i] = 0.0
        s.rest_acc_sum[i] = 0.0
        s.rest_mag_sum[i] = 0.0
        s.bias[i] = 0.0


@kernel
def _rest_add(s, gyr, acc, mag, mag_ok, dt):
    s.rest_n += 1.0
    s.rest_t += dt
    for i in range(3):
        s.rest_gyr_sum[i] += gyr[i]
        s.rest_acc_sum[i] += acc[i]
    if mag_ok:
        s.rest_mag_n += 1.0
        for i in range(3):
            s.rest_mag_sum[i] += mag[i]


@kernel
def _at_rest(s, p, gyr, acc):
    """Still at rest: gyro and accel both within a tolerance of their means so far, and the
    gyro below the largest plausible bias (a steady rotation is not a rest)."""
    if gyr[0] * gyr[0] + gyr[1] * gyr[1] + gyr[2] * gyr[2] > p.rest_gyr_max_rad_s ** 2:
        return False
    n = s.rest_n
    dg = 0.0
    da = 0.0
    for i in range(3):
        e = gyr[i] - s.rest_gyr_sum[i] / n
        dg += e * e
        e = acc[i] - s.rest_acc_sum[i] / n
        da += e * e
    return dg <= p.rest_gyr_tol_rad_s ** 2 and da <= p.rest_acc_tol_m_s2 ** 2


@kernel
def _rest_means(s, w):
    """Mean accel and mag of the rest into ``w.acc_mean``, ``w.mag_mean``; True if any mag."""
    n = s.rest_n
    nm = max(s.rest_mag_n, 1.0)
    for i in range(3):
        w.acc_mean[i] = s.rest_acc_sum[i] / n
        w.mag_mean[i] = s.rest_mag_sum[i] / nm
    return s.rest_mag_n > 0.0


@kernel
def _rest_attitude(s, w):
    """The attitude during the rest: the given q0, else TRIAD of the means so far."""
    has_mag = _rest_means(s, w)
    if s.has_q0:
        s.q[:] = s.q0
    else:
        triad(w.acc_mean, w.mag_mean, has_mag, s.q, w.rows)
    return has_mag


@kernel
def _rest_finish(s, p, w, use_bias):
    """End the initial rest: take the gyro bias if the rest was long enough; leave the attitude
    seen at rest in ``w.q_init`` and the means in ``w`` for the variant's init."""
    if use_bias and s.rest_t >= p.rest_min_s:
        for i in range(3):
            s.bias[i] = s.rest_gyr_sum[i] / s.rest_n
    has_mag = _rest_attitude(s, w)
    w.q_init[:] = s.q
    s.phase = PHASE_RUNNING
    return has_mag


def make_driver(core_init, core_update, name: str):
    """The compiled entry points ``(update, run)`` of a variant from its two functions.

    ``update(buf, gyr, acc, mag, use_mag, dt, enu, out) -> flags``: one sample, then
    ``out`` = quaternion (ENU when ``enu``) and Euler angles. ``run(buf, gyr, acc, mag, use_mag,
    dts, out_q, out_flags)``: N samples. ``buf`` is the variant's one-record buffer.
    """

    @kernel
    def start(s, p, w, gyr, acc, mag, mag_ok, dt):
        """Phases 0 and 1: the first valid sample, then the initial rest. Returns -1 when the
        sample should go on to the filter, else the flags to report."""
        nomag = 0 if mag_ok else F_NO_MAG
        if s.phase == PHASE_UNINITIALISED:
            if acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2] == 0.0:
                return F_HELD | F_UNINITIALISED
            _rest_reset(s)
            _rest_add(s, gyr, acc, mag, mag_ok, dt)
            g2 = gyr[0] * gyr[0] + gyr[1] * gyr[1] + gyr[2] * gyr[2]
            if p.gyro_bias_from_rest and g2 <= p.rest_gyr_max_rad_s ** 2:
                s.phase = PHASE_CALIBRATING
                _rest_attitude(s, w)
                return F_CALIBRATING | nomag
            has_mag = _rest_finish(s, p, w, False)
            core_init(s, p, w, w.q_init, w.acc_mean, w.mag_mean, has_mag)
            # the attitude comes from this very sample: no gyro step over the interval before it
            return nomag
        if _at_rest(s, p, gyr, acc) and s.rest_t < p.rest_max_s:
            _rest_add(s, gyr, acc, mag, mag_ok, dt)
            _rest_attitude(s, w)
            return F_CALIBRATING | nomag
        has_mag = _rest_finish(s, p, w, True)
        core_init(s, p, w, w.q_init, w.acc_mean, w.mag_mean, has_mag)
        return -1

    @kernel
    def restart(s, p, w, acc, mag, mag_ok):
        """After a time jump: the attitude from this sample alone (TRIAD), the variant
        re-initialised around it; the gyro bias is kept."""
        triad(acc, mag, mag_ok, w.q_init, w.rows)
        s.q[:] = w.q_init
        s.time_jumps += 1
        core_init(s, p, w, w.q_init, acc, mag, mag_ok)
        return F_TIME_JUMP | (0 if mag_ok else F_NO_MAG)

    @kernel(inline=True)
    def step(s, p, w, use_mag, dt):
        """One sample, from ``w.gyr_in``, ``w.acc_in``, ``w.mag_in`` (copied there by the
        entry points, so that no array view is made per sample)."""
        gyr, acc, mag = w.gyr_in, w.acc_in, w.mag_in
        # one finiteness test for six values: any NaN or ±inf makes the sum non-finite
        t = gyr[0] + gyr[1] + gyr[2] + acc[0] + acc[1] + acc[2]
        if not (math.isfinite(t) and math.isfinite(dt) and dt > 0.0):
            return F_HELD | (F_UNINITIALISED if s.phase == PHASE_UNINITIALISED else 0)
        mag_ok = (
            use_mag
            and math.isfinite(mag[0] + mag[1] + mag[2])
            and mag[0] * mag[0] + mag[1] * mag[1] + mag[2] * mag[2] > 0.0
        )
        gc = w.gyr_c
        for i in range(3):
            gc[i] = gyr[i] - s.bias[i]
        m = w.mag_c
        if p.mag_delay_s > 0.0:
            s.delay_head, s.delay_count = delay_push(s.delay_gyr, s.delay_dt, s.delay_head,
                                                     s.delay_count, gc, dt)
        if mag_ok and p.mag_delay_s > 0.0:
            delay_compensate(s.delay_gyr, s.delay_dt, s.delay_head, s.delay_count,
                             p.mag_delay_s, mag, m)
        else:
            m[0], m[1], m[2] = mag[0], mag[1], mag[2]
        jump = dt > p.max_dt_s
        if s.phase != PHASE_RUNNING:
            # a jump during the rest adds no time to it; the first sample has no interval
            jumped = jump and s.phase == PHASE_CALIBRATING
            f = start(s, p, w, gyr, acc, m, mag_ok, 0.0 if jumped else dt)
            if f >= 0:
                return f | (F_TIME_JUMP if jumped else 0)
            if jumped:  # the rest ended with the jump: bias taken, attitude from this sample
                return restart(s, p, w, acc, m, mag_ok)
            for i in range(3):  # the rest has just set the bias
                gc[i] = gyr[i] - s.bias[i]
        elif jump:
            return restart(s, p, w, acc, m, mag_ok)
        return core_update(s, p, w, gc, acc, m, mag_ok, dt)

    @kernel(entry=name)
    def update(buf, gyr, acc, mag, use_mag, dt, enu, out):
        b = buf[0]
        w = b.w
        for i in range(3):
            w.gyr_in[i] = gyr[i]
            w.acc_in[i] = acc[i]
            w.mag_in[i] = mag[i]
        f = step(b.s, b.p, w, use_mag, dt)
        b.s.flags = f
        output(b.s.q, enu, out)
        return f

    @kernel(entry=name)
    def run(buf, gyr, acc, mag, use_mag, dts, out_q, out_flags):
        b = buf[0]
        s, p, w = b.s, b.p, b.w
        gi, ai, mi = w.gyr_in, w.acc_in, w.mag_in
        q = s.q
        f = s.flags
        for k in range(gyr.shape[0]):
            for i in range(3):
                gi[i] = gyr[k, i]
                ai[i] = acc[k, i]
                mi[i] = mag[k, i]
            f = step(s, p, w, use_mag, dts[k])
            out_flags[k] = f
            out_q[k, 0] = q[0]
            out_q[k, 1] = q[1]
            out_q[k, 2] = q[2]
            out_q[k, 3] = q[3]
        s.flags = f

    return update, run
