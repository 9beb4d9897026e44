"""Kalman filters on rows of the DCM (thesis §3 "DCM" and "Improved EKF-DCM"), shared by
``ekf_dcm`` and ``ekf_dcm_ext``.

A *row filter* estimates one row ``c`` of ``C_b^n`` (body→NED) and the body rate ``ω``:

- ``ċ = c × ω = [c×]·ω`` (``Ċ = C·[ω×]``, row by row); ``ω̇ = w`` with white angular-acceleration
  noise of spectral density ``q_α``; optionally external-acceleration states ``ȧ_e = −a_e/τ + w``.
- Prediction rotates ``c`` exactly by ``−ω·dt``; the covariance uses the Jacobian
  ``Φ = [[I − [ω×]dt, [c×]dt, 0], [0, I, 0], [0, 0, e^{−dt/τ}·I]]`` (the thesis keeps only the
  ``[c×]dt`` block; the ``−[ω×]dt`` block is the rest of the same linearisation) and the exact
  discretisation of the white noise, ``Q = q_α·[[dt³/3·[c×][c×]ᵀ, dt²/2·[c×]], [dt²/2·[c×]ᵀ,
  dt·I]]``; the external acceleration is a first-order Gauss–Markov process of stationary
  variance ``σ_e²``, so ``Q_e = σ_e²·(1 − e^{−2dt/τ})·I``.
- The gyro's and the accelerometer's variances are white sensor noise: given per sample at
  ``noise_rate_hz`` (where they were tuned), they are scaled by ``1/(dt·noise_rate_hz)`` —
  a white noise's per-sample variance is density² / dt — so that a faster sensor does not
  make the filter more confident than it is. The variances that stand for coloured errors
  (detected acceleration, the norm-adaptive term, the magnetometer's) are per sample.
- Measurements are fused one scalar at a time (R is diagonal, :func:`.kernels.gain_triple`), P
  written once per filter and sample (:func:`.kernels.downdate`); their rows of H are unit
  vectors (or the sum of two), so no product with a dense H is ever formed.

KF1 (tilt) estimates row 3 (gravity direction in the body; the accelerometer, as specific force,
measures ``−g·c3`` plus external acceleration). KF2 (heading) estimates row 2 from the
tilt-compensated magnetometer. Row 1 is ``c2 × c3``.
"""

from __future__ import annotations

import math

from . import error_budget as B
from . import kernels as K
from .jit import kernel
from .layout import Derived, Var


@kernel(inline=True)
def _phi_c_rows(c, wx, wy, wz, dt, P, M, n):
    """``M[:, j] = (I − [ω×]dt)·P[0:3, j] + [c×]dt·P[3:6, j]`` for j < n: rows 0..2 of Φ·P."""
    for j in range(n):
        p0, p1, p2 = P[0, j], P[1, j], P[2, j]
        q0, q1, q2 = P[3, j], P[4, j], P[5, j]
        # (I − [ω×]dt)·p  with [ω×]p = ω × p
        a0 = p0 - dt * (wy * p2 - wz * p1)
        a1 = p1 - dt * (wz * p0 - wx * p2)
        a2 = p2 - dt * (wx * p1 - wy * p0)
        # [c×]dt·q = dt·(c × q)
        M[0, j] = a0 + dt * (c[1] * q2 - c[2] * q1)
        M[1, j] = a1 + dt * (c[2] * q0 - c[0] * q2)
        M[2, j] = a2 + dt * (c[0] * q1 - c[1] * q0)


@kernel(inline=True)
def phi_p_phi(x, P, M, dt, decay):
    """``P ← Φ P Φᵀ`` for a symmetric n×n P (n = 6 or 9), Φ of the row filter at its prior
    ``x``; ``M`` is 3×9 scratch. Costs a handful of 3×3 products: Φ is never formed."""
    n = x.shape[0]
    wx, wy, wz = x[3], x[4], x[5]
    c0, c1, c2 = x[0], x[1], x[2]
    # M = rows 0..2 of Φ·P (all n columns), from the prior c and ω
    _phi_c_rows(x, wx, wy, wz, dt, P, M, n)
    # P11 = M[:, 0:3]·Aᵀ + M[:, 3:6]·Bᵀ, A = I − [ω×]dt, B = [c×]dt:
    # (X·Aᵀ) row i = A·(row i of X), (X·Bᵀ) row i = B·(row i of X) = dt·(c × row)
    for i in range(3):
        p0, p1, p2 = M[i, 0], M[i, 1], M[i, 2]
        r0, r1, r2 = M[i, 3], M[i, 4], M[i, 5]
        P[i, 0] = p0 - dt * (wy * p2 - wz * p1) + dt * (c1 * r2 - c2 * r1)
        P[i, 1] = p1 - dt * (wz * p0 - wx * p2) + dt * (c2 * r0 - c0 * r2)
        P[i, 2] = p2 - dt * (wx * p1 - wy * p0) + dt * (c0 * r1 - c1 * r0)
    # P12 = M[:, 3:6] (Φ's second block row is [0, I, 0]); P13 = decay·M[:, 6:9]
    for i in range(3):
        for j in range(3, 6):
            P[i, j] = M[i, j]
            P[j, i] = M[i, j]
        for j in range(6, n):
            v = decay * M[i, j]
            P[i, j] = v
            P[j, i] = v
    for i in range(3, 6):
        for j in range(6, n):
            v = decay * P[i, j]
            P[i, j] = v
            P[j, i] = v
    for i in range(6, n):
        for j in range(6, n):
            P[i, j] *= decay * decay
    # P11 was formed row by row: keep its upper triangle
    P[1, 0] = P[0, 1]
    P[2, 0] = P[0, 2]
    P[2, 1] = P[1, 2]


@kernel(inline=True)
def add_process_noise(x, P, q_alpha, dt):
    """``P += Q``: ω a random walk of spectral density ``q_alpha`` over one step, and its
    integral in the row (``ċ = c × ω``), at the prior ``x``."""
    c0, c1, c2 = x[0], x[1], x[2]
    h2 = q_alpha * dt * dt * 0.5
    h3 = q_alpha * dt * dt * dt / 3.0
    # [c×][c×]ᵀ = |c|²I − c cᵀ
    cc = c0 * c0 + c1 * c1 + c2 * c2
    P[0, 0] += h3 * (cc - c0 * c0)
    P[1, 1] += h3 * (cc - c1 * c1)
    P[2, 2] += h3 * (cc - c2 * c2)
    P[0, 1] -= h3 * c0 * c1
    P[0, 2] -= h3 * c0 * c2
    P[1, 2] -= h3 * c1 * c2
    # dt²/2·[c×] in the (c, ω) block and its transpose in (ω, c)
    P[0, 4] -= h2 * c2
    P[4, 0] -= h2 * c2
    P[0, 5] += h2 * c1
    P[5, 0] += h2 * c1
    P[1, 3] += h2 * c2
    P[3, 1] += h2 * c2
    P[1, 5] -= h2 * c0
    P[5, 1] -= h2 * c0
    P[2, 3] -= h2 * c1
    P[3, 2] -= h2 * c1
    P[2, 4] += h2 * c0
    P[4, 2] += h2 * c0
    qw = q_alpha * dt
    P[3, 3] += qw
    P[4, 4] += qw
    P[5, 5] += qw
    P[1, 0] = P[0, 1]  # the noise went into the upper triangle of P11
    P[2, 0] = P[0, 2]
    P[2, 1] = P[1, 2]


@kernel(inline=True)
def row_predict(x, P, M, q_alpha, decay, q_ext, dt):
    """Time update of a row filter with state ``[c, ω]`` or ``[c, ω, a_e]`` (n = 6 or 9).

    ``decay`` = e^{−dt/τ} and ``q_ext`` = σ_e²(1 − decay²) apply to the a_e block only; ``M`` is
    3×9 scratch.
    """
    n = x.shape[0]
    wx, wy, wz = x[3], x[4], x[5]
    phi_p_phi(x, P, M, dt, decay)
    add_process_noise(x, P, q_alpha, dt)
    for i in range(6, n):
        P[i, i] += q_ext
    # the state: exact rotation of c, constant ω, decaying a_e
    K.rotate_row_by_rate(x, wx, wy, wz, dt)
    for i in range(6, n):
        x[i] *= decay


@kernel(inline=True)
def phi_rows(x, D, M, dt, decay):
    """``D ← Φ D`` for any n×m D (the rows: this row filter's state), Φ at the prior ``x``."""
    n, m = x.shape[0], D.shape[1]
    for j0 in range(0, m, 9):  # M holds 9 columns at a time
        j1 = min(m, j0 + 9)
        _phi_c_rows(x, x[3], x[4], x[5], dt, D[:, j0:j1], M, j1 - j0)
        for i in range(3):
            for j in range(j0, j1):
                D[i, j] = M[i, j - j0]
    for i in range(6, n):
        for j in range(m):
            D[i, j] *= decay


@kernel(inline=True)
def budget_predict(x, E, D, X, M, dt, decay, d_mag, d_plat, dq):
    """The error budget's time update (:mod:`.error_budget`): ``E ← Φ E Φᵀ + ΔQ``, ``D ← Φ D Λ``,
    ``X ← Φ X`` (X: cov of this filter's error with the other's, rows this filter's), with Φ at
    the *prior* ``x`` (call before :func:`row_predict`); ``decay`` as there (the a_e rows),
    ``d_mag`` the magnetometer error's decorrelation per sample (D's columns 12..14), ``d_plat``
    the platform acceleration's (9..11; the other errors are constant); ``dq`` the angular
    acceleration's spectral density less the one the filter takes (ΔQ:
    :func:`add_process_noise` of it; 0: none)."""
    n = x.shape[0]
    phi_p_phi(x, E, M, dt, decay)
    if dq != 0.0:
        add_process_noise(x, E, dq, dt)
    phi_rows(x, D, M, dt, decay)
    phi_rows(x, X, M, dt, decay)
    for i in range(n):
        if d_plat != 1.0:  # 1 unless a platform term is on: most runs skip it
            for j in range(B.PLATFORM, B.PLATFORM + 3):
                D[i, j] *= d_plat
        for j in range(B.MAG_ERR, min(B.MAG_ERR + 3, D.shape[1])):
            D[i, j] *= d_mag


def row_jacobian(x, dt, tau=math.inf):
    """Φ of :func:`row_predict`, formed densely (NumPy) — for tests and finite-difference
    checks, never on the hot path."""
    import numpy as np

    n = x.shape[0]
    c, w = x[0:3], x[3:6]
    phi = np.eye(n)
    phi[0:3, 0:3] -= dt * _skew(w)
    phi[0:3, 3:6] = dt * _skew(c)
    if n > 6:
        phi[6:, 6:] *= math.exp(-dt / tau)
    return phi


def _skew(v):
    import numpy as np

    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@kernel
def init_row(x, P, c, var_c, var_w, var_e):
    n = x.shape[0]
    for i in range(n):
        x[i] = 0.0
        for j in range(n):
            P[i, j] = 0.0
    x[0], x[1], x[2] = c[0], c[1], c[2]
    for i in range(3):
        P[i, i] = var_c
        P[3 + i, 3 + i] = var_w
    for i in range(6, n):
        P[i, i] = var_e


@kernel(inline=True)
def orthonormal_rows(c3, c2, c1):
    """Make c2 orthogonal to the unit c3 (Gram–Schmidt) and unit, and set c1 = c2 × c3."""
    d = c2[0] * c3[0] + c2[1] * c3[1] + c2[2] * c3[2]
    c2[0] -= d * c3[0]
    c2[1] -= d * c3[1]
    c2[2] -= d * c3[2]
    K.normalize3(c2)
    K.cross_into(c2, c3, c1)


@kernel
def mag_invariants(mag, c3):
    """The two invariants of the earth field: its dip (angle below the horizon,
    ``asin(m̂·c3)``) and its magnitude."""
    n = K.norm3(mag)
    s = (mag[0] * c3[0] + mag[1] * c3[1] + mag[2] * c3[2]) / n
    return math.asin(min(1.0, max(-1.0, s))), n


@kernel
def set_mag_reference(s, p, mag, c3):
    """Take the field's invariants as the reference, and the bounds of ``m̂·c3 = sin(dip)``
    that keep the dip within its tolerance (asin is monotonic: no asin per sample)."""
    dip, n = mag_invariants(mag, c3)
    s.mag_ref_dip, s.mag_ref_norm, s.has_mag_ref = dip, n, True
    s.mag_ref_sin_lo = math.sin(max(dip - p.mag_dip_tol_rad, -0.5 * math.pi))
    s.mag_ref_sin_hi = math.sin(min(dip + p.mag_dip_tol_rad, 0.5 * math.pi))


@kernel(inline=True)
def mag_disturbed(s, p, mag, c3):
    """The field's dip or magnitude differs from the reference by more than its tolerance."""
    n = K.norm3(mag)
    d = (mag[0] * c3[0] + mag[1] * c3[1] + mag[2] * c3[2]) / n
    return (d < s.mag_ref_sin_lo or d > s.mag_ref_sin_hi
            or abs(n / s.mag_ref_norm - 1.0) > p.mag_norm_tol)


@kernel(inline=True)
def acc_nis(x, P, U, W, z, r, ext):
    """``νᵀ S⁻¹ ν`` of the accelerometer triple ``z = c3 (+ a_e) + v``, v of variance r each,
    against the state the gyro rows 0..2 of the batch left: ``S = H P' Hᵀ + r I`` with
    ``P' = P − Σ_l u_l w_lᵀ`` (the gyro's update, not yet written into P) and H = [I, 0, I]
    (or [I, 0] without a_e). NaN when S is not positive definite."""
    S00 = S01 = S02 = S11 = S12 = S22 = 0.0
    nu0 = z[0] - x[0] - (x[6] if ext else 0.0)
    nu1 = z[1] - x[1] - (x[7] if ext else 0.0)
    nu2 = z[2] - x[2] - (x[8] if ext else 0.0)
    for i in range(3):
        for j in range(i, 3):
            v = P[i, j]
            for m in range(3):
                v -= U[m, i] * W[m, j]
            if ext:
                v += P[i, 6 + j] + P[6 + i, j] + P[6 + i, 6 + j]
                for m in range(3):
                    v -= (U[m, i] * W[m, 6 + j] + U[m, 6 + i] * W[m, j]
                          + U[m, 6 + i] * W[m, 6 + j])
            if i == 0 and j == 0:
                S00 = v + r
            elif i == 0 and j == 1:
                S01 = v
            elif i == 0:
                S02 = v
            elif j == 1:
                S11 = v + r
            elif i == 1:
                S12 = v
            else:
                S22 = v + r
    # S⁻¹ν by cofactors
    c00 = S11 * S22 - S12 * S12
    c01 = S02 * S12 - S01 * S22
    c02 = S01 * S12 - S02 * S11
    det = S00 * c00 + S01 * c01 + S02 * c02
    if not (det > 0.0):
        return math.nan
    c11 = S00 * S22 - S02 * S02
    c12 = S01 * S02 - S00 * S12
    c22 = S00 * S11 - S01 * S01
    q = (nu0 * (c00 * nu0 + c01 * nu1 + c02 * nu2) + nu1 * (c01 * nu0 + c11 * nu1 + c12 * nu2)
         + nu2 * (c02 * nu0 + c12 * nu1 + c22 * nu2))
    return q / det


# ---------------------------------------------------------------------------------------------
# The cascade KF1 (tilt) → KF2 (heading)

def _budget_vars(n_tilt: int) -> tuple[Var, ...]:
    """The error budget's matrices (:mod:`.error_budget`), KF1's for its n_tilt states."""
    return (
        Var("E_tilt", (n_tilt, n_tilt), "KF1: the covariance of the error the sensors' "
            "unmodelled errors cause (error_budget); the estimate's covariance is P_tilt + E_tilt"),
        Var("D_tilt", (n_tilt, B.MAG_ERR), "KF1: the error's covariance with the sensors' "
            "errors (gyro bias 0..2, gyro scale factor 3..5, accelerometer bias 6..8, the "
            "platform's sustained acceleration 9..11; error_budget)"),
        Var("E_head", (6, 6), "KF2: as E_tilt, with the tilt's error seen through the "
            "magnetometer's tilt compensation; the covariance is P_head + E_head"),
        Var("D_head", (6, B.NP), "KF2: as D_tilt, and the magnetometer's row-2 error 12..14, "
            "its delay 15"),
        Var("X_th", (n_tilt, 6), "cov(KF1's error, KF2's): how the tilt's error reaches the "
            "heading (error_budget)"),
    )


STATE = (
    Var("x_tilt", 6, "KF1 state [c3 (row 3 of C: gravity direction, body), ω (rad/s)]"),
    Var("P_tilt", (6, 6), "KF1 covariance (c3 block 0:3, ω block 3:6)"),
    Var("x_head", 6, "KF2 state [c2 (row 2 of C: east, body), ω (rad/s)]"),
    Var("P_head", (6, 6), "KF2 covariance (c2 block 0:3, ω block 3:6)"),
    Var("mag_ref_dip", (), "dip of the reference field (rad), taken at start"),
    Var("mag_ref_norm", (), "magnitude of the reference field (magnetometer units)"),
    Var("has_mag_ref", (), "a magnetometer reference has been taken", "?"),
    Var("acc_norm_dev_lp", (), "low-passed (‖a/g‖ − 1)², the adaptive accelerometer variance "
        "term"),
    Var("acc_nis", (), "normalised innovation squared of the last accelerometer triple (NaN "
        "while acc_nis_gate is 0: computed only for a gate; inf gates nothing), "
        "νᵀS⁻¹ν (χ² of 3 degrees of freedom when the model holds)"),
    Var("mag_ref_sin_lo", (), "sin of the smallest dip taken as undisturbed", public=False),
    Var("mag_ref_sin_hi", (), "sin of the largest", public=False),
    Var("dt_prev", (), "the interval the factors below are for (s)", public=False),
    Var("ext_decay", (), "e^(−dt/ext_acc_tau_s)", public=False),
    Var("plat_decay", (), "e^(−dt/budget_platform_acc_tau_s) (1: no platform term)",
        public=False),
    Var("adapt_alpha", (), "1 − e^(−dt/acc_adaptive_tau_s)", public=False),
    Var("r_scale", (), "1/(dt·noise_rate_hz): the measurement variances' factor at this dt",
        public=False),
    *_budget_vars(6),
)
#: ekf_dcm_ext: KF1 with the external-acceleration states
STATE_EXT = (
    Var("x_tilt", 9, "KF1 state [c3 (row 3 of C: gravity direction, body), ω (rad/s), a_e "
        "(external acceleration, g)]"),
    Var("P_tilt", (9, 9), "KF1 covariance (c3 block 0:3, ω block 3:6, a_e block 6:9)"),
    *(v for v in STATE[2:] if v.name not in ("E_tilt", "D_tilt", "E_head", "D_head", "X_th")),
    *_budget_vars(9),
    Var("Ds_tilt", (9, 3 * B.NS), "KF1: the error's covariance with the platform's "
        "acceleration's shaping states (per axis [u, a]: budget_ext_acc_g; error_budget)"),
    Var("Ds_head", (6, 3 * B.NS), "KF2: its error's covariance with the same states"),
    Var("shape_F", (2, 2), "their transition over dt", public=False),
    Var("shape_Q", (2, 2), "their process noise over dt", public=False),
)
WORK = (
    Var("M", (3, 9), "rows 0..2 of Φ·P during the time update"),
    Var("U_tilt", (6, 9), "KF1: P·h of each scalar measurement of a sample "
        "(kernels.gain_unit)"),
    Var("W_tilt", (6, 9), "KF1: P·h / s of each"),
    Var("U_head", (6, 6), "KF2: P·h of each scalar measurement of a sample"),
    Var("W_head", (6, 6), "KF2: P·h / s of each"),
    Var("z", 3, "a measured row of C"),
    Var("c1", 3, "row 1 of C (north, body)"),
    Var("c2", 3, "row 2 of C at init"),
    Var("V", (5, B.NP), "error_budget scratch"),
    Var("g_delay", 3, "error_budget: row 2's change per second of delay, −c2 × ω"),
    Var("Gam", (3, 3), "error_budget: the measured row 2's change per tilt error"),
)
DERIVED = (
    Derived("r_gyr", lambda p: p.gyro_noise_rad_s**2, "gyro variance (rad/s)²"),
    Derived("r_acc", lambda p: p.acc_noise_g**2, "accelerometer variance (g²)"),
    Derived("r_acc_dyn", lambda p: p.acc_dynamic_noise_g**2,
            "accelerometer variance while acceleration is detected (g²)"),
    Derived("r_mag", lambda p: p.mag_noise**2, "variance of the magnetometer's row 2"),
    Derived("r_mag_dist", lambda p: p.mag_disturbed_noise**2,
            "that variance while the field looks disturbed"),
    Derived("mag_dip_tol_rad", lambda p: math.radians(p.mag_dip_tol_deg), "dip tolerance (rad)"),
    Derived("var_tilt0", lambda p: p.init_tilt_std**2, "initial variance of row 3"),
    Derived("var_head0", lambda p: p.init_heading_std**2, "initial variance of row 2"),
    Derived("var_bud_gb", lambda p: p.budget_gyro_bias_rad_s**2, "gyro bias variance"),
    Derived("var_bud_gn", lambda p: 0.5 * p.budget_gyro_noise_rad_s_rthz**2,
            "the gyro's noise variance per sample times dt ((rad/s)²·s: density² over f/2)"),
    Derived("var_bud_an", lambda p: 0.5 * getattr(p, "budget_acc_noise_g_rthz", 0.0)**2,
            "the accelerometer's, likewise (g²·s; ekf_dcm_ext only)"),
    Derived("var_bud_mn", lambda p: p.budget_mag_noise_gauss**2,
            "the magnetometer's noise variance per sample (gauss²)"),
    Derived("bud_dq", lambda p: (p.budget_ang_acc_psd - p.ang_acc_psd
                                 if p.budget_ang_acc_psd >= 0.0 else 0.0),
            "the motion's white angular acceleration less the filter's ((rad/s²)²/Hz)"),
    Derived("var_bud_pa", lambda p: p.budget_platform_acc_g**2,
            "the platform's sustained acceleration's variance per axis (g²)"),
    Derived("var_bud_gs", lambda p: p.budget_gyro_scale**2, "gyro scale-factor variance"),
    Derived("var_bud_ab", lambda p: p.budget_acc_bias_g**2, "accelerometer bias variance"),
    Derived("var_bud_me", lambda p: p.budget_mag_err**2, "magnetometer row-2 error variance"),
    Derived("var_bud_md", lambda p: p.budget_mag_delay_s**2 / 3.0,
            "mean square of a delay uniform on [0, budget_mag_delay_s] (s²)"),
    Derived("has_budget", lambda p: float(any(getattr(p, f, 0.0) for f in B.SIGMAS)
                                          or p.budget_ang_acc_psd >= 0.0
                                          or getattr(p, "budget_ext_acc_g", -1.0) >= 0.0),
            "1 when any error_budget term is set"),
)
DERIVED_EXT = (
    *DERIVED,
    Derived("var_ext", lambda p: p.ext_acc_std_g**2,
            "stationary variance of the external acceleration (g²)"),
    Derived("bud_ea_on", lambda p: float(p.budget_ext_acc_g >= 0.0),
            "1 when the claim takes the platform's zero-DC acceleration (error_budget)"),
    Derived("var_bud_ea", lambda p: max(p.budget_ext_acc_g, 0.0)**2,
            "its variance per axis (g²)"),
    Derived("bud_ea_w0", lambda p: 2.0 * math.pi * p.budget_ext_acc_hz,
            "its spectrum's peak (rad/s)"),
)


def make_cascade(ext: bool, gain_triple=K.gain_triple, downdate=K.downdate):
    """``(init, update)`` of the cascade, KF1 with (``ext``) or without the external-
    acceleration states, on the measurement update ``gain_triple``/``downdate`` (of
    :mod:`.kernels`; :mod:`.joseph` has the reference)."""

    @kernel
    def init(s, p, w, q, acc_mean, mag_mean, has_mag):
        x1, x2 = s.x_tilt, s.x_head
        c1, c2, c3 = w.c1, w.c2, w.z
        K.rows_from_quat(q, c1, c2, c3)
        init_row(x1, s.P_tilt, c3, p.var_tilt0, p.r_gyr, p.var_ext if ext else 0.0)
        init_row(x2, s.P_head, c2, p.var_head0 if has_mag else 1.0, p.r_gyr, 0.0)
        s.E_tilt[:] = 0.0
        if ext and p.bud_ea_on > 0.0:
            B.shaping_init(s.E_tilt, s.Ds_tilt, s.Ds_head, 6, p.var_bud_ea, p.var_ext)
        s.D_tilt[:] = 0.0
        s.E_head[:] = 0.0
        s.D_head[:] = 0.0
        s.X_th[:] = 0.0
        s.has_mag_ref = False
        s.acc_norm_dev_lp = 0.0
        s.acc_nis = 0.0
        s.dt_prev = 0.0
        s.r_scale = 1.0
        if has_mag:
            # the reference against the gravity seen at rest, not through q (which may be given,
            # and wrong: every later field would then look disturbed)
            for i in range(3):
                c1[i] = -acc_mean[i]
            if K.normalize3(c1) > 0.0:
                set_mag_reference(s, p, mag_mean, c1)
        K.copy_into(s.q, q)

    @kernel(inline=True)
    def fuse_rate(x, P, U, W, gyr, r_gyr):
        """The gyro measures ω directly: three unit-H measurements, 0..2 of the batch."""
        gain_triple(x, P, U, W, 0, 3, -1, gyr[0], gyr[1], gyr[2], r_gyr)

    # tilt and heading are called once a sample: inlined into update at the IR level they saved
    # nothing at run time, but numba copies a callee's whole IR at every inline site (block by
    # block, each copy taking the scope's every variable), which took half of each cascade's
    # cold compile (docs/performance.md)
    @kernel
    def tilt(s, p, w, gyr, acc, dt):
        """KF1: row 3 from the gyro and the accelerometer (``−f/g = c3 (+ a_e)``)."""
        x1, P1, U, W, z = s.x_tilt, s.P_tilt, w.U_tilt, w.W_tilt, w.z
        flags = 0
        if dt != s.dt_prev:  # the same dt sample after sample: two exp() saved
            s.dt_prev = dt
            s.ext_decay = math.exp(-dt / p.ext_acc_tau_s) if ext else 1.0
            s.plat_decay = (math.exp(-dt / p.budget_platform_acc_tau_s)
                            if p.var_bud_pa > 0.0 else 1.0)
            s.adapt_alpha = K.lowpass_alpha(dt, p.acc_adaptive_tau_s)
            s.r_scale = 1.0 / (dt * p.noise_rate_hz) if p.noise_rate_hz > 0.0 else 1.0
            if ext and p.bud_ea_on > 0.0:
                B.shaping_transition(s.shape_F, s.shape_Q, p.bud_ea_w0, p.var_bud_ea, dt)
        rs = s.r_scale  # white sensor noise: its per-sample variance scales as 1/dt
        decay = s.ext_decay
        q_ext = p.var_ext * (1.0 - decay * decay) if ext else 0.0
        budget = p.has_budget > 0.0
        if budget:
            budget_predict(x1, s.E_tilt, s.D_tilt, s.X_th, w.M, dt, decay, 1.0, s.plat_decay,
                           p.bud_dq)
        # the claim's platform acceleration (on implies the budget on). ekf_dcm has no such
        # states: every branch on them tests the constant ext first, which numba prunes
        shaping = ext and p.bud_ea_on > 0.0
        if ext and shaping:
            phi_rows(x1, s.Ds_tilt, w.M, dt, decay)
            B.shaping_predict(s.E_tilt, s.Ds_tilt, s.X_th, s.Ds_head, s.shape_F, s.shape_Q,
                              6, decay, p.bud_ea_w0, p.var_bud_ea, q_ext)
        row_predict(x1, P1, w.M, p.ang_acc_psd, decay, q_ext, dt)
        fuse_rate(x1, P1, U, W, gyr, rs * p.r_gyr)
        if budget:
            dr = B.noise_excess(p.var_bud_gn, dt, rs * p.r_gyr)
            B.budget_gyro(s.E_tilt, s.D_tilt, w.V, W, gyr, p.var_bud_gb, p.var_bud_gs, s.X_th,
                          s.D_head, dr)
        if ext and shaping:
            for t in range(3):
                B.shaping_gain(s.Ds_tilt, W[t], 3 + t, -1)
        m = 3
        g = p.gravity_m_s2
        z[0], z[1], z[2] = -acc[0] / g, -acc[1] / g, -acc[2] / g
        nz2 = z[0] * z[0] + z[1] * z[1] + z[2] * z[2]
        if nz2 > 0.0:
            # external acceleration of magnitude A changes ‖a/g‖ by about A·cos(angle), so the
            # squared norm deviation estimates the per-axis variance of that acceleration;
            # its low-pass keeps the estimate when A happens to be orthogonal to gravity.
            e2 = (math.sqrt(nz2) - 1.0) ** 2
            lp = s.acc_norm_dev_lp
            lp += s.adapt_alpha * (e2 - lp)
            s.acc_norm_dev_lp = lp
            r_acc = rs * p.r_acc + p.acc_adaptive_gain * max(e2, lp)
            if abs(nz2 - 1.0) > p.acc_threshold:
                r_acc = p.r_acc_dyn
                flags |= K.F_ACC_DISTURBED
            innov_sq = 0.0
            for i in range(3):
                innov = z[i] - x1[i] - x1[6 + i] if ext else z[i] - x1[i]
                innov_sq += innov * innov
            s.acc_innov_sq = innov_sq
            # the NIS only when a gate wants it (it costs ~15 % of ekf_dcm_ext's update);
            # inf gates nothing but keeps it for the consistency checks
            nis = acc_nis(x1, P1, U, W, z, r_acc, ext) if p.acc_nis_gate > 0.0 else math.nan
            s.acc_nis = nis
            if nis > p.acc_nis_gate:
                # gated: the gyro alone this sample (P grows until a triple fits again)
                flags |= K.F_ACC_REJECTED
            else:
                gain_triple(x1, P1, U, W, 3, 0, 6 if ext else -1, z[0], z[1], z[2], r_acc)
                m = 6
                if budget:
                    dr = B.noise_excess(p.var_bud_an, dt, r_acc)
                    B.budget_acc(s.E_tilt, s.D_tilt, w.V, W, 6 if ext else -1, p.var_bud_ab,
                                 p.var_bud_pa, s.X_th, s.D_head, dr)
                if ext and shaping:
                    for t in range(3):
                        B.shaping_gain(s.Ds_tilt, W[3 + t], t, 6 + t)
        else:
            flags |= K.F_ACC_REJECTED
        downdate(P1, U, W, m)
        K.normalize3(x1[0:3])
        if budget:
            B.budget_project(s.E_tilt, s.D_tilt, s.X_th, x1[0:3])
        if ext and shaping:
            B.shaping_project(s.Ds_tilt, x1[0:3])
        return flags

    @kernel
    def heading(s, p, w, gyr, mag, use_mag, dt):
        """KF2: row 2 from the gyro and the tilt-compensated magnetometer."""
        x2, P2, U, W, z, c1 = s.x_head, s.P_head, w.U_head, w.W_head, w.z, w.c1
        budget = p.has_budget > 0.0
        if budget:
            # a body-fixed field error, seen in the earth frame, decorrelates as the body turns
            md = 1.0
            if p.budget_mag_err_angle_rad > 0.0:
                md = math.exp(-dt * K.norm3(gyr) / p.budget_mag_err_angle_rad)
            # s.plat_decay: set by tilt(), which runs first
            budget_predict(x2, s.E_head, s.D_head, s.X_th.T, w.M, dt, 1.0, md, s.plat_decay,
                           p.bud_dq)
        shaping = ext and p.bud_ea_on > 0.0
        if ext and shaping:
            phi_rows(x2, s.Ds_head, w.M, dt, 1.0)
        row_predict(x2, P2, w.M, p.ang_acc_psd, 1.0, 0.0, dt)
        rs = s.r_scale  # set by tilt(), which runs first
        fuse_rate(x2, P2, U, W, gyr, rs * p.r_gyr)
        if budget:
            dr = B.noise_excess(p.var_bud_gn, dt, rs * p.r_gyr)
            B.budget_gyro(s.E_head, s.D_head, w.V, W, gyr, p.var_bud_gb, p.var_bud_gs,
                          s.X_th.T, s.D_tilt, dr)
        if ext and shaping:
            for t in range(3):
                B.shaping_gain(s.Ds_head, W[t], 3 + t, -1)
        c3 = s.x_tilt[0:3]
        nh = K.north_row(mag, c3, c1) if use_mag else 0.0
        if not nh > 1e-9:
            downdate(P2, U, W, 3)
            return K.F_NO_MAG
        flags = 0
        if not s.has_mag_ref:
            set_mag_reference(s, p, mag, c3)
        r_mag = p.r_mag
        if mag_disturbed(s, p, mag, c3):
            r_mag = p.r_mag_dist
            flags |= K.F_MAG_DISTURBED
        K.cross_into(c3, c1, z)  # measured row 2 = c3 × c1
        innov_sq = 0.0
        for i in range(3):
            innov_sq += (z[i] - x2[i]) ** 2
        s.mag_innov_sq = innov_sq
        gain_triple(x2, P2, U, W, 3, 0, -1, z[0], z[1], z[2], r_mag)
        if budget:
            K.cross_into(x2, gyr, w.g_delay)  # the row's rate is c2 × ω: delay δ costs −δ·that
            for i in range(3):
                w.g_delay[i] = -w.g_delay[i]
            B.budget_gamma(w.Gam, mag, z, nh)
            # the field's noise moves the measured row by itself over the horizontal norm
            dr = B.noise_excess(p.var_bud_mn / (nh * nh), 1.0, r_mag)
            B.budget_mag(s.E_head, s.D_head, w.V, W, p.var_bud_me, w.g_delay, p.var_bud_md,
                         s.X_th.T, s.P_tilt, s.E_tilt, s.D_tilt, w.Gam, dr)
        if ext and shaping:
            B.shaping_mag(s.Ds_head, s.Ds_tilt, W, w.Gam, w.V[0, :B.NS * 3])
        downdate(P2, U, W, 6)
        return flags

    @kernel
    def update(s, p, w, gyr, acc, mag, use_mag, dt):
        flags = tilt(s, p, w, gyr, acc, dt)
        flags |= heading(s, p, w, gyr, mag, use_mag, dt)
        c3, c2, c1 = s.x_tilt[0:3], s.x_head[0:3], w.c1
        orthonormal_rows(c3, c2, c1)
        if p.has_budget > 0.0:
            B.budget_project(s.E_head, s.D_head, s.X_th.T, c3)
            B.budget_project(s.E_head, s.D_head, s.X_th.T, c2)
            if ext and p.bud_ea_on > 0.0:
                B.shaping_project(s.Ds_head, c3)
                B.shaping_project(s.Ds_head, c2)
        K.quat_from_rows(c1, c2, c3, s.q)
        return flags

    return init, update
