"""How hard a recording is for a filter: its external acceleration, read off the data.

With the reference attitude ``R`` (body→ENU) the accelerometer's specific force ``f`` gives the
acceleration the body really had, ``a = R·f + g`` (``g`` = (0, 0, −g₀) in ENU): what is not
gravity. In the body frame, in g, it is what ``ekf_dcm_ext``'s states ``a_e`` model as a
first-order Gauss–Markov process, so the recording's own statistics are that model's physical
parameters: the variance σ_e² and the correlation time τ (where the autocorrelation has fallen
to 1/e). The accelerometer's white noise and the reference's jitter only touch lag 0, so the
autocorrelation is normalised at lag 1 and σ_e² is taken there (the correlated part); τ is
where it has fallen by 1/e from there, interpolated between lags.

The magnetometer's error is read off the same way: the field turned into ENU by ``R`` points the
same way all trial long where it is undisturbed, so its azimuth about its circular mean (the
reference's yaw zero and the declination are constants) is the heading error the magnetometer
alone would give. Its RMS and Gauss–Markov σ and τ say how disturbed a recording's field is,
and on what time scale — what a magnetometer-error state would have to model.

The same acceleration read as the zero-DC model the claim may take instead
(``budget_ext_acc_g``, ``budget_ext_acc_hz``; services/estimate/error_budget.py): the
acceleration of a velocity ``u`` that returns to rest, critically damped at ω₀, whose stationary
variances obey ``var(u) = var(a)/ω₀²``. So σ is the acceleration's RMS about its mean and
f₀ = σ / (2π·RMS(u)), ``u`` its integral over each stretch of scored samples, detrended (an
accelerometer bias integrates to a ramp): the ratio of the platform's acceleration to its
velocity, two moments, no fit (white noise taken out of both, :func:`zero_dc`).

``triax evaluate --motion`` prints them per trial (docs/accuracy.md).
"""

from __future__ import annotations

import numpy as np

from triax.conventions import GRAVITY_M_S2, quat_conj, quat_rotate

#: The longest correlation time looked for (s): beyond it τ is reported as at least this.
MAX_TAU_S = 5.0


def external_acceleration_g(trial) -> tuple[np.ndarray, np.ndarray]:
    """``(a_e, valid)``: the body-frame external acceleration (g), (N, 3), and where it is
    known (the reference finite and the sample scored); a_e is 0 elsewhere."""
    q = np.asarray(trial.quat_ref_enu, dtype=float)
    valid = np.isfinite(q).all(axis=1) & np.asarray(trial.movement, dtype=bool)
    valid &= np.isfinite(trial.acc).all(axis=1)
    a = np.zeros((len(q), 3))
    if valid.any():
        qv = q[valid]
        world = quat_rotate(qv, trial.acc[valid]) - [0.0, 0.0, GRAVITY_M_S2]
        a[valid] = quat_rotate(quat_conj(qv), world) / GRAVITY_M_S2
    return a, valid


def magnetic_heading_error_rad(trial) -> tuple[np.ndarray, np.ndarray]:
    """``(e, valid)``: the azimuth of the field in ENU about its circular mean (rad, wrapped to
    ±π), (N,), and where it is known (the reference and the field finite, the field not
    vertical, the sample scored); e is 0 elsewhere. All invalid without a magnetometer."""
    q = np.asarray(trial.quat_ref_enu, dtype=float)
    e = np.zeros(len(q))
    if trial.mag is None:
        return e, np.zeros(len(q), dtype=bool)
    mag = np.asarray(trial.mag, dtype=float)
    valid = np.isfinite(q).all(axis=1) & np.asarray(trial.movement, dtype=bool)
    valid &= np.isfinite(mag).all(axis=1)
    if not valid.any():
        return e, valid
    world = quat_rotate(q[valid], mag[valid])
    horizontal = np.hypot(world[:, 0], world[:, 1])
    azimuth = np.arctan2(world[:, 0], world[:, 1])  # from north towards east
    ok = horizontal > 1e-6 * np.linalg.norm(world, axis=1)
    valid[valid] = ok
    turn = np.exp(1j * azimuth[ok])
    e[valid] = np.angle(turn * np.conj(turn.mean()))
    return e, valid


def masked_autocovariance(x: np.ndarray, valid: np.ndarray, max_lag: int) -> np.ndarray:
    """``c[k]`` = mean of ``x[i]·x[i+k]`` over the pairs where both are valid, k ≤ max_lag
    (NaN where no pair is): gaps and breaks in the scored samples are never bridged."""
    n = len(x)
    size = 1 << int(np.ceil(np.log2(2 * n)))
    xm = np.where(valid, x, 0.0)
    fx = np.fft.rfft(xm, size)
    fm = np.fft.rfft(valid.astype(float), size)
    num = np.fft.irfft(fx * np.conj(fx), size)[: max_lag + 1]
    den = np.rint(np.fft.irfft(fm * np.conj(fm), size)[: max_lag + 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.maximum(den, 1), np.nan)


def gauss_markov(x: np.ndarray, valid: np.ndarray, rate_hz: float) -> tuple[float, float]:
    """``(σ, τ)`` of a first-order Gauss–Markov process fitted to one axis: σ² the
    autocovariance at lag 1 (about the mean), τ how many lags later it has fallen to σ²/e."""
    if valid.sum() < 3:
        return float("nan"), float("nan")
    centred = np.where(valid, x - x[valid].mean(), 0.0)
    max_lag = min(len(x) - 1, int(MAX_TAU_S * rate_hz))
    c = masked_autocovariance(centred, valid, max_lag)
    if not np.isfinite(c[1]) or c[1] <= 0:
        return 0.0, 0.0
    r = c[1:] / c[1]  # r[j] = c[j + 1] / c[1] ≈ e^{−j/(τ·rate)}
    below = np.flatnonzero(r < 1 / np.e)
    if not len(below):
        return float(np.sqrt(c[1])), float(max_lag / rate_hz)
    j = below[0]  # ≥ 1; the crossing lies between j − 1 and j, interpolated in log r
    lo, hi = np.log(r[j - 1]), np.log(max(r[j], 1e-12))
    return float(np.sqrt(c[1])), float((j - 1 + (lo + 1) / (lo - hi)) / rate_hz)


def _segments(valid: np.ndarray) -> list[tuple[int, int]]:
    """The ``[start, stop)`` of each run of valid samples."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], valid.astype(np.int8), [0]])))
    return list(zip(edges[::2], edges[1::2], strict=True))


def _zero_dc_moments(x: np.ndarray, valid: np.ndarray, rate_hz: float) -> tuple[float, float]:
    """``(var(a), var(u))`` of one axis, white noise taken out (:func:`zero_dc`); NaN with
    fewer than a second's valid samples in stretches of at least that."""
    segs = [(a, b) for a, b in _segments(valid) if b - a >= rate_hz]
    if not segs:
        return float("nan"), float("nan")
    mean = np.concatenate([x[a:b] for a, b in segs]).mean()
    s0 = s1 = s2 = su = walk = 0.0
    n = n1 = n2 = 0
    for a, b in segs:
        d = x[a:b] - mean
        u = np.cumsum(d) / rate_hz
        t = np.arange(b - a)
        u = u - np.polyval(np.polyfit(t, u, 1), t)
        s0, s1, s2 = s0 + (d * d).sum(), s1 + (d[1:] * d[:-1]).sum(), s2 + (d[2:] * d[:-2]).sum()
        su += (u * u).sum()
        n, n1, n2 = n + (b - a), n1 + (b - a - 1), n2 + (b - a - 2)
        walk += (b - a) * (b - a) / (15.0 * rate_hz * rate_hz)  # Σ n_seg · dt·T_seg/15
    var_a = max(2.0 * s1 / n1 - s2 / n2, 0.0)
    return var_a, su / n - max(s0 / n - var_a, 0.0) * walk / n


def _sigma_hz(var_a: float, var_u: float) -> tuple[float, float]:
    """σ and f₀ = σ/(2π·RMS(u)) from the two moments (f₀ NaN unless both are positive)."""
    if not (var_a > 0.0 and var_u > 0.0):
        return float(np.sqrt(var_a)), float("nan")
    return float(np.sqrt(var_a)), float(np.sqrt(var_a / var_u) / (2 * np.pi))


def zero_dc(x: np.ndarray, valid: np.ndarray, rate_hz: float) -> tuple[float, float]:
    """``(σ, f₀)`` of the zero-DC model fitted to one axis by its moments (module docstring);
    NaN with fewer than a second's valid samples in stretches of at least that. The white
    noise (the accelerometer's, the reference's jitter) is taken out of both: σ² is the
    autocovariance extrapolated to lag 0 from lags 1 and 2, ``2c₁ − c₂`` (the model's own
    autocovariance falls linearly at first: it is rough, and lag 1 alone loses 10 % at
    1.6 Hz and 200 Hz), the noise ``c₀`` less that; and the random walk the noise's integral
    makes, ``σ_n²·dt·T/15`` once detrended over a stretch of T, leaves var(u)."""
    return _sigma_hz(*_zero_dc_moments(x, valid, rate_hz))


def trial_motion(trial) -> dict[str, float]:
    """One trial's external acceleration: ``rms_g`` (about 0, as a_e's model has it),
    ``mean_g`` (the largest per-axis mean), ``sigma_g`` and ``tau_s`` of the Gauss–Markov
    fit (RMS σ over the axes, median τ), ``samples`` used; and its magnetometer's heading
    error: ``mag_rms_deg``, and ``mag_sigma_rad``, ``mag_tau_s`` of its Gauss–Markov fit (NaN
    without a magnetometer); ``zdc_sigma_g`` and ``zdc_hz``, the zero-DC model's σ (RMS over
    the axes) and f₀ (of the axes' pooled moments)."""
    a, valid = external_acceleration_g(trial)
    fits = [gauss_markov(a[:, i], valid, trial.rate_hz) for i in range(3)]
    # pooled over the axes: σ² the mean var(a), var(u) the mean over the axes that have one
    moments = [_zero_dc_moments(a[:, i], valid, trial.rate_hz) for i in range(3)]
    used = [vu for va, vu in moments if va > 0.0 and vu > 0.0]
    zs, zf = _sigma_hz(float(np.mean([va for va, _ in moments])),
                       float(np.mean(used)) if used else float("nan"))
    n = int(valid.sum())
    e, mvalid = magnetic_heading_error_rad(trial)
    nm = int(mvalid.sum())
    m_sigma, m_tau = gauss_markov(e, mvalid, trial.rate_hz)  # NaN without samples
    nan = float("nan")
    return {
        "samples": n,
        "rms_g": float(np.sqrt((a[valid] ** 2).sum(axis=1).mean() / 3)) if n else nan,
        "mean_g": float(np.abs(a[valid].mean(axis=0)).max()) if n else nan,
        "sigma_g": float(np.sqrt(np.mean([s * s for s, _ in fits]))),
        "tau_s": float(np.median([t for _, t in fits])),
        "mag_rms_deg": float(np.degrees(np.sqrt(np.mean(e[mvalid] ** 2)))) if nm else nan,
        "mag_sigma_rad": m_sigma,
        "mag_tau_s": m_tau,
        "zdc_sigma_g": zs,
        "zdc_hz": zf,
    }


def _spread(rows, sigma_key: str, tau_key: str, what: str, unit: str) -> str | None:
    sig = np.array([r[sigma_key] for r in rows.values()])
    tau = np.array([r[tau_key] for r in rows.values()])
    ok = np.isfinite(sig) & np.isfinite(tau) & (tau > 0)
    if not ok.any():
        return None
    return (f"{ok.sum()} trials: {what} {sig[ok].min():.3f}–{sig[ok].max():.3f} {unit} "
            f"(median {np.median(sig[ok]):.3f}), τ {tau[ok].min():.3f}–{tau[ok].max():.3f}"
            f" s (median {np.median(tau[ok]):.3f})")


def zero_dc_by_group(rows: dict[str, dict[str, float]],
                     groups: dict[str, list[str]]) -> dict[str, tuple[float, float, int]]:
    """Per ``motion:`` group (a sim suite's profile): the medians of the zero-DC
    model's σ and f₀ over its trials, and their number — a platform's statement of its
    motion (sim_suite.PLATFORM_MOTION)."""
    out = {}
    for g in dict.fromkeys(g for name in rows for g in groups.get(name, ())
                           if g.startswith("motion:")):
        v = [(rows[n]["zdc_sigma_g"], rows[n]["zdc_hz"]) for n in rows
             if g in groups.get(n, ()) and np.isfinite(rows[n]["zdc_hz"])]
        if v:
            out[g] = (float(np.median([a for a, _ in v])), float(np.median([b for _, b in v])),
                      len(v))
    return out


def format_motion(rows: dict[str, dict[str, float]],
                  groups: dict[str, list[str]] | None = None) -> str:
    """The per-trial table of :func:`trial_motion`, the spread across the trials, and
    (``groups``: each trial's) the zero-DC model's medians per motion group."""
    width = max([len(n) for n in rows] + [5])
    rule = "-" * (width + 87)
    lines = ["External acceleration per trial (from the reference: R·f + g, body frame; the "
             "Gauss–Markov fit is ekf_dcm_ext's a_e model), and the magnetometer's heading "
             "error (the field's azimuth in the reference's frame, about its mean)",
             f"{'trial':<{width}}  {'RMS g':>7}  {'mean g':>7}  {'σ_e g':>7}  {'τ s':>6}"
             f"  {'mag RMS °':>9}  {'σ_m rad':>7}  {'τ_m s':>6}  {'zero-DC σ g':>11}"
             f"  {'f₀ Hz':>6}",
             rule]
    for name, r in rows.items():
        lines.append(f"{name:<{width}}  {r['rms_g']:7.3f}  {r['mean_g']:7.3f}  "
                     f"{r['sigma_g']:7.3f}  {r['tau_s']:6.3f}  {r['mag_rms_deg']:9.2f}  "
                     f"{r['mag_sigma_rad']:7.3f}  {r['mag_tau_s']:6.2f}  "
                     f"{r['zdc_sigma_g']:11.3f}  {r['zdc_hz']:6.3f}")
    spreads = [_spread(rows, "sigma_g", "tau_s", "σ_e", "g"),
               _spread(rows, "mag_sigma_rad", "mag_tau_s", "σ_m", "rad")]
    if any(spreads):
        lines += [rule, *[x for x in spreads if x]]
    by = zero_dc_by_group(rows, groups or {})
    if by:
        lines += [rule, "The zero-DC model per motion group (medians; budget_ext_acc_g, "
                  "budget_ext_acc_hz):"]
        lines += [f"  {g[7:]:<16} σ {a:.3f} g  f₀ {f:.3f} Hz  ({k} trials)"
                  for g, (a, f, k) in by.items()]
    return "\n".join(lines) + "\n"
