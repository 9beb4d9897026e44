"""``eskf`` — an error-state (multiplicative) Kalman filter; the thesis's named next step.

Nominal state: the attitude ``q̂`` (body→NED), propagated by the bias-corrected gyro
``ω̂ = ω_m − b̂``, and the gyro bias ``b̂`` (body axes, on top of the rest calibration's). Error
state (6): ``δx = [δθ, δb]`` with the attitude error in the earth frame, ``q = Exp(δθ) ⊗ q̂``. The
measurements of one sample are fused in turn into one error estimate, which is then injected into
the nominal state and reset to zero, with the reset Jacobian ``G = I + ½[δθ×]`` on P.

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
- Magnetometer delay: beyond the input stage's fixed ``mag_delay_s``, a residual delay is
  estimated online from how the earth-frame field moves with the rotation, and each sample is
  rotated forward by it.

Parameters are physical (noise densities per √s, times in seconds), so one set serves any rate.
docs/filters.md says why each mechanism is there (measured) and what was tried and dropped.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from .. import claimed
from .. import kernels as K
from ..base import CommonParams, Variant
from ..jit import kernel
from ..layout import Derived, Var

N = 6  # error state: δθ (earth frame) 0..2, δb (body) 3..5


class EskfParams(CommonParams):
    """Noise densities are per √s (per-sample variances follow from dt), times in seconds."""

    gyro_noise_rad_rts: float = Field(
        1.451e-4, gt=0, description="Gyro white-noise density (rad/√s = rad/s/√Hz), including "
        "unmodelled gyro error.")
    gyro_rate_noise_rts: float = Field(
        0.003, ge=0, description="Gyro error growing with the rotation rate (scale factor, "
        "misalignment): adds k²·|ω|² to the noise density² (k in √s).")
    gyro_bias_walk: float = Field(1e-6, ge=0, description="Gyro bias random walk, rad/s/√s.")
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
    acc_shock_m_s2: float = Field(
        100.0, gt=0, description="A sample whose specific force departs from gravity by more "
        "than this (m/s²) is a shock (an impact, a tap, a rate step) and does not enter the "
        "tilt low-pass: one 15 g sample tilts a τ = 1.3 s low-pass at 100 Hz by ≈ 12°.")
    tilt_noise_rad_rts: float = Field(
        0.023, gt=0, description="Noise density of the tilt measured by the low-passed "
        "accelerometer (rad·√s): sensor noise and what is left of external acceleration "
        "(with tilt_adapt_gain > 0: its floor, the adaptation adds the measured rest).")
    tilt_adapt_gain: float = Field(
        0.0, ge=0, description="Adaptive accelerometer trust: the tilt noise density² grows by "
        "gain · acc_tau_s · ⟨e²⟩, ⟨e²⟩ the recent mean squared tilt innovation beyond what P "
        "explains (Mehra's estimate of the external acceleration left in the low-passed "
        "direction; its correlation time is the low-pass's). 1 = the model as it stands; 0 = "
        "off, the default: on the sim suite it cost inclination (docs/accuracy.md, "
        "2026-12-23).")
    tilt_adapt_tau_s: float = Field(
        2.0, gt=0, description="Averaging time of that mean squared innovation (s).")
    heading_noise_rad_rts: float = Field(
        0.17, gt=0, description="Noise density of the heading measured by the magnetometer "
        "(rad·√s).")
    mag_updates_gyro: bool = Field(
        False, description="Let the heading update correct the gyro bias (which then carries "
        "magnetometer errors into roll and pitch).")
    mag_delay_adapt_s: float = Field(
        30.0, ge=0, description="Estimate the magnetometer delay left after mag_delay_s online, "
        "forgetting over this time (s); 0 = off.")
    mag_delay_hp_s: float = Field(
        1.0, gt=0, description="High-pass time constant of the online delay estimate (s).")
    mag_delay_prior_rate_rad_s: float = Field(
        0.3, gt=0, description="Weight of the prior (no residual delay) of the online "
        "estimate: the rotation rate whose evidence it equals (rad/s).")
    mag_delay_max_s: float = Field(
        0.1, gt=0, description="The online estimate is clipped to ± this (s).")
    init_tilt_std: float = Field(0.02, gt=0, description="Initial tilt std (rad).")
    init_heading_std: float = Field(0.1, gt=0, description="Initial heading std (rad).")
    mag_current_tau_s: float = Field(
        0.02812, ge=0, description="Low-pass of the field's norm and dip before disturbance "
        "detection (s).")
    mag_ref_tau_s: float = Field(
        3.557, gt=0, description="Adaptation time of the reference norm and dip (s).")
    mag_norm_tol: float = Field(
        0.3, gt=0, description="Disturbed when |‖m‖/‖m_ref‖ − 1| exceeds this.")
    mag_dip_tol_deg: float = Field(
        6.2, gt=0, description="Disturbed when the dip differs from the reference by this (°).")
    mag_min_undisturbed_s: float = Field(
        0.7165, ge=0, description="The field must look undisturbed this long before it is used "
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
    rest_detect_fast_tau_s: float = Field(
        0.01, gt=0, description="The rest test compares the gyro and accel low-passed over "
        "this (s) with their rest_detect_tau_s low-passes: at 100–300 Hz it is all but the "
        "sample itself (VQF's per-sample test, whose thresholds these are), at 1 kHz it "
        "averages a noisy gyro's samples (an ADIS16405's noise × 0.22), which alone broke "
        "every rest there.")
    rest_detect_gyr_rad_s: float = Field(
        0.035, gt=0, description="At rest while the gyro, low-passed over "
        "rest_detect_fast_tau_s, stays within this of its low-pass (rad/s)…")
    rest_detect_acc_m_s2: float = Field(
        0.5, gt=0, description="…and the accel likewise within this (m/s²)…")
    rest_detect_min_s: float = Field(1.5, ge=0, description="…for at least this long (s).")
    rest_bias_noise_factor: float = Field(
        3.0, gt=0, description="At rest the gyro measures its bias with gyro_noise × this.")


STATE = (
    Var("P", (N, N), "error covariance of [δθ (earth frame, rad), δb (body, rad/s)]"),
    Var("bias_est", 3, "gyro bias learned by the filter on top of the rest calibration's "
        "(rad/s)"),
    Var("acc_lp1", 3, "earth-frame specific force, first low-pass stage (m/s²)", public=False),
    Var("acc_lp2", 3, "earth-frame specific force, low-passed: the tilt measurement (m/s²)"),
    Var("mag_ref", 3, "accepted field: norm, dip (rad), valid (0/1)"),
    Var("mag_cur", 3, "low-passed current field: norm, dip (rad), initialised (0/1)"),
    Var("mag_cand", 3, "candidate new field: norm, dip (rad), consistent time (s)"),
    Var("mag_times", 3, "undisturbed time (s), rejection time (s), disturbed (0/1)"),
    Var("rest_gyr", 3, "low-passed gyro for rest detection (rad/s)", public=False),
    Var("rest_acc", 3, "low-passed accelerometer for rest detection (m/s²)", public=False),
    Var("rest_fast", (2, 3), "gyro and accelerometer low-passed over rest_detect_fast_tau_s: "
        "what the rest test compares with the slower low-passes", public=False),
    Var("rest_time", (), "time the rest criteria have held (s)"),
    Var("tilt_innov_lp", (), "mean squared tilt innovation beyond P's share (rad²): the "
        "external acceleration left in the low-passed direction"),
    Var("mag_delay_est_s", (), "online magnetometer delay on top of mag_delay_s (s)"),
    Var("dl_m", 3, "delay estimator: low-pass of the earth-frame unit field", public=False),
    Var("dl_g", 3, "delay estimator: low-pass of g = m_E × ω_E", public=False),
    Var("dl_sums", 2, "delay estimator: forgetting sums Σ(−e·ĝ), Σ|ĝ|²", public=False),
    Var("coef_dt", (), "the dt the coefficients below were computed for (s)", public=False),
    Var("alpha_acc", (), "1 − e^(−dt/(τ_acc/2)) of each accelerometer stage", public=False),
    Var("alpha_mag", (), "of the current-field low-pass", public=False),
    Var("alpha_ref", (), "of the reference adaptation", public=False),
    Var("alpha_rest", (), "of the rest-detection low-passes", public=False),
    Var("alpha_rest_fast", (), "of rest_fast's low-passes", public=False),
    Var("alpha_tadapt", (), "of the tilt innovation's mean square", public=False),
    Var("alpha_dl", 2, "of the delay estimator's high-pass and forgetting", public=False),
)
WORK = (
    Var("dx", N, "the error estimate of the current correction"),
    Var("rot", (3, 3), "R̂ (body→NED) after the prediction"),
    Var("bmat", (3, 3), "P_θb − A·P_bb, A = R̂dt"),
    Var("tmat", (3, 3), "A·P_bθ"),
)
DERIVED = (
    Derived("q_gyr", lambda p: p.gyro_noise_rad_rts**2, "gyro noise density² (rad²/s)"),
    Derived("q_rate", lambda p: p.gyro_rate_noise_rts**2, "rate noise factor² (s)"),
    Derived("q_bias", lambda p: p.gyro_bias_walk**2, "bias random walk density²"),
    Derived("var_bias0", lambda p: p.gyro_bias_std_rad_s**2, "initial bias variance"),
    Derived("var_bias_rest", lambda p: p.gyro_bias_rest_std_rad_s**2,
            "smallest initial bias variance after a rest"),
    Derived("r_tilt", lambda p: p.tilt_noise_rad_rts**2, "tilt noise density² (rad²·s)"),
    Derived("r_head", lambda p: p.heading_noise_rad_rts**2, "heading noise density² (rad²·s)"),
    Derived("delay_w", lambda p: p.mag_delay_prior_rate_rad_s**2, "prior weight of the delay"),
    Derived("var_tilt0", lambda p: p.init_tilt_std**2, "initial tilt variance"),
    Derived("var_head0", lambda p: p.init_heading_std**2, "initial heading variance"),
    Derived("dip_tol", lambda p: math.radians(p.mag_dip_tol_deg), "dip tolerance (rad)"),
    Derived("reject_f2", lambda p: p.mag_reject_factor**2, "noise variance factor"),
    Derived("rest_g2", lambda p: p.rest_detect_gyr_rad_s**2, "rest gyro threshold²"),
    Derived("rest_a2", lambda p: p.rest_detect_acc_m_s2**2, "rest accel threshold²"),
    Derived("rest_bf2", lambda p: p.rest_bias_noise_factor**2, "rest bias noise factor²"),
)

# ---------------------------------------------------------------------------------------------
# small helpers


@kernel(inline=True)
def rotation(q, R):
    """R̂ (body→earth) of the attitude ``q`` into ``R``."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    R[0, 0], R[0, 1], R[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    R[1, 0], R[1, 1], R[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    R[2, 0], R[2, 1], R[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)


@kernel(inline=True)
def _rot(R, v0, v1, v2):
    """R·v as a tuple."""
    return (R[0, 0] * v0 + R[0, 1] * v1 + R[0, 2] * v2,
            R[1, 0] * v0 + R[1, 1] * v1 + R[1, 2] * v2,
            R[2, 0] * v0 + R[2, 1] * v1 + R[2, 2] * v2)


@kernel(inline=True)
def coefficients(s, p, dt):
    """Low-pass and decay coefficients for this dt (recomputed only when dt changes)."""
    if s.coef_dt == dt:
        return
    s.coef_dt = dt
    # two equal first-order stages of τ/2: DC group delay τ, as a 2nd-order Butterworth's
    s.alpha_acc = K.lowpass_alpha(dt, 0.5 * p.acc_tau_s)
    s.alpha_mag = K.lowpass_alpha(dt, p.mag_current_tau_s)
    s.alpha_ref = K.lowpass_alpha(dt, p.mag_ref_tau_s)
    s.alpha_rest = K.lowpass_alpha(dt, p.rest_detect_tau_s)
    s.alpha_rest_fast = K.lowpass_alpha(dt, p.rest_detect_fast_tau_s)
    s.alpha_tadapt = K.lowpass_alpha(dt, p.tilt_adapt_tau_s)
    s.alpha_dl[0] = K.lowpass_alpha(dt, p.mag_delay_hp_s)
    s.alpha_dl[1] = K.lowpass_alpha(dt, p.mag_delay_adapt_s)


@kernel(inline=True)
def _atan(y, x):
    """atan2(y, x); a series when |y| ≪ x (the usual heading residual), error < 1e-9 rad."""
    if x > 0.0 and abs(y) < 0.05 * x:
        r = y / x
        r2 = r * r
        return r * (1.0 - r2 * (1.0 / 3.0 - r2 * (0.2 - r2 / 7.0)))
    return math.atan2(y, x)


@kernel(inline=True)
def integrate(q, wx, wy, wz, dt):
    """``q ← q ⊗ Exp(ω·dt)``, exact for a constant rate over the step; a series for the usual
    small steps (|ω|·dt < 0.1 rad: error below 1e-12)."""
    w2 = wx * wx + wy * wy + wz * wz
    a2 = w2 * dt * dt  # θ², θ = |ω|·dt
    if a2 < 0.01:
        c = 1.0 - a2 * (1.0 / 8.0 - a2 / 384.0)  # cos(θ/2)
        sn = 0.5 * dt * (1.0 - a2 * (1.0 / 24.0 - a2 / 1920.0))  # sin(θ/2)/|ω|
    else:
        n = math.sqrt(w2)
        c = math.cos(0.5 * n * dt)
        sn = math.sin(0.5 * n * dt) / n
    dw, dx, dy, dz = c, wx * sn, wy * sn, wz * sn
    w, x, y, z = q[0], q[1], q[2], q[3]
    w, x, y, z = (w * dw - x * dx - y * dy - z * dz, w * dx + x * dw + y * dz - z * dy,
                  w * dy - x * dz + y * dw + z * dx, w * dz + x * dy - y * dx + z * dw)
    inv = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    q[0], q[1], q[2], q[3] = w * inv, x * inv, y * inv, z * inv


@kernel(inline=True)
def _column(P, i):
    """Column i of P as a tuple (N = 6)."""
    return (P[0, i], P[1, i], P[2, i], P[3, i], P[4, i], P[5, i])


# ---------------------------------------------------------------------------------------------
# prediction


@kernel(inline=True)
def predict(s, p, w, gyr, dt):
    """Nominal attitude by the bias-corrected gyro; ``P ← Φ P Φᵀ + Q`` written blockwise (Φ
    never formed): ``Φ_θb = −A``, ``A = R̂dt`` (R̂ after the step, left in ``w.rot``)."""
    b = s.bias_est
    wx, wy, wz = gyr[0] - b[0], gyr[1] - b[1], gyr[2] - b[2]
    integrate(s.q, wx, wy, wz, dt)
    R, P, B, T = w.rot, s.P, w.bmat, w.tmat
    rotation(s.q, R)
    # B = P_θb − A·P_bb (the new P_θb), T = A·P_bθ
    for i in range(3):
        a0, a1, a2 = R[i, 0] * dt, R[i, 1] * dt, R[i, 2] * dt
        for j in range(3):
            B[i, j] = P[i, 3 + j] - (a0 * P[3, 3 + j] + a1 * P[4, 3 + j] + a2 * P[5, 3 + j])
            T[i, j] = a0 * P[3, j] + a1 * P[4, j] + a2 * P[5, j]
    # P_θθ − A P_bθ − P_θb Aᵀ + A P_bb Aᵀ = P_θθ − T − B·Aᵀ (symmetric: one triangle)
    for i in range(3):
        for j in range(i, 3):
            ba = dt * (B[i, 0] * R[j, 0] + B[i, 1] * R[j, 1] + B[i, 2] * R[j, 2])
            v = P[i, j] - T[i, j] - ba
            P[i, j] = v
            P[j, i] = v
    # noise: white gyro noise growing with the rate, and the bias random walk with the exact
    # cross terms of its integral
    qb = p.q_bias
    qtt = (p.q_gyr + p.q_rate * (wx * wx + wy * wy + wz * wz)) * dt
    qtt += qb * dt * dt * dt / 3.0
    qtb = 0.5 * qb * dt * dt
    for i in range(3):
        P[i, i] += qtt
        for j in range(3):
            v = B[i, j] - qtb * R[i, j]
            P[i, 3 + j] = v
            P[3 + j, i] = v
        P[3 + i, 3 + i] += qb * dt


# ---------------------------------------------------------------------------------------------
# corrections: each fuses into the error estimate dx; inject() applies it once per sample


@kernel(inline=True)
def fuse_unit(P, dx, i, innov, r):
    """Scalar update with ``h = e_i``, optimal gain: ``P ← P − u uᵀ/s`` (u = P h), computed on
    one triangle and mirrored; ``innov`` is the measured error, dx the estimate so far."""
    sv = P[i, i] + r
    if not (sv > 0.0):
        return
    u = _column(P, i)
    inv = 1.0 / sv
    e = innov - dx[i]
    for a in range(N):
        ka = u[a] * inv
        dx[a] += ka * e
        for b in range(a, N):
            v = P[a, b] - ka * u[b]
            P[a, b] = v
            P[b, a] = v


@kernel(inline=True)
def _turn(v, tx, ty, tz):
    """``v ← v + δθ × v``: an earth-frame vector follows the corrected frame."""
    v0, v1, v2 = v[0], v[1], v[2]
    v[0] = v0 + ty * v2 - tz * v1
    v[1] = v1 + tz * v0 - tx * v2
    v[2] = v2 + tx * v1 - ty * v0


@kernel(inline=True)
def inject(s, p, dx):
    """Move the error estimate into the nominal state and reset it to zero: ``q ← Exp(δθ) ⊗ q``,
    ``b̂ += δb`` (clipped); the earth-frame low-pass states turn with the frame;
    ``P ← G P Gᵀ`` with ``G = I + ½[δθ×]`` on the δθ block."""
    tx, ty, tz = dx[0], dx[1], dx[2]
    q = s.q
    w, x, y, z = q[0], q[1], q[2], q[3]
    hx, hy, hz = 0.5 * tx, 0.5 * ty, 0.5 * tz
    w, x, y, z = (w - hx * x - hy * y - hz * z, x + hx * w + hy * z - hz * y,
                  y - hx * z + hy * w + hz * x, z + hx * y - hy * x + hz * w)
    inv = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    q[0], q[1], q[2], q[3] = w * inv, x * inv, y * inv, z * inv
    clip = p.gyro_bias_clip_rad_s
    b = s.bias_est
    for i in range(3):
        b[i] = min(clip, max(-clip, b[i] + dx[3 + i]))
    _turn(s.acc_lp1, tx, ty, tz)
    _turn(s.acc_lp2, tx, ty, tz)
    P = s.P
    for j in range(N):
        p0, p1, p2 = P[0, j], P[1, j], P[2, j]
        P[0, j] = p0 + hy * p2 - hz * p1
        P[1, j] = p1 + hz * p0 - hx * p2
        P[2, j] = p2 + hx * p1 - hy * p0
    for i in range(N):
        p0, p1, p2 = P[i, 0], P[i, 1], P[i, 2]
        P[i, 0] = p0 + hy * p2 - hz * p1
        P[i, 1] = p1 + hz * p0 - hx * p2
        P[i, 2] = p2 + hx * p1 - hy * p0
    for i in range(N):
        dx[i] = 0.0


@kernel(inline=True)
def _low_pass2(l1, l2, al, ax, ay, az):
    """Two first-order stages of coefficient ``al`` (started at the first value); returns the
    second stage."""
    if l2[0] == 0.0 and l2[1] == 0.0 and l2[2] == 0.0:
        l1[0], l1[1], l1[2] = ax, ay, az
        l2[0], l2[1], l2[2] = ax, ay, az
    l1[0] += al * (ax - l1[0])
    l1[1] += al * (ay - l1[1])
    l1[2] += al * (az - l1[2])
    l2[0] += al * (l1[0] - l2[0])
    l2[1] += al * (l1[1] - l2[1])
    l2[2] += al * (l1[2] - l2[2])
    return l2[0], l2[1], l2[2]


@kernel(inline=True)
def update_tilt(s, p, w, acc, dt):
    """The low-passed earth-frame specific force measures δθx, δθy: the rotation taking its
    direction to "up" ``(0, 0, −1)``. Returns False for a zero accelerometer."""
    ax, ay, az = _rot(w.rot, acc[0], acc[1], acc[2])
    a2 = ax * ax + ay * ay + az * az
    if a2 == 0.0 or abs(math.sqrt(a2) - p.gravity_m_s2) > p.acc_shock_m_s2:
        return False
    l0, l1, l2 = _low_pass2(s.acc_lp1, s.acc_lp2, s.alpha_acc, ax, ay, az)
    inv = 1.0 / math.sqrt(l0 * l0 + l1 * l1 + l2 * l2)
    vx, vy, vz = l0 * inv, l1 * inv, l2 * inv
    # axis v × up = (−vy, vx, 0), angle atan2(|v_h|, −vz)
    sn = math.sqrt(vx * vx + vy * vy)
    c = _atan(sn, -vz) / sn if sn > 1e-12 else 1.0
    z0, z1 = -vy * c, vx * c
    # the residual against the prediction (the error estimate is still zero here)
    e2 = z0 * z0 + z1 * z1
    s.acc_innov_sq = e2
    r = p.r_tilt
    if p.tilt_adapt_gain > 0.0:
        # Mehra: the innovation's variance less the prediction's share is the measurement's
        lp = s.tilt_innov_lp
        lp += s.alpha_tadapt * (max(e2 - s.P[0, 0] - s.P[1, 1], 0.0) - lp)
        s.tilt_innov_lp = lp
        r += p.tilt_adapt_gain * p.acc_tau_s * lp
    fuse_tilt(s.P, w.dx, z0, z1, r / dt)
    return True


@kernel(inline=True)
def fuse_tilt(P, dx, z0, z1, r):
    """The two tilt rows ``h = e_0, e_1`` (noise r each) fused together — the same result as
    two scalar updates, one pass over P: ``K = U S⁻¹``, ``P ← P − K Uᵀ``, U = P[:, 0:2]."""
    u = _column(P, 0)
    v = _column(P, 1)
    s00, s01, s11 = u[0] + r, u[1], v[1] + r
    det = s00 * s11 - s01 * s01
    if not (det > 0.0 and s00 > 0.0):
        return
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    e0, e1 = z0 - dx[0], z1 - dx[1]
    for a in range(N):
        ka0 = u[a] * i00 + v[a] * i01
        ka1 = u[a] * i01 + v[a] * i11
        dx[a] += ka0 * e0 + ka1 * e1
        for b in range(a, N):
            wv = P[a, b] - ka0 * u[b] - ka1 * v[b]
            P[a, b] = wv
            P[b, a] = wv


@kernel(inline=True)
def heading_innovation(dx, mx, my, mz):
    """``(innovation, tan dip)`` of the heading row ``h = e_z − tan(dip)·e_x`` from the
    earth-frame field, against the error estimate so far; ``tan dip`` is NaN for a vertical
    field (no heading)."""
    h2 = mx * mx + my * my
    if h2 < 1e-30:
        return 0.0, math.nan
    t = mz / math.sqrt(h2)  # tan(dip)
    innov = -_atan(my, mx)
    if innov > math.pi:
        innov -= 2.0 * math.pi
    elif innov < -math.pi:
        innov += 2.0 * math.pi
    return innov - (dx[2] - t * dx[0]), t


@kernel(inline=True)
def update_heading(s, p, w, mx, my, mz, r):
    """Schmidt update of the heading from the earth-frame field ``(mx, my, mz)``: measurement
    ``−ψ = δθz − tan(dip)·δθx``; no gain on δθx, δθy (nor on the gyro bias unless
    mag_updates_gyro). Joseph form, as the gain is not the optimal one."""
    P, dx = s.P, w.dx
    innov, t = heading_innovation(dx, mx, my, mz)
    if not math.isfinite(t):
        return
    s.mag_innov_sq = innov * innov
    c0, c2 = _column(P, 0), _column(P, 2)
    u = (c2[0] - t * c0[0], c2[1] - t * c0[1], c2[2] - t * c0[2], c2[3] - t * c0[3],
         c2[4] - t * c0[4], c2[5] - t * c0[5])
    sv = u[2] - t * u[0] + r
    if not (sv > 0.0):
        return
    inv = 1.0 / sv
    k2 = u[2] * inv
    if not p.mag_updates_gyro:
        # gain on δθz alone: only its row and column of P change (Joseph form with k = k2·e_z)
        dx[2] += k2 * innov
        for a in (0, 1, 3, 4, 5):
            v = P[a, 2] - u[a] * k2
            P[a, 2] = v
            P[2, a] = v
        P[2, 2] += sv * k2 * k2 - 2.0 * k2 * u[2]
        return
    # gain on δθz and the bias: (I − k hᵀ) P (I − k hᵀ)ᵀ + r k kᵀ = P − k uᵀ − u kᵀ + s k kᵀ
    k = (0.0, 0.0, k2, u[3] * inv, u[4] * inv, u[5] * inv)
    for a in range(N):
        dx[a] += k[a] * innov
    for a in range(N):
        for b in range(a, N):
            v = P[a, b] - k[a] * u[b] - u[a] * k[b] + sv * k[a] * k[b]
            P[a, b] = v
            P[b, a] = v


@kernel(inline=True)
def mag_disturbance(s, p, norm, dip, rate, dt):
    """Detection on the field's norm and dip against a learned reference (VQF's scheme).
    Returns the heading noise factor²: 1 (undisturbed), mag_reject_factor² (disturbed for
    longer than mag_max_reject_s), or 0 (reject this sample)."""
    am, ar = s.alpha_mag, s.alpha_ref
    cur, ref, cand, tim = s.mag_cur, s.mag_ref, s.mag_cand, s.mag_times
    if cur[2] == 0.0:
        n, d = norm, dip
        cur[2] = 1.0
    else:
        n = cur[0] + am * (norm - cur[0])
        d = cur[1] + am * (dip - cur[1])
    cur[0], cur[1] = n, d
    ntol, dtol = p.mag_norm_tol, p.dip_tol
    rn, rd = ref[0], ref[1]
    cn, cd, ct = cand[0], cand[1], cand[2]
    tu, tr, dis = tim[0], tim[1], tim[2]
    if ref[2] == 0.0:
        rn, rd, cn, cd = n, d, n, d
        ref[2] = 1.0
    if abs(n - rn) < ntol * rn and abs(d - rd) < dtol:
        tu += dt
        if tu >= p.mag_min_undisturbed_s:
            dis = 0.0
            rn += ar * (n - rn)
            rd += ar * (d - rd)
    else:
        tu = 0.0
        dis = 1.0
    # a new field: consistent with the candidate for mag_new_field_s while rotating
    if abs(n - cn) < ntol * cn and abs(d - cd) < dtol:
        if rate >= p.mag_new_min_rate_rad_s:
            ct += dt
        cn += ar * (n - cn)
        cd += ar * (d - cd)
        if dis != 0.0 and ct >= p.mag_new_field_s:
            rn, rd = cn, cd
            dis = 0.0
            tu = p.mag_min_undisturbed_s
    else:
        cn, cd, ct = n, d, 0.0
    out = 1.0
    if dis != 0.0:
        if tr <= p.mag_max_reject_s:
            tr += dt
            out = 0.0
        else:
            out = p.reject_f2
    else:
        tr = max(tr - p.reject_f2 * dt, 0.0)
    ref[0], ref[1] = rn, rd
    cand[0], cand[1], cand[2] = cn, cd, ct
    tim[0], tim[1], tim[2] = tu, tr, dis
    return out


@kernel(inline=True)
def rest_update(s, p, w, gyr, acc, dt):
    """Rest detection (gyro and accel, low-passed over rest_detect_fast_tau_s, within thresholds
    of their slower low-passes for rest_detect_min_s; the fast low-pass keeps a noisy sensor's
    single samples from breaking the rest at a high rate, as in the driver's initial rest); at
    rest the gyro measures the bias, ``z = ω_m − b̂ = δb + n``. Returns True at rest."""
    g, a, fg, fa = s.rest_gyr, s.rest_acc, s.rest_fast[0], s.rest_fast[1]
    if a[0] == 0.0 and a[1] == 0.0 and a[2] == 0.0:
        for i in range(3):
            g[i] = fg[i] = gyr[i]
            a[i] = fa[i] = acc[i]
    ar = s.alpha_rest
    af = s.alpha_rest_fast
    dg = 0.0
    da = 0.0
    for i in range(3):
        g[i] += ar * (gyr[i] - g[i])
        a[i] += ar * (acc[i] - a[i])
        fg[i] += af * (gyr[i] - fg[i])
        fa[i] += af * (acc[i] - fa[i])
        dg += (fg[i] - g[i]) ** 2
        da += (fa[i] - a[i]) ** 2
    clip = p.gyro_bias_clip_rad_s
    if (dg >= p.rest_g2 or da >= p.rest_a2 or abs(g[0]) > clip or abs(g[1]) > clip
            or abs(g[2]) > clip):
        s.rest_time = 0.0
        return False
    s.rest_time += dt
    if s.rest_time < p.rest_detect_min_s:
        return False
    r = p.q_gyr * p.rest_bf2 / dt
    for i in range(3):
        fuse_unit(s.P, w.dx, 3 + i, gyr[i] - s.bias_est[i], r)
    return True


@kernel(inline=True)
def mag_quiet(s, p):
    """The current field within half the disturbance tolerances of the reference: clean enough
    to learn the delay from (a field that turns with the body, as an attached magnet's, would
    teach it a wrong one)."""
    cur, ref = s.mag_cur, s.mag_ref
    return (abs(cur[0] - ref[0]) < 0.5 * p.mag_norm_tol * ref[0]
            and abs(cur[1] - ref[1]) < 0.5 * p.dip_tol)


@kernel(inline=True)
def estimate_delay(s, p, R, mag, ex, ey, ez):
    """Online magnetometer delay. A field delayed by d reads, in the earth frame,
    ``m_E ≈ m_true − d·g`` with ``g = m_E × ω_E``; high-passed, ``e ≈ −d·ĝ``, so
    ``d = Σ(−e·ĝ)/Σ|ĝ|²`` over a forgetting window, the prior d = 0 weighing in. Uses the field
    before this filter's own compensation."""
    norm = math.sqrt(mag[0] * mag[0] + mag[1] * mag[1] + mag[2] * mag[2])
    mx, my, mz = _rot(R, mag[0] / norm, mag[1] / norm, mag[2] / norm)
    gx, gy, gz = my * ez - mz * ey, mz * ex - mx * ez, mx * ey - my * ex
    a, f = s.alpha_dl[0], s.alpha_dl[1]
    lm, lg, sums = s.dl_m, s.dl_g, s.dl_sums
    if lm[0] == 0.0 and lm[1] == 0.0 and lm[2] == 0.0:
        lm[0], lm[1], lm[2] = mx, my, mz
    lm[0] += a * (mx - lm[0])
    lm[1] += a * (my - lm[1])
    lm[2] += a * (mz - lm[2])
    lg[0] += a * (gx - lg[0])
    lg[1] += a * (gy - lg[1])
    lg[2] += a * (gz - lg[2])
    e0, e1, e2 = mx - lm[0], my - lm[1], mz - lm[2]
    h0, h1, h2 = gx - lg[0], gy - lg[1], gz - lg[2]
    sums[0] += f * (-(e0 * h0 + e1 * h1 + e2 * h2) - sums[0])
    sums[1] += f * ((h0 * h0 + h1 * h1 + h2 * h2) - sums[1])
    d = sums[0] / (sums[1] + p.delay_w * f)
    lim = p.mag_delay_max_s
    s.mag_delay_est_s = min(lim, max(-lim, d))


@kernel(inline=True)
def magnetometer(s, p, w, gyr, mag, dt):
    """Delay compensation, disturbance detection, delay estimate and the heading update, with
    R̂ of the prediction. Returns the flags."""
    b = s.bias_est
    wx, wy, wz = gyr[0] - b[0], gyr[1] - b[1], gyr[2] - b[2]
    m0, m1, m2 = mag[0], mag[1], mag[2]
    d = s.mag_delay_est_s
    if d != 0.0:
        # m_b(t) = Exp(−ω·d)·m_b(t − d): the field the sensor would read now, to second order
        c0, c1, c2 = m1 * wz - m2 * wy, m2 * wx - m0 * wz, m0 * wy - m1 * wx  # m × ω
        e0, e1, e2 = c1 * wz - c2 * wy, c2 * wx - c0 * wz, c0 * wy - c1 * wx  # (m × ω) × ω
        h = 0.5 * d * d
        m0, m1, m2 = m0 + d * c0 + h * e0, m1 + d * c1 + h * e1, m2 + d * c2 + h * e2
    R = w.rot
    mx, my, mz = _rot(R, m0, m1, m2)
    norm = math.sqrt(mx * mx + my * my + mz * mz)
    dip = math.asin(min(1.0, max(-1.0, mz / norm)))
    rate = math.sqrt(wx * wx + wy * wy + wz * wz)
    f2 = mag_disturbance(s, p, norm, dip, rate, dt)
    if f2 == 0.0:
        return K.F_MAG_DISTURBED
    if p.mag_delay_adapt_s > 0.0 and mag_quiet(s, p):
        ex, ey, ez = _rot(R, wx, wy, wz)
        estimate_delay(s, p, R, mag, ex, ey, ez)
    update_heading(s, p, w, mx, my, mz, f2 * p.r_head / dt)
    return 0 if f2 == 1.0 else K.F_MAG_DISTURBED


# ---------------------------------------------------------------------------------------------
# the two functions the driver calls


@kernel
def init(s, p, w, q, acc_mean, mag_mean, has_mag):
    P = s.P
    for i in range(N):
        w.dx[i] = 0.0
        for j in range(N):
            P[i, j] = 0.0
    for i in range(3):
        for v in (s.acc_lp1, s.acc_lp2, s.mag_ref, s.mag_cur, s.mag_cand,
                  s.mag_times, s.rest_gyr, s.rest_acc, s.dl_m, s.dl_g):
            v[i] = 0.0
    s.dl_sums[0] = s.dl_sums[1] = 0.0
    s.rest_fast[:] = 0.0
    s.rest_time = 0.0
    s.tilt_innov_lp = 0.0
    s.mag_delay_est_s = 0.0
    s.coef_dt = 0.0
    K.copy_into(s.q, q)  # bias_est is kept: a re-initialisation after a time jump keeps the bias
    P[0, 0] = p.var_tilt0
    P[1, 1] = p.var_tilt0
    P[2, 2] = p.var_head0 if has_mag else math.pi**2
    # after the driver's rest calibration the bias is known better: to the gyro noise averaged
    # over the rest, but no better than gyro_bias_rest_std_rad_s (it may still change)
    var_b = p.var_bias0
    if s.rest_bias_t > 0.0:
        var_b = min(var_b, max(p.q_gyr / s.rest_bias_t, p.var_bias_rest))
    for i in range(3, N):
        P[i, i] = var_b
    if has_mag:
        # the field reference from the field and the gravity seen at rest, not through q (which
        # may be given, and wrong): norm and dip, sin(dip) = m·down with down = −acc/|acc|
        n = K.norm3(mag_mean)
        na = K.norm3(acc_mean)
        if n > 0.0 and na > 0.0:
            sd = -(mag_mean[0] * acc_mean[0] + mag_mean[1] * acc_mean[1]
                   + mag_mean[2] * acc_mean[2]) / (n * na)
            dip = math.asin(min(1.0, max(-1.0, sd)))
            s.mag_ref[0], s.mag_ref[1], s.mag_ref[2] = n, dip, 1.0
            s.mag_cand[0], s.mag_cand[1] = n, dip


@kernel
def update(s, p, w, gyr, acc, mag, use_mag, dt):
    """One step: predict, then the rest, tilt and heading measurements fused in turn into one
    error estimate (linearised at the prediction), then one injection and reset."""
    coefficients(s, p, dt)
    flags = 0
    predict(s, p, w, gyr, dt)
    rest_update(s, p, w, gyr, acc, dt)
    if not update_tilt(s, p, w, acc, dt):
        flags |= K.F_ACC_REJECTED
    if use_mag:
        flags |= magnetometer(s, p, w, gyr, mag, dt)
    else:
        flags |= K.F_NO_MAG
    inject(s, p, w.dx)
    return flags


# ---------------------------------------------------------------------------------------------
# dense forms for tests and inspection (NumPy, never on the hot path)


def _rotation_after(q, bias, gyr, dt):
    from triax.conventions import quat_from_rotvec, quat_multiply, quat_to_matrix

    w = np.asarray(gyr, float) - np.asarray(bias, float)
    return quat_to_matrix(quat_multiply(np.asarray(q, float), quat_from_rotvec(w * dt))), w


def transition_matrix(q, bias, gyr, dt):
    """Φ of :func:`predict` (R̂ after the step), formed densely."""
    R, _ = _rotation_after(q, bias, gyr, dt)
    phi = np.eye(N)
    phi[0:3, 3:6] = -R * dt
    return phi


def process_noise(params: EskfParams, q, bias, gyr, dt):
    """Q of :func:`predict`, formed densely."""
    R, w = _rotation_after(q, bias, gyr, dt)
    qg = params.gyro_noise_rad_rts**2 + params.gyro_rate_noise_rts**2 * float(w @ w)
    qb = params.gyro_bias_walk**2
    Q = np.zeros((N, N))
    Q[0:3, 0:3] = (qg * dt + qb * dt**3 / 3.0) * np.eye(3)
    Q[0:3, 3:6] = -0.5 * qb * dt * dt * R
    Q[3:6, 0:3] = Q[0:3, 3:6].T
    Q[3:6, 3:6] = qb * dt * np.eye(3)
    return Q


VARIANT = Variant("eskf", EskfParams, init, update, state=STATE, work=WORK, derived=DERIVED,
                  order=6, bias_state="bias_est", claim=claimed.eskf,
                  summary="error-state KF [δθ, δb]: tilt from the low-passed earth-frame "
                  "accelerometer, heading-only (Schmidt) magnetometer update, norm/dip "
                  "disturbance rejection, rest bias, online magnetometer delay")
