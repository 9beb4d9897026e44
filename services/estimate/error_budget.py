"""The error a row filter does not model, carried beside its covariance (a *consider*
covariance analysis, Bar-Shalom & Li §9; Schmidt's "consider" filter without its gain).

A row filter (:mod:`.dcm_rows`) takes its sensors as unbiased. Real ones are not: the gyro has a
residual bias and a scale-factor error, the accelerometer a bias, the tilt-compensated
magnetometer an error that moves with the body (hard/soft-iron residuals). Each such error ``p``
(ten numbers per filter) is modelled here as a stationary random vector of
known variance ``σ²`` (the sensor's datasheet, not a fit), constant or decorrelating, that is
never estimated. The filter's gains and state stay exactly what they were; what changes is what
it reports. Its estimation error is then ``x̃ = x̃_noise + x̃_p``, and

- ``P`` (the filter's own) is the covariance of ``x̃_noise`` (its gains are optimal for its
  model, so its P is right for that part);
- ``E`` (n×n) is the rest: ``cov(x̃) = P + E``;
- ``D`` (n×10) is ``cov(x̃, p)``, which carries the errors' effect from sample to sample.

With ``Φ`` the filter's transition and, per scalar measurement, its gain ``w`` (the batch row of
:mod:`.kalman`), its row ``h`` and the error's row ``g`` (``z = hᵀx + gᵀp + v``):

- time update: ``E ← Φ E Φᵀ``, ``D ← Φ D Λ`` (Λ: each source's decorrelation per sample;
  :func:`.dcm_rows.budget_predict`, on the row filter's own Φ);
- measurement: ``A = I − w hᵀ``, ``D ← A D − w gᵀ Σ``, and
  ``E ← A E Aᵀ + (gᵀΣg) w wᵀ − A d wᵀ − w dᵀ Aᵀ`` with ``d = D g`` (before the update): with
  ``u = E h`` a rank-two update, ``E − w (u + d)ᵀ − (u + d) wᵀ + (hᵀu + gᵀΣg + 2 hᵀd) w wᵀ``.

Both are exact for the linearised filter; the test checks them against the augmented covariance
formed densely. Columns of ``D``: 0..2 the gyro bias, 3..5 the gyro scale factor, 6..8 the
accelerometer bias (KF1) or the magnetometer's row-2 error (KF2), 9 the magnetometer's delay
(KF2: a field ``δ`` late gives row 2 as it was, ``c2 − δ·(c2 × ω)``).
"""

from __future__ import annotations

from .jit import kernel

#: the parameters (of the DCM cascades) that size the budget's errors: all 0, no budget
SIGMAS = ("budget_gyro_bias_rad_s", "budget_gyro_scale", "budget_acc_bias_g", "budget_mag_err",
          "budget_mag_delay_s")
#: every parameter of the budget: they change the covariance the filter reports and nothing it
#: estimates
FIELDS = (*SIGMAS, "budget_mag_err_angle_rad")


def sigmas_of(params_cls) -> tuple[str, ...]:
    """The budget's σ fields a variant's ``Params`` has (none: the variant has no budget)."""
    return tuple(f for f in SIGMAS if f in params_cls.model_fields)

#: the columns of D per source
GYRO_BIAS, GYRO_SCALE, MEAS, DELAY = 0, 3, 6, 9
#: the number of columns of D
NP = 10


@kernel(inline=True)
def budget_scalar(E, D, V, w, i, j, c0, g0, var0, c1, g1, var1):
    """One scalar measurement, ``h = e_i`` (+ ``e_j`` when j ≥ 0), gain ``w``, biased by
    ``g0·p[c0] + g1·p[c1]`` (c1 < 0: one source) of variances ``var0``, ``var1``. ``V`` is
    2×n scratch."""
    n = E.shape[0]
    u, d = V[0], V[1]
    for a in range(n):
        ua = E[i, a] + (E[j, a] if j >= 0 else 0.0)
        da = g0 * D[a, c0] + (g1 * D[a, c1] if c1 >= 0 else 0.0)
        u[a] = ua + da
        d[a] = da
    hu = u[i] - d[i] + ((u[j] - d[j]) if j >= 0 else 0.0)  # hᵀ E h
    hd = d[i] + (d[j] if j >= 0 else 0.0)
    gsg = g0 * g0 * var0 + (g1 * g1 * var1 if c1 >= 0 else 0.0)
    f = hu + gsg + 2.0 * hd
    for a in range(n):
        wa, ua = w[a], u[a]
        for b in range(a, n):
            v = E[a, b] - wa * u[b] - ua * w[b] + f * wa * w[b]
            E[a, b] = v
            E[b, a] = v
    for c in range(NP):
        t = D[i, c] + (D[j, c] if j >= 0 else 0.0)
        if c == c0:
            t += g0 * var0
        if c == c1:
            t += g1 * var1
        if t != 0.0:
            for a in range(n):
                D[a, c] -= w[a] * t


@kernel(inline=True)
def budget_gyro(E, D, V, W, gyr, var_bias, var_scale):
    """The batch's gyro rows 0..2 (``h = e_{3+t}``): each axis biased by its bias and by its
    scale factor times the rate."""
    for t in range(3):
        budget_scalar(E, D, V, W[t], 3 + t, -1, GYRO_BIAS + t, 1.0, var_bias,
                      GYRO_SCALE + t, gyr[t], var_scale)


@kernel(inline=True)
def budget_meas(E, D, V, W, j, var_meas, g_delay, var_delay):
    """The batch's rows 3..5, a measured row of C (``h = e_t`` + ``e_{j+t}`` when j ≥ 0), each
    component with its error (columns 6..8) and ``g_delay[t]`` times the delay (column 9;
    ``var_delay`` 0: none)."""
    for t in range(3):
        budget_scalar(E, D, V, W[3 + t], t, (j + t) if j >= 0 else -1, MEAS + t, 1.0,
                      var_meas, DELAY if var_delay > 0.0 else -1, g_delay[t], var_delay)


@kernel(inline=True)
def _project_rows(Y, m, u):
    for b in range(m):
        d = u[0] * Y[0, b] + u[1] * Y[1, b] + u[2] * Y[2, b]
        Y[0, b] -= d * u[0]
        Y[1, b] -= d * u[1]
        Y[2, b] -= d * u[2]


@kernel(inline=True)
def budget_project(E, D, u):
    """The filter replaced its row by its component normal to the unit ``u`` (KF2's row 2 made
    orthogonal to row 3 and unit: u = c3, then c2): the error the sensors' errors caused loses
    its component along u too, ``x̃_p ← J x̃_p`` with J = I − u uᵀ on the row, so ``E ← J E Jᵀ``
    and ``D ← J D``. (The filter's own P keeps that component: P + E stays its claim for the
    noise it models, plus this.)"""
    n = E.shape[0]
    _project_rows(E, n, u)
    _project_rows(D, NP, u)
    for a in range(n):
        d = u[0] * E[a, 0] + u[1] * E[a, 1] + u[2] * E[a, 2]
        E[a, 0] -= d * u[0]
        E[a, 1] -= d * u[1]
        E[a, 2] -= d * u[2]
