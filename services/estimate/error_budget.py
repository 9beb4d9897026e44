"""The error a row filter does not model, carried beside its covariance (a *consider*
covariance analysis, Bar-Shalom & Li §9; Schmidt's "consider" filter without its gain).

A row filter (:mod:`.dcm_rows`) takes its sensors as unbiased. Real ones are not: the gyro has a
residual bias and a scale-factor error, the accelerometer a bias, the tilt-compensated
magnetometer an error that moves with the body (hard/soft-iron residuals); and the platform may
accelerate for longer than the a_e states' correlation time (a vehicle's seconds of braking).
These errors, ``p`` (16 numbers, one vector for both filters), are modelled here as a stationary
random vector of known variance ``σ²`` (the sensor's or the platform's datasheet, not a fit),
constant or decorrelating, that is never estimated. The filter's gains and state stay exactly
what they were; what changes is what it reports. Its estimation error is then
``x̃ = x̃_noise + x̃_p``, and

- ``P`` (the filter's own) is the covariance of ``x̃_noise`` (its gains are optimal for its
  model, so its P is right for that part);
- ``E`` (n×n) is the rest: ``cov(x̃) = P + E``;
- ``D`` (n×16; KF1's n×12, the magnetometer never reaching it) is ``cov(x̃, p)``, which
  carries the errors' effect from sample to sample.

With ``Φ`` the filter's transition and, per scalar measurement, its gain ``w`` (the batch row of
:mod:`.kalman`), its row ``h`` and the error's row ``g`` (``z = hᵀx + gᵀp + v``):

- time update: ``E ← Φ E Φᵀ``, ``D ← Φ D Λ`` (Λ: each source's decorrelation per sample;
  :func:`.dcm_rows.budget_predict`, on the row filter's own Φ);
- measurement: ``A = I − w hᵀ``, ``D ← A D − w gᵀ Σ``, and
  ``E ← A E Aᵀ + (gᵀΣg) w wᵀ − A d wᵀ − w dᵀ Aᵀ`` with ``d = D g`` (before the update): with
  ``u = E h`` a rank-two update, ``E − w (u + d)ᵀ − (u + d) wᵀ + (hᵀu + gᵀΣg + 2 hᵀd) w wᵀ``.

**The sensors' noise.** The filter fuses its gyro and accelerometer with variances that are
tunings (``gyro_noise_rad_s``, ``acc_noise_g`` and the adaptive term stand for more than the
sensor's white noise), so its ``P`` is that of noise it does not meet. Given the datasheet's
noise densities (``budget_*_noise_*_rthz``; per sample, density² × f/2), each scalar update also
adds ``(r_sensor − r_fused) w wᵀ`` to ``E``: then ``P + E`` is the covariance of this filter's
gains against the sensor's noise (``Δ = cov − P`` goes through ``A Δ Aᵀ`` and the time update as
``E`` does, since the process noise is the same in both). ``E`` may then be negative; ``P + E``
is not. The accelerometer's density only where a_e states carry the external acceleration
(``ekf_dcm_ext``): without them the accelerometer's variance is the model of that
acceleration, not noise. The magnetometer's noise (``budget_mag_noise_gauss``, per sample:
a magnetometer's datasheet gives its RMS at its output rate) moves the measured row 2 by
itself over the field's horizontal norm, and takes the place of ``mag_noise``, a tuning that
stands for the field's errors too (those are ``budget_mag_err``'s). Left out as the rest is:
the two filters' common gyro noise.

**The motion.** The row filters model ω as a random walk of spectral density ``ang_acc_psd``,
a tuning so large that ω follows the gyro within a sample; the part of that walk the gyro does
not remove, ``(1 − k)`` of it, then integrates into the row as if the body's angular velocity
jumped at random every sample. A rigid body's does not: its angular acceleration is bounded,
so ω̂'s lag behind the gyro is a bias of ``(1 − k)/k·Δω`` that does not accumulate (the row's
error it leaves is that lag times dt). ``budget_ang_acc_psd`` is the white part the claim
takes instead, 0 for such a body: the time update adds ``ΔQ`` (:func:`.dcm_rows.add_process_noise`
of the difference) to ``E``, so ``P + E`` is the covariance under that process noise.

**The cascade.** KF2's measured row 2 is computed from KF1's estimated tilt: with the tilt's
error ``x̃1`` it is off by ``Γ·x̃1[0:3]`` too (:func:`budget_gamma`; a tilt error about north
turns the heading by tan(dip) times it). So ``X = cov(x̃1, x̃2)`` (n1×6) is carried, and KF2's
magnetometer rows take ``x̃1`` as a further consider vector, of covariance ``P1 + E1`` (KF1's
whole error: its noise part is an error KF2 does not model either), ``D1`` with p and ``Xᵀ``
with KF2's error (:func:`budget_mag`); each filter's other updates move X as
:func:`budget_cross` says. Left out: the two filters fuse the same gyro sample and model the
same angular acceleration, which correlates their noise parts; at first order that couples the
tilt about an axis with the rotation about the same axis, not with the heading, which is about
the vertical. The orthonormalisation's use of ĉ3 moves row 2 along c3 only, not the heading.

All of it is exact for the linearised filter; the tests check each kernel against the joint
covariance formed densely, and a whole run against finite differences. Columns of ``D``: 0..2
the gyro bias, 3..5 the gyro scale factor, 6..8 the accelerometer bias, 9..11 the platform's
sustained acceleration (body axes, g; a Gauss–Markov process of correlation time
``budget_platform_acc_tau_s``, which the accelerometer sees as it sees its bias), 12..14 the
magnetometer's row-2 error, 15 its delay (a field ``δ`` late gives row 2 as it was,
``c2 − δ·(c2 × ω)``).
"""

from __future__ import annotations

import math

from .jit import kernel

#: the parameters (of the DCM cascades) that size the budget's errors: all 0, no budget
SIGMAS = ("budget_gyro_bias_rad_s", "budget_gyro_scale", "budget_acc_bias_g", "budget_mag_err",
          "budget_mag_delay_s", "budget_gyro_noise_rad_s_rthz", "budget_acc_noise_g_rthz",
          "budget_mag_noise_gauss", "budget_platform_acc_g")
#: the motion's statistics the budget takes in place of the filter's tunings: negative = the
#: filter's own (off)
MOTION = ("budget_ang_acc_psd", "budget_ext_acc_g")
#: every parameter of the budget: they change the covariance the filter reports and nothing it
#: estimates
FIELDS = (*SIGMAS, *MOTION, "budget_mag_err_angle_rad", "budget_platform_acc_tau_s",
          "budget_ext_acc_hz")


def fields_of(params_cls) -> tuple[str, ...]:
    """The budget's fields a variant's ``Params`` has (none: it has no budget)."""
    return tuple(f for f in FIELDS if f in params_cls.model_fields)


def off(params_cls) -> dict[str, float]:
    """Those fields' values that turn the budget off."""
    return {f: (-1.0 if f in MOTION else 0.0) for f in fields_of(params_cls)
            if f in SIGMAS or f in MOTION}

#: the columns of D per source: one vector p of every source, so that both filters' D are
#: covariances with the same p (the tilt's error reaches the heading, and with it KF1's sources)
GYRO_BIAS, GYRO_SCALE, ACC_BIAS, PLATFORM, MAG_ERR, DELAY = 0, 3, 6, 9, 12, 15
#: the number of columns of D: KF2's; KF1's stops before the magnetometer's (MAG_ERR)
NP = 16


@kernel(inline=True)
def budget_scalar(E, D, V, w, i, j, c0, g0, var0, c1, g1, var1, coupled, s_x):
    """One scalar measurement, ``h = e_i`` (+ ``e_j`` when j ≥ 0), gain ``w``, biased by
    ``g0·p[c0] + g1·p[c1]`` (c1 < 0: one source) of variances ``var0``, ``var1``. ``V`` is
    4×NP scratch. ``coupled``: the error has a further term (the other filter's error, seen
    through this measurement), whose covariance with this filter's error is ``V[2]``, with p
    ``V[3]``, and whose variance (with its covariance with the sources, twice) is ``s_x``."""
    n = E.shape[0]
    u, d = V[0], V[1]
    for a in range(n):
        ua = E[i, a] + (E[j, a] if j >= 0 else 0.0)
        da = g0 * D[a, c0] + (g1 * D[a, c1] if c1 >= 0 else 0.0)
        if coupled:
            da += V[2, a]
        u[a] = ua + da
        d[a] = da
    hu = u[i] - d[i] + ((u[j] - d[j]) if j >= 0 else 0.0)  # hᵀ E h
    hd = d[i] + (d[j] if j >= 0 else 0.0)
    gsg = g0 * g0 * var0 + (g1 * g1 * var1 if c1 >= 0 else 0.0) + s_x
    f = hu + gsg + 2.0 * hd
    for a in range(n):
        wa, ua = w[a], u[a]
        for b in range(a, n):
            v = E[a, b] - wa * u[b] - ua * w[b] + f * wa * w[b]
            E[a, b] = v
            E[b, a] = v
    for c in range(D.shape[1]):
        t = D[i, c] + (D[j, c] if j >= 0 else 0.0)
        if c == c0:
            t += g0 * var0
        if c == c1:
            t += g1 * var1
        if coupled:
            t += V[3, c]
        if t != 0.0:
            for a in range(n):
                D[a, c] -= w[a] * t


@kernel(inline=True)
def budget_cross(X, w, i, j, c):
    """``X = cov(x̃, y)``, this filter's error with the other filter's ``y``, through one of this
    filter's scalar updates (``h = e_i`` (+ ``e_j``), gain ``w``) whose error has covariance
    ``c`` with y: ``x̃ ← (I − w hᵀ) x̃ − w e``, so ``X ← (I − w hᵀ) X − w cᵀ``."""
    for b in range(X.shape[1]):
        t = X[i, b] + (X[j, b] if j >= 0 else 0.0) + c[b]
        if t != 0.0:
            for a in range(X.shape[0]):
                X[a, b] -= w[a] * t


@kernel(inline=True)
def _d_g(out, D, c0, g0, c1, g1):
    """``out = D g``: the covariance of the error ``g0·p[c0] + g1·p[c1]`` with D's rows."""
    for a in range(D.shape[0]):
        out[a] = g0 * D[a, c0] + (g1 * D[a, c1] if c1 >= 0 else 0.0)


@kernel(inline=True)
def noise_excess(var_density, dt, r_fused):
    """The sensor's noise variance per sample (``var_density / dt``, ``var_density`` the
    density² over 2; a variance per sample with dt = 1) less the ``r_fused`` the filter took:
    the ``dr`` of :func:`budget_gyro`; 0 when none is given (the filter's own taken as true)."""
    return var_density / dt - r_fused if var_density > 0.0 else 0.0


@kernel(inline=True)
def budget_gyro(E, D, V, W, gyr, var_bias, var_scale, X, D_other, dr):
    """The batch's gyro rows 0..2 (``h = e_{3+t}``): each axis biased by its bias and by its
    scale factor times the rate. ``X``: cov(this filter's error, the other's), whose D is
    ``D_other`` (the same gyro errors reach both). ``dr``: the sensor's noise variance less
    the one the filter fused it with (0: the filter's own taken as true)."""
    for t in range(3):
        _d_g(V[4], D_other, GYRO_BIAS + t, 1.0, GYRO_SCALE + t, gyr[t])
        budget_cross(X, W[t], 3 + t, -1, V[4])
        budget_scalar(E, D, V, W[t], 3 + t, -1, GYRO_BIAS + t, 1.0, var_bias,
                      GYRO_SCALE + t, gyr[t], var_scale, False, dr)


@kernel(inline=True)
def budget_acc(E, D, V, W, j, var_bias, var_platform, X, D_head, dr):
    """KF1's rows 3..5 of the batch, the accelerometer's row 3 (``h = e_t`` + ``e_{j+t}`` when
    j ≥ 0: the a_e states), each component with its bias (columns 6..8) and the platform's
    sustained acceleration (9..11; ``var_platform`` 0: none); ``dr`` as in
    :func:`budget_gyro`."""
    for t in range(3):
        c1 = PLATFORM + t if var_platform > 0.0 else -1
        _d_g(V[4], D_head, ACC_BIAS + t, 1.0, c1, 1.0)
        budget_cross(X, W[3 + t], t, (j + t) if j >= 0 else -1, V[4])
        budget_scalar(E, D, V, W[3 + t], t, (j + t) if j >= 0 else -1, ACC_BIAS + t, 1.0,
                      var_bias, c1, 1.0, var_platform, False, dr)


@kernel(inline=True)
def budget_mag(E, D, V, W, var_err, g_delay, var_delay, X, P1, E1, D1, Gam, dr):
    """KF2's rows 3..5 of the batch, the tilt-compensated magnetometer's row 2 (``h = e_t``):
    each component with its error (columns 12..14), ``g_delay[t]`` times the delay (column 15;
    ``var_delay`` 0: none), and the tilt's error ``x̃1`` as the measurement saw it,
    ``Γ[t]·x̃1[0:3]`` (a measured row computed from the estimated tilt: KF1's whole error,
    ``P1 + E1``, its covariance ``D1`` with p (the columns before the magnetometer's: KF1 has
    no others) and ``X`` = cov(x̃2, x̃1), 6×n1, with KF2's). ``dr``: each component's noise
    variance less the one fused (:func:`noise_excess`)."""
    n1 = P1.shape[0]
    c1 = DELAY if var_delay > 0.0 else -1
    for c in range(D1.shape[1], NP):
        V[3, c] = 0.0
    for t in range(3):
        # the tilt term's covariances: with x̃2 (V[2]), p (V[3]), x̃1 (V[4]), its variance (KF1
        # never sees the magnetometer: the term is uncorrelated with its errors)
        for a in range(X.shape[0]):
            V[2, a] = Gam[t, 0] * X[a, 0] + Gam[t, 1] * X[a, 1] + Gam[t, 2] * X[a, 2]
        for c in range(D1.shape[1]):
            V[3, c] = Gam[t, 0] * D1[0, c] + Gam[t, 1] * D1[1, c] + Gam[t, 2] * D1[2, c]
        for k in range(n1):
            v = 0.0
            for m in range(3):
                v += (P1[k, m] + E1[k, m]) * Gam[t, m]
            V[4, k] = v
        s_x = Gam[t, 0] * V[4, 0] + Gam[t, 1] * V[4, 1] + Gam[t, 2] * V[4, 2]
        budget_scalar(E, D, V, W[3 + t], t, -1, MAG_ERR + t, 1.0, var_err, c1, g_delay[t],
                      var_delay, True, s_x + dr)
        budget_cross(X, W[3 + t], t, -1, V[4])


@kernel(inline=True)
def budget_gamma(Gam, mag, z, nh):
    """``Γ = (I − z zᵀ)[m×]/|m_h|``: the measured row 2, ``z = (c3 × m)/|c3 × m|``, computed
    from the estimated tilt ``ĉ3 = c3 − x̃1``, is ``z(c3) + Γ·x̃1`` (``|c3 × m| = |m_h|``, the
    field's horizontal norm): a tilt error about north turns it by tan(dip) times that."""
    for col in range(3):
        # m × e_col
        v0 = (0.0 if col == 0 else (-mag[2] if col == 1 else mag[1]))
        v1 = (mag[2] if col == 0 else (0.0 if col == 1 else -mag[0]))
        v2 = (-mag[1] if col == 0 else (mag[0] if col == 1 else 0.0))
        d = z[0] * v0 + z[1] * v1 + z[2] * v2
        Gam[0, col] = (v0 - d * z[0]) / nh
        Gam[1, col] = (v1 - d * z[1]) / nh
        Gam[2, col] = (v2 - d * z[2]) / nh


@kernel(inline=True)
def _project_rows(Y, m, u):
    for b in range(m):
        d = u[0] * Y[0, b] + u[1] * Y[1, b] + u[2] * Y[2, b]
        Y[0, b] -= d * u[0]
        Y[1, b] -= d * u[1]
        Y[2, b] -= d * u[2]


@kernel(inline=True)
def budget_project(E, D, X, u):
    """The filter replaced its row by its component normal to the unit ``u`` (KF2's row 2 made
    orthogonal to row 3 and unit: u = c3, then c2): the error the sensors' errors caused loses
    its component along u too, ``x̃_p ← J x̃_p`` with J = I − u uᵀ on the row, so ``E ← J E Jᵀ``,
    ``D ← J D`` and ``X ← J X`` (X: cov of this filter's error with the other's). (The filter's
    own P keeps that component: P + E stays its claim for the noise it models, plus this.)"""
    n = E.shape[0]
    _project_rows(E, n, u)
    _project_rows(D, D.shape[1], u)
    _project_rows(X, X.shape[1], u)
    for a in range(n):
        d = u[0] * E[a, 0] + u[1] * E[a, 1] + u[2] * E[a, 2]
        E[a, 0] -= d * u[0]
        E[a, 1] -= d * u[1]
        E[a, 2] -= d * u[2]


# ---------------------------------------------------------------------------------------------
# The platform's external acceleration as the claim takes it (ekf_dcm_ext's KF1)
#
# The a_e states model the external acceleration as first-order Gauss–Markov, whose spectrum is
# flat down to DC, where the tilt cannot tell it from gravity. A platform whose velocity returns
# to rest (a hand, a walker, an arm) accelerates with no power at DC. The claim may take such a
# truth in place of the model: per body axis, ``a`` the rate of a velocity ``u`` that a
# critically damped second-order process returns to rest, ``ü + 2ω₀u̇ + ω₀²u = w``, so that
# ``s = [u, a]`` has ``ṡ = A s + [0, w]``, ``A = [[0, 1], [−ω₀², −2ω₀]]``, stationary
# ``S = diag(σ²/ω₀², σ²)``, and ``a``'s spectrum ``∝ f²/(f₀² + f²)²`` peaks at f₀.
#
# The filter's a_e error is then driven by ``e = a' − φa = M s + [0 1]·w_k`` with
# ``M = [F₁₀, F₁₁ − φ]`` (F = e^{A dt}, φ the a_e decay): the time update adds, per axis
# (row g = 6 + t of KF1), with ``Y = Φ·Ds`` (Ds = cov(x̃, s), the prior),
# ``E += Y Mᵀ e_gᵀ + e_g M Yᵀ + (M S Mᵀ + Q₁₁ − q_f) e_g e_gᵀ`` (q_f the a_e process noise
# that P took), and ``Ds ← Y Fᵀ + e_g (M S Fᵀ + Q₁·)``, Q = S − F S Fᵀ; each scalar update
# takes ``Ds ← (I − w hᵀ) Ds`` (s is in no measurement's error) and the row's projection
# ``Ds ← J Ds``. The tilt's error reaches the heading through the magnetometer's tilt
# compensation, so KF2's error is correlated with s too, ``Dh = cov(x̃2, s)``: s drives KF1's
# next errors, which the heading meets again (``X += e_g M Dhᵀ``). Without Dh the heading's
# share came out 1.9–2.9 × its Monte Carlo (tests/test_error_budget.py).

#: shaping states per axis, [u (velocity / g, s), a (g)]
NS = 2


@kernel(inline=True)
def shaping_transition(F, Q, w0, var_a, dt):
    """``F = e^{A dt}`` (critically damped: ``e^{−ω₀dt}(I + dt(A + ω₀I))``) and
    ``Q = S − F S Fᵀ`` of the platform's acceleration, stationary ``S = diag(σ²/ω₀², σ²)``."""
    e = math.exp(-w0 * dt)
    F[0, 0] = e * (1.0 + w0 * dt)
    F[0, 1] = e * dt
    F[1, 0] = -e * w0 * w0 * dt
    F[1, 1] = e * (1.0 - w0 * dt)
    s0, s1 = var_a / (w0 * w0), var_a
    Q[0, 0] = s0 - F[0, 0] * s0 * F[0, 0] - F[0, 1] * s1 * F[0, 1]
    Q[1, 1] = s1 - F[1, 0] * s0 * F[1, 0] - F[1, 1] * s1 * F[1, 1]
    Q[0, 1] = -F[0, 0] * s0 * F[1, 0] - F[0, 1] * s1 * F[1, 1]
    Q[1, 0] = Q[0, 1]


@kernel(inline=True)
def shaping_init(E, Ds, Dh, g0, var_a, var_model):
    """At the start: the a_e states' error is the acceleration itself (their estimate is 0), of
    variance σ² where P took ``var_model``; rows ``g0..g0+2`` the a_e states. KF2's error is
    not yet correlated with it (``Dh`` = 0)."""
    Ds[:] = 0.0
    Dh[:] = 0.0
    for t in range(3):
        Ds[g0 + t, NS * t + 1] = var_a
        E[g0 + t, g0 + t] += var_a - var_model


@kernel(inline=True)
def shaping_predict(E, Ds, X, Dh, F, Q, g0, decay, w0, var_a, q_model):
    """The time update's part of the acceleration (the module's section above); call after
    :func:`.dcm_rows.budget_predict` with ``Ds`` already ``Φ·Ds`` (:func:`.dcm_rows.phi_rows`).
    ``X`` = cov(KF1's error, KF2's), ``Dh`` = cov(KF2's error, s): the new drive is correlated
    with KF2's error through s, ``X += e_g M Dhᵀ``; then s steps, ``Dh ← Dh Fᵀ`` (KF2's own
    ``Φ`` follows in its time update)."""
    n = E.shape[0]
    s0, s1 = var_a / (w0 * w0), var_a
    m0, m1 = F[1, 0], F[1, 1] - decay
    for t in range(3):
        g, c = g0 + t, NS * t
        for a in range(n):
            y = Ds[a, c] * m0 + Ds[a, c + 1] * m1
            E[a, g] += y
            E[g, a] += y
        E[g, g] += m0 * m0 * s0 + m1 * m1 * s1 + Q[1, 1] - q_model
        _step(Ds, c, F)
        Ds[g, c] += m0 * s0 * F[0, 0] + m1 * s1 * F[0, 1] + Q[1, 0]
        Ds[g, c + 1] += m0 * s0 * F[1, 0] + m1 * s1 * F[1, 1] + Q[1, 1]
        for b in range(Dh.shape[0]):
            X[g, b] += m0 * Dh[b, c] + m1 * Dh[b, c + 1]
        _step(Dh, c, F)


@kernel(inline=True)
def _step(Y, c, F):
    """``Y[:, c:c+2] ← Y[:, c:c+2] Fᵀ``: the covariance with one axis's s as s steps."""
    for a in range(Y.shape[0]):
        y0, y1 = Y[a, c], Y[a, c + 1]
        Y[a, c] = y0 * F[0, 0] + y1 * F[0, 1]
        Y[a, c + 1] = y0 * F[1, 0] + y1 * F[1, 1]


@kernel(inline=True)
def shaping_mag(Dh, Ds, W, Gam, c):
    """KF2's magnetometer rows 3..5 (``h = e_t``, gain ``W[3 + t]``), whose error holds the
    tilt's, ``Γ[t]·x̃1[0:3]``: :func:`budget_cross` with that error's covariance with s,
    ``c = Γ[t]·Ds[0:3]`` (``c``: scratch of Dh's width)."""
    for t in range(3):
        for k in range(Dh.shape[1]):
            c[k] = Gam[t, 0] * Ds[0, k] + Gam[t, 1] * Ds[1, k] + Gam[t, 2] * Ds[2, k]
        budget_cross(Dh, W[3 + t], t, -1, c)


@kernel(inline=True)
def shaping_gain(Ds, w, i, j):
    """``Ds ← (I − w hᵀ) Ds`` of one scalar update, ``h = e_i`` (+ ``e_j``)."""
    for c in range(Ds.shape[1]):
        t = Ds[i, c] + (Ds[j, c] if j >= 0 else 0.0)
        if t != 0.0:
            for a in range(Ds.shape[0]):
                Ds[a, c] -= w[a] * t


@kernel(inline=True)
def shaping_project(Ds, u):
    """The row's projection normal to ``u`` (:func:`budget_project`): ``Ds ← J Ds``."""
    _project_rows(Ds, Ds.shape[1], u)
