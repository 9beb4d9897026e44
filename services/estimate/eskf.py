"""``eskf`` — an error-state (multiplicative) Kalman filter; the thesis's named next step.

Nominal state: the attitude ``q̂`` (body→NED), propagated by the bias-corrected gyro
``ω̂ = ω_m − b̂``, and the gyro bias ``b̂`` (body axes). Error state (6): ``δx = [δθ, δb]``
with the attitude error in the earth frame, ``q = Exp(δθ) ⊗ q̂``. The measurements of one
sample are fused in turn into one error estimate, which is then injected into the nominal state
and reset to zero, with the reset Jacobian ``G = I + ½[δθ×]`` on P.

- Prediction: ``δθ̇ = −R̂·(δb + n_g)``, a random walk for δb: ``Φ = [[I, −R̂dt], [0, I]]`` and
  the exact discrete noise; the gyro noise density grows with the rotation rate,
  ``σ_g² + k²·|ω|²`` (scale-factor and misalignment errors).
- Tilt: the accelerometer is taken to the estimated earth frame and low-passed there, so
  zero-mean external accelerations cancel (VQF's idea, here a KF measurement); the low-passed
  direction measures ``δθx, δθy`` with unit rows of H.
- Heading: the magnetometer in the estimated earth frame gives ``−ψ = δθz − tan(dip)·δθx``;
  the update is a Schmidt ("considered") update with zero gain on ``δθx, δθy`` and on the gyro
  bias (by default), so the magnetometer cannot move roll and pitch, now or later.
- Magnetic disturbance: the field's norm and dip against a slowly learned reference, with
  hysteresis, a longest rejection, and acceptance of a new field that stays consistent.
- Rest: detected from low-passed gyro/accel deviations; at rest the gyro measures its bias.
- Magnetometer delay: each sample is rotated forward by the gyro rotation over the delay,
  estimated online from how the earth-frame field moves with the rotation (or fixed).

Parameters are physical (noise densities per √s, times in seconds), so one set serves any rate.
The math is in small compiled functions — :func:`predict`, :func:`update_tilt`,
:func:`update_heading`, :func:`mag_disturbance`, :func:`rest_update`, :func:`estimate_delay`,
:func:`inject` — over the state slots of ``_FIELDS`` and the parameter slots of ``_PARAMS``.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from . import kernels as K
from .base import AttitudeFilter, CommonParams

# Error state: δθ (earth frame) 0..2, δb (body) 3..5.
N = 6

# ---------------------------------------------------------------------------------------------
# State layout: the filter's own slots after kernels.CORE (name, size), documented once.
_FIELDS = (
    ("P", N * N),  # error covariance, row-major
    ("bias", 3),  # b̂: gyro bias on top of the driver's rest-calibration bias (rad/s)
    ("acc_lp1", 3),  # earth-frame specific force, first low-pass stage (m/s²)
    ("acc_lp2", 3),  # second stage: the tilt measurement
    ("coef_dt", 1),  # the dt the coefficients below were computed for
    ("alpha_acc", 1),  # 1 − e^{−dt/(τ_acc/2)} of each accelerometer stage
    ("alpha_mag", 1),  # of the current-field low-pass
    ("alpha_ref", 1),  # of the reference adaptation
    ("alpha_rest", 1),  # of the rest-detection low-passes
    ("alpha_dl", 2),  # of the delay estimator's high-pass and forgetting
    ("dx", N),  # the error estimate of the current correction
    ("mag_ref", 3),  # accepted field: norm, dip (rad), valid (0/1)
    ("mag_cur", 3),  # low-passed current field: norm, dip, initialised (0/1)
    ("mag_cand", 3),  # candidate new field: norm, dip, consistent time (s)
    ("mag_times", 3),  # undisturbed time (s), rejection time (s), disturbed (0/1)
    ("rest_gyr", 3),  # low-passed gyro for rest detection (rad/s)
    ("rest_acc", 3),  # low-passed accelerometer for rest detection (m/s²)
    ("rest_t", 1),  # time the rest criteria have held (s)
    ("delay", 1),  # d̂: the magnetometer delay in use (s)
    ("dl_m", 3),  # delay estimator: low-pass of the earth-frame unit field (uncompensated)
    ("dl_g", 3),  # low-pass of g = m_E × ω_E
    ("dl_sums", 2),  # forgetting sums Σ(−e·ĝ), Σ|ĝ|²
    ("rot", 9),  # scratch: R̂ (body→NED), row-major
    ("bmat", 9),  # scratch: P_θb − A·P_bb, A = R̂dt
    ("tmat", 9),  # scratch: A·P_bθ
)


def _offsets(fields, start):
    out, o = {}, start
    for name, size in fields:
        out[name] = o
        o += size
    return out, o


_O, STATE_SIZE = _offsets(_FIELDS, K.CORE)
_P, _BIAS = _O["P"], _O["bias"]
_LP1, _LP2, _CDT = _O["acc_lp1"], _O["acc_lp2"], _O["coef_dt"]
_A_ACC, _A_MAG, _A_REF, _A_REST, _A_DL = (_O["alpha_acc"], _O["alpha_mag"], _O["alpha_ref"],
                                          _O["alpha_rest"], _O["alpha_dl"])
_DX = _O["dx"]
_MREF, _MCUR, _MCAND, _MT = _O["mag_ref"], _O["mag_cur"], _O["mag_cand"], _O["mag_times"]
_RGYR, _RACC, _REST_T = _O["rest_gyr"], _O["rest_acc"], _O["rest_t"]
_DL, _DL_M, _DL_G, _DL_S = _O["delay"], _O["dl_m"], _O["dl_g"], _O["dl_sums"]
_ROT, _BM, _TM = _O["rot"], _O["bmat"], _O["tmat"]


class EskfParams(CommonParams):
    """Noise densities are per √s (per-sample variances follow from dt), times in seconds."""

    gyro_noise_rad_rts: float = Field(
        1.8e-4, gt=0, description="Gyro white-noise density (rad/√s = rad/s/√Hz), including "
        "unmodelled gyro error.")
    gyro_rate_noise_rts: float = Field(
        0.003, ge=0, description="Gyro error growing with the rotation rate (scale factor, "
        "misalignment): adds k²·|ω|² to the noise density² (k in √s).")
    gyro_bias_walk: float = Field(1e-4, ge=0, description="Gyro bias random walk, rad/s/√s.")
    gyro_bias_std_rad_s: float = Field(
        0.01, gt=0, description="Initial std of the gyro bias without a rest calibration "
        "(rad/s); after one it is the gyro noise averaged over the rest.")
    gyro_bias_rest_std_rad_s: float = Field(
        0.002, gt=0, description="The smallest initial bias std after a rest calibration "
        "(rad/s).")
    gyro_bias_clip_rad_s: float = Field(
        0.035, gt=0, description="The bias estimate is clipped to ± this (rad/s).")
    acc_tau_s: float = Field(
        1.3, ge=0, description="Time constant of the accelerometer low-pass in the earth frame "
        "(s); 0 uses each sample directly.")
    tilt_noise_rad_rts: float = Field(
        0.023, gt=0, description="Noise density of the tilt measured by the low-passed "
        "accelerometer (rad·√s): sensor noise and what is left of external acceleration.")
    heading_noise_rad_rts: float = Field(
        0.17, gt=0, description="Noise density of the heading measured by the magnetometer "
        "(rad·√s).")
    mag_updates_gyro: bool = Field(
        False, description="Let the heading update correct the gyro bias (which then carries "
        "magnetometer errors into roll and pitch).")
    mag_delay_s: float = Field(
        0.0, ge=-0.5, le=0.5, description="The magnetometer lags the gyro by this (s): each "
        "sample is rotated forward by the gyro rotation over it (the start value when "
        "estimated online).")
    mag_delay_adapt_s: float = Field(
        30.0, ge=0, description="Estimate the magnetometer delay online, forgetting over this "
        "time (s); 0 keeps mag_delay_s fixed.")
    mag_delay_hp_s: float = Field(
        1.0, gt=0, description="High-pass time constant of the online delay estimate (s).")
    mag_delay_prior_rate_rad_s: float = Field(
        0.3, gt=0, description="Weight of mag_delay_s as a prior of the online estimate: the "
        "rotation rate whose evidence it equals (rad/s).")
    mag_delay_max_s: float = Field(
        0.1, gt=0, description="The online estimate is clipped to ± this (s).")
    init_tilt_std: float = Field(0.02, gt=0, description="Initial tilt std (rad).")
    init_heading_std: float = Field(0.1, gt=0, description="Initial heading std (rad).")
    mag_current_tau_s: float = Field(
        0.05, ge=0, description="Low-pass of the field's norm and dip before disturbance "
        "detection (s).")
    mag_ref_tau_s: float = Field(
        20.0, gt=0, description="Adaptation time of the reference norm and dip (s).")
    mag_norm_tol: float = Field(
        0.3, gt=0, description="Disturbed when |‖m‖/‖m_ref‖ − 1| exceeds this.")
    mag_dip_tol_deg: float = Field(
        6.2, gt=0, description="Disturbed when the dip differs from the reference by this (°).")
    mag_min_undisturbed_s: float = Field(
        0.5, ge=0, description="The field must look undisturbed this long before it is used "
        "again (s).")
    mag_max_reject_s: float = Field(
        60.0, ge=0, description="Longest rejection (s); after it a disturbed field is used "
        "with its noise inflated by mag_reject_factor.")
    mag_reject_factor: float = Field(
        2.0, ge=1, description="Noise std factor for a disturbed field after the longest "
        "rejection.")
    mag_new_field_s: float = Field(
        20.0, gt=0, description="A new field (norm, dip) that stays consistent this long while "
        "rotating is accepted as the reference (s).")
    mag_new_min_rate_rad_s: float = Field(
        0.35, ge=0, description="Rotation rate needed to count towards acceptance (rad/s).")
    rest_detect_tau_s: float = Field(0.5, gt=0, description="Low-pass for rest detection (s).")
    rest_detect_gyr_rad_s: float = Field(
        0.035, gt=0, description="At rest while |gyro − low-pass| stays below this (rad/s)…")
    rest_detect_acc_m_s2: float = Field(
        0.5, gt=0, description="…and |acc − low-pass| below this (m/s²)…")
    rest_detect_min_s: float = Field(1.5, ge=0, description="…for at least this long (s).")
    rest_bias_noise_factor: float = Field(
        3.0, gt=0, description="At rest the gyro measures its bias with gyro_noise × this.")

    def core_values(self):
        return [f(self) for _, f in _PARAMS]


#: Parameter slots after kernels.P_CORE: (slot, value from EskfParams), in kernel order.
_PARAMS = (
    ("q_gyr", lambda p: p.gyro_noise_rad_rts**2),  # rad²/s
    ("q_rate", lambda p: p.gyro_rate_noise_rts**2),  # s
    ("q_bias", lambda p: p.gyro_bias_walk**2),
    ("var_bias0", lambda p: p.gyro_bias_std_rad_s**2),
    ("bias_clip", lambda p: p.gyro_bias_clip_rad_s),
    ("var_bias_rest", lambda p: p.gyro_bias_rest_std_rad_s**2),
    ("tau_acc", lambda p: p.acc_tau_s),
    ("r_tilt", lambda p: p.tilt_noise_rad_rts**2),  # rad²·s
    ("r_head", lambda p: p.heading_noise_rad_rts**2),
    ("mag_gyro", lambda p: float(p.mag_updates_gyro)),
    ("delay0", lambda p: p.mag_delay_s),
    ("delay_tau", lambda p: p.mag_delay_adapt_s),
    ("delay_hp", lambda p: p.mag_delay_hp_s),
    ("delay_w", lambda p: p.mag_delay_prior_rate_rad_s**2),
    ("delay_max", lambda p: p.mag_delay_max_s),
    ("var_tilt0", lambda p: p.init_tilt_std**2),
    ("var_head0", lambda p: p.init_heading_std**2),
    ("tau_mag_cur", lambda p: p.mag_current_tau_s),
    ("tau_mag_ref", lambda p: p.mag_ref_tau_s),
    ("norm_tol", lambda p: p.mag_norm_tol),
    ("dip_tol", lambda p: math.radians(p.mag_dip_tol_deg)),
    ("min_undist", lambda p: p.mag_min_undisturbed_s),
    ("max_reject", lambda p: p.mag_max_reject_s),
    ("reject_f2", lambda p: p.mag_reject_factor**2),
    ("new_time", lambda p: p.mag_new_field_s),
    ("new_rate", lambda p: p.mag_new_min_rate_rad_s),
    ("rest_tau", lambda p: p.rest_detect_tau_s),
    ("rest_g2", lambda p: p.rest_detect_gyr_rad_s**2),
    ("rest_a2", lambda p: p.rest_detect_acc_m_s2**2),
    ("rest_min_t", lambda p: p.rest_detect_min_s),
    ("rest_bf2", lambda p: p.rest_bias_noise_factor**2),
)
_PS = {name: K.P_CORE + i for i, (name, _) in enumerate(_PARAMS)}
_Q_GYR, _Q_RATE, _Q_BIAS, _VAR_B0, _B_CLIP = (_PS[n] for n in (
    "q_gyr", "q_rate", "q_bias", "var_bias0", "bias_clip"))
_TAU_ACC, _R_TILT, _R_HEAD = _PS["tau_acc"], _PS["r_tilt"], _PS["r_head"]
_VAR_B_REST = _PS["var_bias_rest"]
_MAG_GYRO = _PS["mag_gyro"]
_DELAY0, _DL_TAU, _DL_HP, _DL_W, _DL_MAX = (_PS[n] for n in (
    "delay0", "delay_tau", "delay_hp", "delay_w", "delay_max"))
_VAR_T0, _VAR_H0, _TAU_MCUR, _TAU_MREF = (_PS[n] for n in (
    "var_tilt0", "var_head0", "tau_mag_cur", "tau_mag_ref"))
_NORM_TOL, _DIP_TOL, _MIN_UNDIST, _MAX_REJ, _REJ_F2, _NEW_T, _NEW_RATE = (_PS[n] for n in (
    "norm_tol", "dip_tol", "min_undist", "max_reject", "reject_f2", "new_time", "new_rate"))
_REST_TAU, _REST_G2, _REST_A2, _REST_MIN_T, _REST_BF2 = (_PS[n] for n in (
    "rest_tau", "rest_g2", "rest_a2", "rest_min_t", "rest_bf2"))

njit, JIT = K.njit, K.JIT

# ---------------------------------------------------------------------------------------------
# small helpers
#
# The kernels index the state array directly (``st[_P + N * a + b]`` is P[a, b]) and keep what
# they read in locals: slicing views out of the state and writing through them is about twice
# as slow, as the compiler must assume every write may change every view.


@njit(**JIT)
def _alpha(dt, tau):
    return 1.0 if tau <= 0.0 else 1.0 - math.exp(-dt / tau)


@njit(inline="always", **JIT)
def rotation(st):
    """R̂ (body→earth, row-major) of the attitude ``st[0:4]`` into the rot slots."""
    w, x, y, z = st[0], st[1], st[2], st[3]
    o = _ROT
    st[o], st[o + 1], st[o + 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    st[o + 3], st[o + 4], st[o + 5] = (2 * (x * y + w * z), 1 - 2 * (x * x + z * z),
                                       2 * (y * z - w * x))
    st[o + 6], st[o + 7], st[o + 8] = (2 * (x * z - w * y), 2 * (y * z + w * x),
                                       1 - 2 * (x * x + y * y))


@njit(inline="always", **JIT)
def _rot(st, v0, v1, v2):
    """R̂·v with R̂ from the rot slots."""
    o = _ROT
    return (st[o] * v0 + st[o + 1] * v1 + st[o + 2] * v2,
            st[o + 3] * v0 + st[o + 4] * v1 + st[o + 5] * v2,
            st[o + 6] * v0 + st[o + 7] * v1 + st[o + 8] * v2)


@njit(inline="always", **JIT)
def coefficients(st, prm, dt):
    """Low-pass and decay coefficients for this dt (recomputed only when dt changes)."""
    if st[_CDT] == dt:
        return
    st[_CDT] = dt
    # two equal first-order stages of τ/2: DC group delay τ, as a 2nd-order Butterworth's
    st[_A_ACC] = _alpha(dt, 0.5 * prm[_TAU_ACC])
    st[_A_MAG] = _alpha(dt, prm[_TAU_MCUR])
    st[_A_REF] = _alpha(dt, prm[_TAU_MREF])
    st[_A_REST] = _alpha(dt, prm[_REST_TAU])
    st[_A_DL] = _alpha(dt, prm[_DL_HP])
    st[_A_DL + 1] = _alpha(dt, prm[_DL_TAU])


@njit(inline="always", **JIT)
def _atan(y, x):
    """atan2(y, x); a series when |y| ≪ x (the usual heading residual), error < 1e-9 rad."""
    if x > 0.0 and abs(y) < 0.05 * x:
        r = y / x
        r2 = r * r
        return r * (1.0 - r2 * (1.0 / 3.0 - r2 * (0.2 - r2 / 7.0)))
    return math.atan2(y, x)


@njit(inline="always", **JIT)
def integrate(st, wx, wy, wz, dt):
    """``q ← q ⊗ Exp(ω·dt)`` on ``st[0:4]``, exact for a constant rate over the step; a series
    for the usual small steps (|ω|·dt < 0.1 rad: error below 1e-12)."""
    w2 = wx * wx + wy * wy + wz * wz
    a2 = w2 * dt * dt  # θ², θ = |ω|·dt
    if a2 < 0.01:
        c = 1.0 - a2 * (1.0 / 8.0 - a2 / 384.0)  # cos(θ/2)
        s = 0.5 * dt * (1.0 - a2 * (1.0 / 24.0 - a2 / 1920.0))  # sin(θ/2)/|ω|
    else:
        n = math.sqrt(w2)
        c = math.cos(0.5 * n * dt)
        s = math.sin(0.5 * n * dt) / n
    dw, dx, dy, dz = c, wx * s, wy * s, wz * s
    w, x, y, z = st[0], st[1], st[2], st[3]
    w, x, y, z = (w * dw - x * dx - y * dy - z * dz, w * dx + x * dw + y * dz - z * dy,
                  w * dy - x * dz + y * dw + z * dx, w * dz + x * dy - y * dx + z * dw)
    inv = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    st[0], st[1], st[2], st[3] = w * inv, x * inv, y * inv, z * inv


@njit(inline="always", **JIT)
def _column(st, i):
    """Column i of P as a tuple (N = 6)."""
    o = _P + i
    return (st[o], st[o + N], st[o + 2 * N], st[o + 3 * N], st[o + 4 * N], st[o + 5 * N])


# ---------------------------------------------------------------------------------------------
# prediction


@njit(inline="always", **JIT)
def predict(st, prm, gyr, dt):
    """Nominal attitude by the bias-corrected gyro; ``P ← Φ P Φᵀ + Q`` written blockwise (Φ
    never formed): ``Φ_θb = −A``, ``A = R̂dt`` (R̂ after the step, left in the rot slots)."""
    wx, wy, wz = gyr[0] - st[_BIAS], gyr[1] - st[_BIAS + 1], gyr[2] - st[_BIAS + 2]
    integrate(st, wx, wy, wz, dt)
    rotation(st)
    P = _P
    # Bm = P_θb − A·P_bb (the new P_θb), T = A·P_bθ (3×3 each, row-major in the scratch slots)
    for i in range(3):
        a0, a1, a2 = st[_ROT + 3 * i] * dt, st[_ROT + 3 * i + 1] * dt, st[_ROT + 3 * i + 2] * dt
        for j in range(3):
            st[_BM + 3 * i + j] = st[P + N * i + 3 + j] - (
                a0 * st[P + N * 3 + 3 + j] + a1 * st[P + N * 4 + 3 + j]
                + a2 * st[P + N * 5 + 3 + j])
            st[_TM + 3 * i + j] = (a0 * st[P + N * 3 + j] + a1 * st[P + N * 4 + j]
                                   + a2 * st[P + N * 5 + j])
    # P_θθ − A P_bθ − P_θb Aᵀ + A P_bb Aᵀ = P_θθ − T − Bm·Aᵀ (symmetric: one triangle)
    for i in range(3):
        for j in range(i, 3):
            bi, rj = _BM + 3 * i, _ROT + 3 * j
            ba = dt * (st[bi] * st[rj] + st[bi + 1] * st[rj + 1] + st[bi + 2] * st[rj + 2])
            v = st[P + N * i + j] - st[_TM + 3 * i + j] - ba
            st[P + N * i + j] = v
            st[P + N * j + i] = v
    # noise: white gyro noise growing with the rate, and the bias random walk with the exact
    # cross terms of its integral
    qb = prm[_Q_BIAS]
    qtt = (prm[_Q_GYR] + prm[_Q_RATE] * (wx * wx + wy * wy + wz * wz)) * dt
    qtt += qb * dt * dt * dt / 3.0
    qtb = 0.5 * qb * dt * dt
    for i in range(3):
        st[P + N * i + i] += qtt
        for j in range(3):
            v = st[_BM + 3 * i + j] - qtb * st[_ROT + 3 * i + j]
            st[P + N * i + 3 + j] = v
            st[P + N * (3 + j) + i] = v
        st[P + N * (3 + i) + 3 + i] += qb * dt


# ---------------------------------------------------------------------------------------------
# corrections: each fuses into the error estimate dx; inject() applies it once per sample


@njit(inline="always", **JIT)
def fuse_unit(st, i, innov, r):
    """Scalar update with ``h = e_i``, optimal gain: ``P ← P − u uᵀ/s`` (u = P h), computed on
    one triangle and mirrored; ``innov`` is the measured error, dx the estimate so far."""
    s = st[_P + N * i + i] + r
    if not (s > 0.0):
        return
    u = _column(st, i)
    inv = 1.0 / s
    e = innov - st[_DX + i]
    for a in range(N):
        ka = u[a] * inv
        st[_DX + a] += ka * e
        for b in range(a, N):
            v = st[_P + N * a + b] - ka * u[b]
            st[_P + N * a + b] = v
            st[_P + N * b + a] = v


@njit(inline="always", **JIT)
def inject(st, prm):
    """Move the error estimate into the nominal state and reset it to zero: ``q ← Exp(δθ) ⊗ q``,
    ``b̂ += δb`` (clipped); the earth-frame low-pass states turn with the frame;
    ``P ← G P Gᵀ`` with ``G = I + ½[δθ×]`` on the δθ block."""
    tx, ty, tz = st[_DX], st[_DX + 1], st[_DX + 2]
    w, x, y, z = st[0], st[1], st[2], st[3]
    hx, hy, hz = 0.5 * tx, 0.5 * ty, 0.5 * tz
    w, x, y, z = (w - hx * x - hy * y - hz * z, x + hx * w + hy * z - hz * y,
                  y - hx * z + hy * w + hz * x, z + hx * y - hy * x + hz * w)
    inv = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    st[0], st[1], st[2], st[3] = w * inv, x * inv, y * inv, z * inv
    clip = prm[_B_CLIP]
    for i in range(3):
        v = st[_BIAS + i] + st[_DX + 3 + i]
        st[_BIAS + i] = min(clip, max(-clip, v))
    for o in (_LP1, _LP2):
        v0, v1, v2 = st[o], st[o + 1], st[o + 2]
        st[o] = v0 + ty * v2 - tz * v1
        st[o + 1] = v1 + tz * v0 - tx * v2
        st[o + 2] = v2 + tx * v1 - ty * v0
    for j in range(N):
        p0, p1, p2 = st[_P + j], st[_P + N + j], st[_P + 2 * N + j]
        st[_P + j] = p0 + hy * p2 - hz * p1
        st[_P + N + j] = p1 + hz * p0 - hx * p2
        st[_P + 2 * N + j] = p2 + hx * p1 - hy * p0
    for i in range(N):
        o = _P + N * i
        p0, p1, p2 = st[o], st[o + 1], st[o + 2]
        st[o] = p0 + hy * p2 - hz * p1
        st[o + 1] = p1 + hz * p0 - hx * p2
        st[o + 2] = p2 + hx * p1 - hy * p0
    for i in range(N):
        st[_DX + i] = 0.0


@njit(inline="always", **JIT)
def update_tilt(st, prm, acc, dt):
    """The low-passed earth-frame specific force measures δθx, δθy: the rotation taking its
    direction to "up" ``(0, 0, −1)``. Returns False for a zero accelerometer."""
    ax, ay, az = _rot(st, acc[0], acc[1], acc[2])
    if ax * ax + ay * ay + az * az == 0.0:
        return False
    al = st[_A_ACC]
    l10, l11, l12 = st[_LP1], st[_LP1 + 1], st[_LP1 + 2]
    l20, l21, l22 = st[_LP2], st[_LP2 + 1], st[_LP2 + 2]
    if l20 == 0.0 and l21 == 0.0 and l22 == 0.0:
        l10, l11, l12, l20, l21, l22 = ax, ay, az, ax, ay, az
    l10 += al * (ax - l10)
    l11 += al * (ay - l11)
    l12 += al * (az - l12)
    l20 += al * (l10 - l20)
    l21 += al * (l11 - l21)
    l22 += al * (l12 - l22)
    st[_LP1], st[_LP1 + 1], st[_LP1 + 2] = l10, l11, l12
    st[_LP2], st[_LP2 + 1], st[_LP2 + 2] = l20, l21, l22
    inv = 1.0 / math.sqrt(l20 * l20 + l21 * l21 + l22 * l22)
    vx, vy, vz = l20 * inv, l21 * inv, l22 * inv
    # axis v × up = (−vy, vx, 0), angle atan2(|v_h|, −vz)
    sn = math.sqrt(vx * vx + vy * vy)
    c = _atan(sn, -vz) / sn if sn > 1e-12 else 1.0
    fuse_tilt(st, -vy * c, vx * c, prm[_R_TILT] / dt)
    return True


@njit(inline="always", **JIT)
def fuse_tilt(st, z0, z1, r):
    """The two tilt rows ``h = e_0, e_1`` (noise r each) fused together — the same result as
    two scalar updates, one pass over P: ``K = U S⁻¹``, ``P ← P − K Uᵀ``, U = P[:, 0:2]."""
    u = _column(st, 0)
    v = _column(st, 1)
    s00, s01, s11 = u[0] + r, u[1], v[1] + r
    det = s00 * s11 - s01 * s01
    if not (det > 0.0 and s00 > 0.0):
        return
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    e0, e1 = z0 - st[_DX], z1 - st[_DX + 1]
    for a in range(N):
        ka0 = u[a] * i00 + v[a] * i01
        ka1 = u[a] * i01 + v[a] * i11
        st[_DX + a] += ka0 * e0 + ka1 * e1
        for b in range(a, N):
            w = st[_P + N * a + b] - ka0 * u[b] - ka1 * v[b]
            st[_P + N * a + b] = w
            st[_P + N * b + a] = w


@njit(inline="always", **JIT)
def update_heading(st, prm, mx, my, mz, r):
    """Schmidt update of the heading from the earth-frame field ``(mx, my, mz)``: measurement
    ``−ψ = δθz − tan(dip)·δθx``; no gain on δθx, δθy (nor on the gyro bias unless
    mag_updates_gyro). Joseph form, as the gain is not the optimal one."""
    h2 = mx * mx + my * my
    if h2 < 1e-30:
        return
    t = mz / math.sqrt(h2)  # tan(dip)
    innov = -_atan(my, mx)
    if innov > math.pi:
        innov -= 2.0 * math.pi
    elif innov < -math.pi:
        innov += 2.0 * math.pi
    innov -= st[_DX + 2] - t * st[_DX]  # the estimate so far
    c0, c2 = _column(st, 0), _column(st, 2)
    u = (c2[0] - t * c0[0], c2[1] - t * c0[1], c2[2] - t * c0[2], c2[3] - t * c0[3],
         c2[4] - t * c0[4], c2[5] - t * c0[5])
    s = u[2] - t * u[0] + r
    if not (s > 0.0):
        return
    inv = 1.0 / s
    k2 = u[2] * inv
    if prm[_MAG_GYRO] == 0.0:
        # gain on δθz alone: only its row and column of P change (Joseph form with k = k2·e_z)
        st[_DX + 2] += k2 * innov
        for a in (0, 1, 3, 4, 5):
            v = st[_P + N * a + 2] - u[a] * k2
            st[_P + N * a + 2] = v
            st[_P + N * 2 + a] = v
        st[_P + N * 2 + 2] += s * k2 * k2 - 2.0 * k2 * u[2]
        return
    # gain on δθz and the bias: (I − k hᵀ) P (I − k hᵀ)ᵀ + r k kᵀ = P − k uᵀ − u kᵀ + s k kᵀ
    k = (0.0, 0.0, k2, u[3] * inv, u[4] * inv, u[5] * inv)
    for a in range(N):
        st[_DX + a] += k[a] * innov
    for a in range(N):
        for b in range(a, N):
            v = st[_P + N * a + b] - k[a] * u[b] - u[a] * k[b] + s * k[a] * k[b]
            st[_P + N * a + b] = v
            st[_P + N * b + a] = v


@njit(inline="always", **JIT)
def mag_disturbance(st, prm, norm, dip, rate, dt, am, ar):
    """Detection on the field's norm and dip against a learned reference (VQF's scheme), over
    the magnetometer interval dt (low-pass coefficients am, ar for it). Returns the heading
    noise factor²: 1 (undisturbed), mag_reject_factor² (disturbed for longer than
    mag_max_reject_s), or 0 (reject this sample)."""
    if st[_MCUR + 2] == 0.0:
        n, d = norm, dip
        st[_MCUR + 2] = 1.0
    else:
        n = st[_MCUR] + am * (norm - st[_MCUR])
        d = st[_MCUR + 1] + am * (dip - st[_MCUR + 1])
    st[_MCUR], st[_MCUR + 1] = n, d
    ntol, dtol = prm[_NORM_TOL], prm[_DIP_TOL]
    rn, rd = st[_MREF], st[_MREF + 1]
    cn, cd, ct = st[_MCAND], st[_MCAND + 1], st[_MCAND + 2]
    tu, tr, dis = st[_MT], st[_MT + 1], st[_MT + 2]
    if st[_MREF + 2] == 0.0:
        rn, rd, cn, cd = n, d, n, d
        st[_MREF + 2] = 1.0
    if abs(n - rn) < ntol * rn and abs(d - rd) < dtol:
        tu += dt
        if tu >= prm[_MIN_UNDIST]:
            dis = 0.0
            rn += ar * (n - rn)
            rd += ar * (d - rd)
    else:
        tu = 0.0
        dis = 1.0
    # a new field: consistent with the candidate for mag_new_field_s while rotating
    if abs(n - cn) < ntol * cn and abs(d - cd) < dtol:
        if rate >= prm[_NEW_RATE]:
            ct += dt
        cn += ar * (n - cn)
        cd += ar * (d - cd)
        if dis != 0.0 and ct >= prm[_NEW_T]:
            rn, rd = cn, cd
            dis = 0.0
            tu = prm[_MIN_UNDIST]
    else:
        cn, cd, ct = n, d, 0.0
    out = 1.0
    if dis != 0.0:
        if tr <= prm[_MAX_REJ]:
            tr += dt
            out = 0.0
        else:
            out = prm[_REJ_F2]
    else:
        tr = max(tr - prm[_REJ_F2] * dt, 0.0)
    st[_MREF], st[_MREF + 1] = rn, rd
    st[_MCAND], st[_MCAND + 1], st[_MCAND + 2] = cn, cd, ct
    st[_MT], st[_MT + 1], st[_MT + 2] = tu, tr, dis
    return out


@njit(inline="always", **JIT)
def rest_update(st, prm, gyr, acc, dt):
    """Rest detection (low-passed gyro and accel deviations below thresholds for rest_min_s);
    at rest the gyro measures the bias, ``z = ω_m − b̂ = δb + n``. Returns True at rest."""
    g0, g1, g2 = st[_RGYR], st[_RGYR + 1], st[_RGYR + 2]
    a0, a1, a2 = st[_RACC], st[_RACC + 1], st[_RACC + 2]
    if a0 == 0.0 and a1 == 0.0 and a2 == 0.0:
        g0, g1, g2, a0, a1, a2 = gyr[0], gyr[1], gyr[2], acc[0], acc[1], acc[2]
    ar = st[_A_REST]
    g0 += ar * (gyr[0] - g0)
    g1 += ar * (gyr[1] - g1)
    g2 += ar * (gyr[2] - g2)
    a0 += ar * (acc[0] - a0)
    a1 += ar * (acc[1] - a1)
    a2 += ar * (acc[2] - a2)
    st[_RGYR], st[_RGYR + 1], st[_RGYR + 2] = g0, g1, g2
    st[_RACC], st[_RACC + 1], st[_RACC + 2] = a0, a1, a2
    dg = (gyr[0] - g0) ** 2 + (gyr[1] - g1) ** 2 + (gyr[2] - g2) ** 2
    da = (acc[0] - a0) ** 2 + (acc[1] - a1) ** 2 + (acc[2] - a2) ** 2
    clip = prm[_B_CLIP]
    if (dg >= prm[_REST_G2] or da >= prm[_REST_A2] or abs(g0) > clip or abs(g1) > clip
            or abs(g2) > clip):
        st[_REST_T] = 0.0
        return False
    st[_REST_T] += dt
    if st[_REST_T] < prm[_REST_MIN_T]:
        return False
    r = prm[_Q_GYR] * prm[_REST_BF2] / dt
    for i in range(3):
        fuse_unit(st, 3 + i, gyr[i] - st[_BIAS + i], r)
    return True


@njit(inline="always", **JIT)
def mag_quiet(st, prm):
    """The current field within half the disturbance tolerances of the reference: clean enough
    to learn the delay from (a field that turns with the body, as an attached magnet's, would
    teach it a wrong one)."""
    return (abs(st[_MCUR] - st[_MREF]) < 0.5 * prm[_NORM_TOL] * st[_MREF]
            and abs(st[_MCUR + 1] - st[_MREF + 1]) < 0.5 * prm[_DIP_TOL])


@njit(inline="always", **JIT)
def estimate_delay(st, prm, mag, norm, ex, ey, ez, a, f):
    """Online magnetometer delay. A field delayed by d reads, in the earth frame,
    ``m_E ≈ m_true − d·g`` with ``g = m_E × ω_E``; high-passed, ``e ≈ −d·ĝ``, so
    ``d = Σ(−e·ĝ)/Σ|ĝ|²`` over a forgetting window, mag_delay_s weighing in as a prior.
    Uses the uncompensated field."""
    mx, my, mz = _rot(st, mag[0] / norm, mag[1] / norm, mag[2] / norm)
    gx, gy, gz = my * ez - mz * ey, mz * ex - mx * ez, mx * ey - my * ex
    l0, l1, l2 = st[_DL_M], st[_DL_M + 1], st[_DL_M + 2]
    if l0 == 0.0 and l1 == 0.0 and l2 == 0.0:
        l0, l1, l2 = mx, my, mz
    l0 += a * (mx - l0)
    l1 += a * (my - l1)
    l2 += a * (mz - l2)
    k0 = st[_DL_G] + a * (gx - st[_DL_G])
    k1 = st[_DL_G + 1] + a * (gy - st[_DL_G + 1])
    k2 = st[_DL_G + 2] + a * (gz - st[_DL_G + 2])
    st[_DL_M], st[_DL_M + 1], st[_DL_M + 2] = l0, l1, l2
    st[_DL_G], st[_DL_G + 1], st[_DL_G + 2] = k0, k1, k2
    e0, e1, e2 = mx - l0, my - l1, mz - l2
    h0, h1, h2 = gx - k0, gy - k1, gz - k2
    s0 = st[_DL_S] + f * (-(e0 * h0 + e1 * h1 + e2 * h2) - st[_DL_S])
    s1 = st[_DL_S + 1] + f * ((h0 * h0 + h1 * h1 + h2 * h2) - st[_DL_S + 1])
    st[_DL_S], st[_DL_S + 1] = s0, s1
    w = prm[_DL_W] * f
    d = (s0 + w * prm[_DELAY0]) / (s1 + w)
    lim = prm[_DL_MAX]
    st[_DL] = min(lim, max(-lim, d))


@njit(inline="always", **JIT)
def magnetometer(st, prm, gyr, mag, dt):
    """Delay compensation, disturbance detection, delay estimate and the heading update, with
    R̂ of the prediction. Returns the flags."""
    wx, wy, wz = gyr[0] - st[_BIAS], gyr[1] - st[_BIAS + 1], gyr[2] - st[_BIAS + 2]
    m0, m1, m2 = mag[0], mag[1], mag[2]
    am, ar, adl, adf = st[_A_MAG], st[_A_REF], st[_A_DL], st[_A_DL + 1]
    d = st[_DL]
    if d != 0.0:
        # m_b(t) = Exp(−ω·d)·m_b(t − d): the field the sensor would read now, to second order
        c0, c1, c2 = m1 * wz - m2 * wy, m2 * wx - m0 * wz, m0 * wy - m1 * wx  # m × ω
        e0, e1, e2 = c1 * wz - c2 * wy, c2 * wx - c0 * wz, c0 * wy - c1 * wx  # (m × ω) × ω
        h = 0.5 * d * d
        m0, m1, m2 = m0 + d * c0 + h * e0, m1 + d * c1 + h * e1, m2 + d * c2 + h * e2
    mx, my, mz = _rot(st, m0, m1, m2)
    norm = math.sqrt(mx * mx + my * my + mz * mz)
    dip = math.asin(min(1.0, max(-1.0, mz / norm)))
    rate = math.sqrt(wx * wx + wy * wy + wz * wz)
    f2 = mag_disturbance(st, prm, norm, dip, rate, dt, am, ar)
    if f2 == 0.0:
        return K.F_MAG_DISTURBED
    if prm[_DL_TAU] > 0.0 and mag_quiet(st, prm):
        ex, ey, ez = _rot(st, wx, wy, wz)
        raw = math.sqrt(mag[0] * mag[0] + mag[1] * mag[1] + mag[2] * mag[2])
        estimate_delay(st, prm, mag, raw, ex, ey, ez, adl, adf)
    update_heading(st, prm, mx, my, mz, f2 * prm[_R_HEAD] / dt)
    return 0 if f2 == 1.0 else K.F_MAG_DISTURBED


# ---------------------------------------------------------------------------------------------
# the two functions the driver calls


@njit(**JIT)
def _init(st, prm, q, mag_mean, has_mag):
    for i in range(K.CORE, STATE_SIZE):
        st[i] = 0.0
    st[0], st[1], st[2], st[3] = q[0], q[1], q[2], q[3]
    st[_P] = prm[_VAR_T0]
    st[_P + N + 1] = prm[_VAR_T0]
    st[_P + 2 * N + 2] = prm[_VAR_H0] if has_mag else math.pi**2
    # after the driver's rest calibration the bias is known better: to the gyro noise averaged
    # over the rest, but no better than gyro_bias_rest_std_rad_s (it may still change)
    var_b = prm[_VAR_B0]
    if prm[K.P_BIAS_FROM_REST] != 0.0 and st[K.T_REST] >= prm[K.P_REST_MIN_S]:
        var_b = min(var_b, max(prm[_Q_GYR] / st[K.T_REST], prm[_VAR_B_REST]))
    for i in range(3, 6):
        st[_P + N * i + i] = var_b
    st[_DL] = prm[_DELAY0]
    if has_mag:
        rotation(st)
        mx, my, mz = _rot(st, mag_mean[0], mag_mean[1], mag_mean[2])
        n = math.sqrt(mx * mx + my * my + mz * mz)
        if n > 0.0:
            st[_MREF], st[_MREF + 1], st[_MREF + 2] = (
                n, math.asin(min(1.0, max(-1.0, mz / n))), 1.0)
            st[_MCAND], st[_MCAND + 1] = st[_MREF], st[_MREF + 1]


@njit(**JIT)
def _update(st, prm, gyr, acc, mag, use_mag, dt):
    """One step: predict, then the rest, tilt and heading measurements fused in turn into one
    error estimate (linearised at the prediction), then one injection and reset."""
    coefficients(st, prm, dt)
    flags = 0
    predict(st, prm, gyr, dt)
    rest_update(st, prm, gyr, acc, dt)
    if not update_tilt(st, prm, acc, dt):
        flags |= K.F_ACC_REJECTED
    if use_mag:
        flags |= magnetometer(st, prm, gyr, mag, dt)
    else:
        flags |= K.F_NO_MAG
    inject(st, prm)
    return flags


_step, _run = K.make_kernels(_init, _update)


# ---------------------------------------------------------------------------------------------
# dense forms for tests and inspection (NumPy, never on the hot path)


def transition_matrix(q, bias, gyr, dt):
    """Φ of :func:`predict` (R̂ after the step), formed densely."""
    from triax.conventions import quat_from_rotvec, quat_multiply, quat_to_matrix

    w = np.asarray(gyr, float) - np.asarray(bias, float)
    R = quat_to_matrix(quat_multiply(np.asarray(q, float), quat_from_rotvec(w * dt)))
    phi = np.eye(N)
    phi[0:3, 3:6] = -R * dt
    return phi


def process_noise(params: EskfParams, q, bias, gyr, dt):
    """Q of :func:`predict`, formed densely."""
    from triax.conventions import quat_from_rotvec, quat_multiply, quat_to_matrix

    w = np.asarray(gyr, float) - np.asarray(bias, float)
    R = quat_to_matrix(quat_multiply(np.asarray(q, float), quat_from_rotvec(w * dt)))
    qg = params.gyro_noise_rad_rts**2 + params.gyro_rate_noise_rts**2 * float(w @ w)
    qb = params.gyro_bias_walk**2
    Q = np.zeros((N, N))
    Q[0:3, 0:3] = (qg * dt + qb * dt**3 / 3.0) * np.eye(3)
    Q[0:3, 3:6] = -0.5 * qb * dt * dt * R
    Q[3:6, 0:3] = Q[0:3, 3:6].T
    Q[3:6, 3:6] = qb * dt * np.eye(3)
    return Q


class Eskf(AttitudeFilter):
    name = "eskf"
    Params = EskfParams
    state_size = STATE_SIZE
    _step = staticmethod(_step)
    _run = staticmethod(_run)

    @property
    def gyro_bias_rad_s(self) -> np.ndarray:
        """The whole bias: the rest calibration's plus the filter's own estimate."""
        return self._state[K.BIAS : K.BIAS + 3] + self._state[_BIAS : _BIAS + 3]

    def estimates(self) -> dict:
        """The filter's auxiliary estimates, for inspection."""
        st = self._state
        P = st[_P : _P + N * N].reshape((N, N))
        return {
            "gyro_bias_rad_s": self.gyro_bias_rad_s,
            "mag_delay_s": float(st[_DL]),
            "mag_disturbed": bool(st[_MT + 2]),
            "mag_reference_norm_dip": (float(st[_MREF]), float(st[_MREF + 1])),
            "attitude_std_rad": np.sqrt(np.diag(P)[0:3]),
            "covariance": P.copy(),
        }
