"""Compiled building blocks shared by every filter: quaternion/DCM algebra, the scalar Joseph-form
Kalman update, TRIAD initialisation, and the per-sample driver that handles bad input, the initial
rest (gyro-bias) calibration and the ``run`` loop.

Every filter writes only two functions, ``core_init`` and ``core_update``; :func:`make_kernels`
wraps them into ``step`` (one sample) and ``run`` (a batch loop calling that same ``step``), so the
batch result is by construction the result of successive single updates.

State layout (a flat float64 array, allocated once per filter instance):
``state[0:4]`` is the output quaternion (body→NED, scalar first); ``state[4:CORE]`` is owned by the
driver; a filter's own states start at ``CORE``. Nothing here allocates per sample.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Flags returned per sample (a bitmask); documented in base.Flag.
F_HELD = 1
F_NO_MAG = 2
F_ACC_REJECTED = 4
F_CALIBRATING = 8
F_UNINITIALISED = 16
F_MAG_DISTURBED = 32
F_ACC_DISTURBED = 64

# Driver-owned state slots.
PHASE = 4  # 0: no valid sample yet, 1: initial rest calibration, 2: running
HAS_Q0 = 5  # 1 when an explicit initial quaternion was given (stored in Q0..Q0+4)
Q0 = 6
BIAS = 10  # gyro bias (3), subtracted before the filter sees the gyro
N_REST = 13  # samples accumulated during the rest
T_REST = 14  # seconds accumulated during the rest
SUM_GYR = 15
SUM_ACC = 18
SUM_MAG = 21
N_MAG = 24
INIT_Q = 25  # attitude at the end of the rest, handed to core_init
CORE = 32  # CORE-3..CORE: scratch for the bias-corrected gyro

# Common parameter slots (see base.CommonParams; the order is fixed by base.pack_common).
P_BIAS_FROM_REST = 0
P_REST_GYR_TOL = 1
P_REST_ACC_TOL = 2
P_REST_MIN_S = 3
P_REST_MAX_S = 4
P_GRAVITY = 5
P_REST_GYR_MAX = 6
P_CORE = 8

# Only fastmath flags that keep NaN/inf semantics: with "nnan"/"ninf", or even "nsz" together
# with "reassoc", LLVM folds the input checks (isfinite of a sum) away.
JIT = {
    "cache": True,
    "nogil": True,
    "error_model": "numpy",
    "boundscheck": False,
    "fastmath": {"arcp", "contract", "afn"},
}

# ---------------------------------------------------------------------------------------------
# Small vector / quaternion algebra


@njit(**JIT)
def norm3(v):
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


@njit(**JIT)
def normalize_quat(q):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if n > 0.0 and math.isfinite(n):
        q[0] /= n
        q[1] /= n
        q[2] /= n
        q[3] /= n
    else:
        q[0], q[1], q[2], q[3] = 1.0, 0.0, 0.0, 0.0


@njit(**JIT)
def normalize3(v):
    n = norm3(v)
    if n > 0.0:
        v[0] /= n
        v[1] /= n
        v[2] /= n
    return n


@njit(**JIT)
def quat_integrate(q, wx, wy, wz, dt):
    """``q ← q ⊗ exp(½·ω·dt)``: exact for a constant body rate over the step."""
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    half = 0.5 * n * dt
    if n > 1e-12:
        s = math.sin(half) / n
        c = math.cos(half)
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


@njit(**JIT)
def rotate_row_by_rate(c, wx, wy, wz, dt):
    """Propagate one row ``c`` of ``C_b^n`` through ``ċ = c × ω`` exactly (a rotation by −ω·dt).

    Rodrigues: ``c ← c·cosθ + (k × c)·sinθ + k(k·c)(1 − cosθ)`` with ``k = −ω/|ω|``, θ = |ω|dt.
    """
    n = math.sqrt(wx * wx + wy * wy + wz * wz)
    if n < 1e-12:
        return
    th = n * dt
    kx, ky, kz = -wx / n, -wy / n, -wz / n
    ct, st = math.cos(th), math.sin(th)
    kc = kx * c[0] + ky * c[1] + kz * c[2]
    x = c[0] * ct + (ky * c[2] - kz * c[1]) * st + kx * kc * (1.0 - ct)
    y = c[1] * ct + (kz * c[0] - kx * c[2]) * st + ky * kc * (1.0 - ct)
    z = c[2] * ct + (kx * c[1] - ky * c[0]) * st + kz * kc * (1.0 - ct)
    c[0], c[1], c[2] = x, y, z


@njit(**JIT)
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


@njit(**JIT)
def rows_from_quat(q, c1, c2, c3):
    w, x, y, z = q[0], q[1], q[2], q[3]
    c1[0], c1[1], c1[2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    c2[0], c2[1], c2[2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    c3[0], c3[1], c3[2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)


@njit(**JIT)
def cross_into(a, b, out):
    x = a[1] * b[2] - a[2] * b[1]
    y = a[2] * b[0] - a[0] * b[2]
    z = a[0] * b[1] - a[1] * b[0]
    out[0], out[1], out[2] = x, y, z


@njit(**JIT)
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


@njit(**JIT)
def triad(acc, mag, use_mag, q):
    """Attitude from one accelerometer (+ magnetometer) sample; yaw 0 without a magnetometer."""
    c1 = np.empty(3)
    c2 = np.empty(3)
    c3 = np.empty(3)
    c3[0], c3[1], c3[2] = -acc[0], -acc[1], -acc[2]
    if normalize3(c3) == 0.0:
        q[0], q[1], q[2], q[3] = 1.0, 0.0, 0.0, 0.0
        return
    h = 0.0
    if use_mag:
        h = north_row(mag, c3, c1)
    if h < 1e-9:
        # no heading: put body x (or y, near pitch ±90°) in the north-down plane, i.e. yaw 0
        ex = np.zeros(3)
        ex[0] = 1.0
        if abs(c3[0]) > 0.95:
            ex[0], ex[1] = 0.0, 1.0
        north_row(ex, c3, c1)
    cross_into(c3, c1, c2)
    quat_from_rows(c1, c2, c3, q)


@njit(**JIT)
def output(state, enu, out):
    """``out[0:4]`` = the estimate (converted to ENU when ``enu``), ``out[4:7]`` = its Z-Y-X
    Euler angles — what ``update()`` returns, in one compiled call."""
    w, x, y, z = state[0], state[1], state[2], state[3]
    if enu:
        # Q_ENU_FROM_NED ⊗ q with Q_ENU_FROM_NED = [0, s, s, 0], s = √½
        s = math.sqrt(0.5)
        w, x, y, z = s * (-x - y), s * (w + z), s * (w - z), s * (y - x)
    out[0], out[1], out[2], out[3] = w, x, y, z
    out[4] = math.atan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    out[5] = -math.asin(min(1.0, max(-1.0, 2 * (x * z - w * y))))
    out[6] = math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


# ---------------------------------------------------------------------------------------------
# Kalman filter building blocks


@njit(inline="always", **JIT)
def _joseph_rank1(x, P, u, s, innov, n):
    """The shared tail of the scalar updates, given ``u = P h`` and ``s = hᵀ P h + r``.

    Joseph form for a scalar measurement, O(n²) and allocation-free:
    ``P ← (I − k hᵀ) P (I − k hᵀ)ᵀ + r k kᵀ = P − k uᵀ − u kᵀ + s k kᵀ`` with ``k = u / s``.
    Written out this way, rounding in k enters P only to second order. Only the upper triangle
    is computed and mirrored, each entry from terms that commute under the swap of its indices,
    so P stays symmetric to the last bit.
    """
    if not (s > 0.0) or not math.isfinite(s):
        return False
    inv_s = 1.0 / s
    for i in range(n):
        x[i] += u[i] * inv_s * innov
    for a in range(n):
        ka = u[a] * inv_s
        for b in range(a, n):
            kb = u[b] * inv_s
            v = P[a, b] - (ka * u[b] + u[a] * kb) + s * (ka * kb)
            P[a, b] = v
            P[b, a] = v
    return True


@njit(inline="always", **JIT)
def _joseph_block(x, P, h, c0, m, innov, r, u, n):
    """Scalar update with ``h`` zero outside ``c0 .. c0+m`` (``h`` holds those m entries)."""
    for i in range(n):
        acc = 0.0
        for j in range(m):
            acc += P[i, c0 + j] * h[j]
        u[i] = acc
    s = r
    for j in range(m):
        s += h[j] * u[c0 + j]
    return _joseph_rank1(x, P, u, s, innov, n)


@njit(inline="always", **JIT)
def _joseph_sparse(x, P, i, j, innov, r, u, n):
    """Scalar update with ``h = e_i`` (one state measured directly) or ``h = e_i + e_j``."""
    for k in range(n):
        u[k] = P[k, i] + P[k, j] if j >= 0 else P[k, i]
    s = u[i] + (u[j] if j >= 0 else 0.0) + r
    return _joseph_rank1(x, P, u, s, innov, n)


@njit(**JIT)
def joseph_scalar_update(x, P, h, innov, r, u):
    """Fuse one scalar measurement ``z = h·x + v``, ``v ~ N(0, r)``, innovation ``z − h·x``, in
    Joseph form (see :func:`_joseph_rank1`). ``u`` is scratch of length n. Returns False (and
    changes nothing) if the innovation variance is not positive."""
    return _joseph_block(x, P, h, 0, x.shape[0], innov, r, u, x.shape[0])


@njit(**JIT)
def joseph_sparse_update(x, P, i, j, innov, r, u):
    """:func:`joseph_scalar_update` for ``h = e_i`` or ``h = e_i + e_j`` (``j ≥ 0``), without the
    O(n²) product ``P h``."""
    return _joseph_sparse(x, P, i, j, innov, r, u, x.shape[0])


_SIZED = {}


def sized_updates(n):
    """``(sparse, block)``: the updates above for a state size fixed at compile time, so the
    compiler unrolls the O(n²) loops. Same maths, same results."""
    if n not in _SIZED:

        @njit(**JIT)
        def sparse(x, P, i, j, innov, r, u):
            return _joseph_sparse(x, P, i, j, innov, r, u, n)

        @njit(**JIT)
        def block(x, P, h, c0, m, innov, r, u):
            return _joseph_block(x, P, h, c0, m, innov, r, u, n)

        _SIZED[n] = (sparse, block)
    return _SIZED[n]


# ---------------------------------------------------------------------------------------------
# The per-sample driver


def make_kernels(core_init, core_update):
    """Wrap a filter's two compiled functions into ``(step, run)``.

    ``core_init(state, prm, q, mag_mean, has_mag)`` sets the filter's states from an initial
    quaternion (and the magnetometer seen at rest). ``core_update(state, prm, gyr, acc, mag,
    use_mag, dt) -> flags`` advances one sample with bias-corrected gyro and must leave the output
    quaternion in ``state[0:4]``.
    """

    @njit(**JIT)
    def start(state, prm, gyr, acc, mag, mag_ok, dt):
        """Phases 0 and 1: the first valid sample, then the initial rest. Returns -1 when the
        sample should go on to the filter, else the flags to report."""
        if state[PHASE] == 0.0:
            if acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2] == 0.0:
                return F_HELD | F_UNINITIALISED
            _rest_reset(state)
            _rest_add(state, gyr, acc, mag, mag_ok, dt)
            g2 = gyr[0] * gyr[0] + gyr[1] * gyr[1] + gyr[2] * gyr[2]
            if prm[P_BIAS_FROM_REST] != 0.0 and g2 <= prm[P_REST_GYR_MAX] ** 2:
                state[PHASE] = 1.0
                _rest_attitude(state)
                return F_CALIBRATING | (0 if mag_ok else F_NO_MAG)
            _rest_finish(state, prm, False)
            core_init(state, prm, state[INIT_Q : INIT_Q + 4], state[SUM_MAG : SUM_MAG + 3],
                      state[N_MAG] > 0.0)
            # the attitude comes from this very sample: no gyro step over the interval before it
            return 0 if mag_ok else F_NO_MAG
        elif _at_rest(state, prm, gyr, acc) and state[T_REST] < prm[P_REST_MAX_S]:
            _rest_add(state, gyr, acc, mag, mag_ok, dt)
            _rest_attitude(state)
            return F_CALIBRATING | (0 if mag_ok else F_NO_MAG)
        else:
            _rest_finish(state, prm, True)
        core_init(state, prm, state[INIT_Q : INIT_Q + 4], state[SUM_MAG : SUM_MAG + 3],
                  state[N_MAG] > 0.0)
        return -1

    @njit(inline="always", **JIT)
    def step(state, prm, gyr, acc, mag, use_mag, dt):
        # one finiteness test for six values: any NaN or ±inf makes the sum non-finite
        s = gyr[0] + gyr[1] + gyr[2] + acc[0] + acc[1] + acc[2]
        if not (math.isfinite(s) and math.isfinite(dt) and dt > 0.0):
            return F_HELD | (F_UNINITIALISED if state[PHASE] == 0.0 else 0)
        mag_ok = (
            use_mag
            and math.isfinite(mag[0] + mag[1] + mag[2])
            and mag[0] * mag[0] + mag[1] * mag[1] + mag[2] * mag[2] > 0.0
        )
        if state[PHASE] != 2.0:
            f = start(state, prm, gyr, acc, mag, mag_ok, dt)
            if f >= 0:
                return f
        gc = state[CORE - 3 : CORE]  # the bias-corrected gyro
        gc[0] = gyr[0] - state[BIAS]
        gc[1] = gyr[1] - state[BIAS + 1]
        gc[2] = gyr[2] - state[BIAS + 2]
        return core_update(state, prm, gc, acc, mag, mag_ok, dt)

    @njit(**JIT)
    def run(state, prm, gyr, acc, mag, use_mag, dts, out_q, out_flags):
        for k in range(gyr.shape[0]):
            out_flags[k] = step(state, prm, gyr[k], acc[k], mag[k], use_mag, dts[k])
            out_q[k, 0] = state[0]
            out_q[k, 1] = state[1]
            out_q[k, 2] = state[2]
            out_q[k, 3] = state[3]

    return step, run


@njit(**JIT)
def _rest_reset(state):
    for i in range(N_REST, N_MAG + 1):
        state[i] = 0.0
    state[BIAS] = state[BIAS + 1] = state[BIAS + 2] = 0.0


@njit(**JIT)
def _rest_add(state, gyr, acc, mag, mag_ok, dt):
    state[N_REST] += 1.0
    state[T_REST] += dt
    for i in range(3):
        state[SUM_GYR + i] += gyr[i]
        state[SUM_ACC + i] += acc[i]
    if mag_ok:
        state[N_MAG] += 1.0
        for i in range(3):
            state[SUM_MAG + i] += mag[i]


@njit(**JIT)
def _at_rest(state, prm, gyr, acc):
    """Still at rest: gyro and accel both within a tolerance of their means so far, and the
    gyro below the largest plausible bias (a steady rotation is not a rest)."""
    if gyr[0] * gyr[0] + gyr[1] * gyr[1] + gyr[2] * gyr[2] > prm[P_REST_GYR_MAX] ** 2:
        return False
    n = state[N_REST]
    dg = 0.0
    da = 0.0
    for i in range(3):
        e = gyr[i] - state[SUM_GYR + i] / n
        dg += e * e
        e = acc[i] - state[SUM_ACC + i] / n
        da += e * e
    return dg <= prm[P_REST_GYR_TOL] ** 2 and da <= prm[P_REST_ACC_TOL] ** 2


@njit(**JIT)
def _rest_means(state, mean_acc, mean_mag):
    n = state[N_REST]
    nm = max(state[N_MAG], 1.0)
    for i in range(3):
        mean_acc[i] = state[SUM_ACC + i] / n
        mean_mag[i] = state[SUM_MAG + i] / nm
    return state[N_MAG] > 0.0


@njit(**JIT)
def _rest_attitude(state):
    q = state[0:4]
    if state[HAS_Q0] != 0.0:
        q[:] = state[Q0 : Q0 + 4]
        return
    mean_acc = np.empty(3)
    mean_mag = np.empty(3)
    has_mag = _rest_means(state, mean_acc, mean_mag)
    triad(mean_acc, mean_mag, has_mag, q)


@njit(**JIT)
def _rest_finish(state, prm, use_bias):
    """End the initial rest: take the gyro bias if the rest was long enough, and leave the
    attitude seen at rest in ``state[INIT_Q:]`` and the mean field in ``SUM_MAG`` for the
    filter's ``core_init``."""
    n = state[N_REST]
    if use_bias and state[T_REST] >= prm[P_REST_MIN_S]:
        for i in range(3):
            state[BIAS + i] = state[SUM_GYR + i] / n
    _rest_attitude(state)
    state[INIT_Q : INIT_Q + 4] = state[0:4]
    nm = max(state[N_MAG], 1.0)
    for i in range(3):
        state[SUM_MAG + i] /= nm
    state[PHASE] = 2.0
