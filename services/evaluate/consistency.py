"""Filter consistency on the sim suite, where the truth is known: NEES (normalised estimation
error squared, ``eᵀ P⁻¹ e``) of a Kalman variant's own covariance against its real error.

Each recording is run in one-second chunks (``run`` on consecutive chunks is the same as one
run); after each chunk the state snapshot gives the estimate and its covariance, the
recording's truth the error. Per variant, what is checked (its degrees of freedom *n*):

- ``tilt`` (n = 2) and ``heading`` (n = 1): the variant's own claim
  (:mod:`triax.services.estimate.claimed`, which says how each variant's error is read off
  the truth and which block of its covariance, with its error budget, it is compared with);
- ``acc_nis`` (n = 3, ``ekf_dcm`` and ``ekf_dcm_ext``): not an estimation error but the NIS of
  the accelerometer triple at that sample, ``νᵀS⁻¹ν`` (state ``acc_nis``, before any gate), which
  is χ²(3) when the measurement model (the accelerometer's variance, the a_e model) holds;
- ``ext_acc`` (n = 3, ``ekf_dcm_ext`` only): the external-acceleration states against the true
  ``a_e = −f_true/g − c3_true`` (g; the specific force without sensor errors), ``(P_tilt +
  E_tilt)[6:9, 6:9]``.

The suite's verdict is Bar-Shalom's: at each grid time *k* (1 s apart, from 5 s after the rest
to the shortest recording's end) the mean NEES over the *M* recordings, ``ANEES_k``; if the
covariance is right, ``M·ANEES_k ~ χ²(n·M)``, so ``ANEES_k`` lies in ``[χ²_{nM}(0.025)/M,
χ²_{nM}(0.975)/M]`` 95 % of the time. Reported: the mean ANEES over the grid (n when
consistent), the band, and the fraction of grid times inside it; **consistent** when the mean
ANEES is inside the band and at least 90 % of the grid times are (their errors are correlated
from one second to the next, so the fraction varies more than a binomial's).

A mean over many recordings can sit in the band while no recording is consistent — one
covariance too small on some, too large on others. So each verdict also gives every
recording's own mean NEES over the grid, divided by *n* (1 when consistent): its median, its
10 % and 90 % quantiles, and the recordings furthest above 1 (where the covariance is most
overconfident, and which error the filter does not model there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from triax.conventions import GRAVITY_M_S2, quat_to_matrix

#: what each variant's state lets us check, and its degrees of freedom
CHECKS = {"eskf": {"tilt": 2, "heading": 1},
          "ekf_dcm": {"tilt": 2, "heading": 1, "acc_nis": 3},
          "ekf_dcm_ext": {"tilt": 2, "heading": 1, "acc_nis": 3, "ext_acc": 3}}
GRID_S = 1.0
SETTLE_S = 5.0
MIN_FRACTION_INSIDE = 0.9


def _nees(e, P):
    try:
        return float(e @ np.linalg.solve(P, e))
    except np.linalg.LinAlgError:
        return math.inf


def sample_nees(variant: str, st, q_true_ned, acc_true) -> dict[str, float]:
    """NEES of each check of ``variant`` from one state snapshot and the truth at its sample."""
    from triax.services.estimate import VARIANTS

    claim = VARIANTS[variant].claim(st)
    out = {"tilt": _nees(claim.tilt_error(q_true_ned), claim.tilt),
           "heading": _nees(np.array([claim.heading_error(q_true_ned)]),
                            np.array([[claim.heading]]))}
    if "acc_nis" in CHECKS[variant]:
        out["acc_nis"] = float(st.acc_nis)
    if variant == "ekf_dcm_ext":
        C3 = quat_to_matrix(q_true_ned)[2]
        ae = -np.asarray(acc_true) / GRAVITY_M_S2 - C3
        P = st.P_tilt + st.E_tilt
        out["ext_acc"] = _nees(ae - st.x_tilt[6:9], P[6:9, 6:9])
    return out


def _as_dict(params) -> dict:
    """A variant's parameters as given (its ``Params``, a dict or None) as a dict."""
    return params.model_dump() if hasattr(params, "model_dump") else dict(params or {})


def run_nees(variant: str, sim, params=None, grid_s: float = GRID_S) -> dict:
    """``{"t_s": (K,), check: (K,)}``: NEES at every ``grid_s`` of one recording (a
    :class:`.sim_suite.SimTrial`), from ``SETTLE_S`` after its rest; NaN while calibrating."""
    from triax.services.estimate import make_filter

    from .sim_suite import REST_S

    tr, truth = sim.trial, sim.truth
    if "acc_nis" in CHECKS[variant]:  # an infinite gate: the NIS computed, nothing gated
        given = _as_dict(params)
        if not given.get("acc_nis_gate"):
            params = {**given, "acc_nis_gate": math.inf}
    f = make_filter(variant, tr.rate_hz, params)
    step = max(1, int(round(grid_s * tr.rate_hz)))
    start = int(round((REST_S + SETTLE_S) * tr.rate_hz))
    checks = CHECKS[variant]
    out: dict[str, list] = {"t_s": [], **{c: [] for c in checks}}
    done = 0
    for k in range(start, len(tr), step):
        f.run(tr.gyr[done:k + 1], tr.acc[done:k + 1], tr.mag[done:k + 1])
        done = k + 1
        st = f.state()
        out["t_s"].append(k / tr.rate_hz)
        vals = (sample_nees(variant, st, truth["quat_true_ned"][k], truth["acc_true"][k])
                if st.phase == "running" else {})
        for c in checks:
            out[c].append(vals.get(c, math.nan))
    return {k: np.asarray(v, dtype=float) for k, v in out.items()}


@dataclass
class Verdict:
    check: str
    dof: int
    runs: int
    grid: int
    mean_anees: float
    band: tuple[float, float]
    fraction_inside: float
    #: each recording's mean NEES / n: the 10 %, 50 % and 90 % quantiles over the recordings
    per_recording: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    #: the recordings of the largest mean NEES / n, largest first: (name, value)
    worst: tuple[tuple[str, float], ...] = ()

    @property
    def consistent(self) -> bool:
        lo, hi = self.band
        return lo <= self.mean_anees <= hi and self.fraction_inside >= MIN_FRACTION_INSIDE

    def as_dict(self) -> dict:
        return {"check": self.check, "dof": self.dof, "runs": self.runs, "grid": self.grid,
                "mean_anees": self.mean_anees, "band": list(self.band),
                "fraction_inside": self.fraction_inside, "consistent": self.consistent,
                "per_recording_q10_q50_q90": list(self.per_recording),
                "worst": [list(w) for w in self.worst]}


def band(dof: int, runs: int, level: float = 0.95) -> tuple[float, float]:
    """The two-sided ``level`` band of the mean of ``runs`` NEES of ``dof`` each."""
    from scipy.stats import chi2

    a = 0.5 * (1.0 - level)
    return (float(chi2.ppf(a, dof * runs) / runs), float(chi2.ppf(1 - a, dof * runs) / runs))


def verdicts(variant: str, runs: list[dict], names: list[str] | None = None,
             worst: int = 3) -> list[Verdict]:
    """Bar-Shalom's test of each check over the runs (module docstring); ``names`` (one per
    run) name the ``worst`` recordings."""
    k = min(len(r["t_s"]) for r in runs)
    names = names or [f"#{i}" for i in range(len(runs))]
    out = []
    for check, dof in CHECKS[variant].items():
        m = np.stack([r[check][:k] for r in runs])
        ok = np.isfinite(m).all(axis=0)
        lo, hi = band(dof, len(runs))
        if not ok.any():
            out.append(Verdict(check, dof, len(runs), 0, math.nan, (lo, hi), 0.0))
            continue
        m = m[:, ok]
        anees = m.mean(axis=0)  # over the recordings, at each grid time
        per = m.mean(axis=1) / dof  # over the grid, each recording's
        top = tuple((names[i], float(per[i])) for i in np.argsort(-per)[:worst])
        out.append(Verdict(check, dof, len(runs), int(ok.sum()), float(anees.mean()), (lo, hi),
                           float(np.mean((anees >= lo) & (anees <= hi))),
                           tuple(float(v) for v in np.quantile(per, [0.1, 0.5, 0.9])), top))
    return out


def _params_for(variant: str, params, sim, datasheet: bool):
    """``params`` of the variant, and with ``datasheet`` the recording's error budget from its
    chip (:func:`.sim_suite.datasheet_budget`) over them, if the variant has one."""
    from triax.services.estimate import filter_class
    from triax.services.estimate.error_budget import sigmas_of

    if not (datasheet and sigmas_of(filter_class(variant).Params)):
        return params
    from .sim_suite import datasheet_budget

    return {**_as_dict(params), **datasheet_budget(sim.entry.errors, sim.entry.duration_s)}


def suite_consistency(variants: list[str], sims: list, params: dict | None = None,
                      jobs: int = 1, groups: bool = True, datasheet: bool = False) -> dict:
    """Every variant's verdicts over the suite ``sims``, and (``groups``) per group of the
    accuracy tables (error model, motion profile, magnetic disturbance, taps);
    ``datasheet``: the DCM cascades' error budget set per recording from its chip."""
    from concurrent.futures import ThreadPoolExecutor

    params = params or {}
    out: dict = {}
    for v in variants:
        with ThreadPoolExecutor(max(1, jobs)) as pool:
            runs = list(pool.map(lambda s, v=v: run_nees(
                v, s, _params_for(v, params.get(v), s, datasheet)), sims))
        names = [s.trial.name for s in sims]
        res = {"all": [x.as_dict() for x in verdicts(v, runs, names)]}
        if groups:  # the accuracy tables' groups: error model, motion, disturbance, taps
            for g in dict.fromkeys(g for s in sims for g in s.entry.groups()[1:]):
                sel = [i for i, s in enumerate(sims) if g in s.entry.groups()]
                res[g] = [x.as_dict() for x in verdicts(
                    v, [runs[i] for i in sel], [names[i] for i in sel])]
        out[v] = res
    return out


def format_consistency(result: dict) -> str:
    lines = ["NEES on the sim suite (Bar-Shalom: mean over the recordings at each second; "
             "consistent = the mean in the 95 % band and ≥ 90 % of the seconds inside it)",
             f"  {'variant':12s} {'set':24s} {'check':8s} {'n':>2s} {'ANEES':>8s} "
             f"{'95 % band':>15s} {'inside':>7s}  verdict"]
    for v, sets in result.items():
        for name, checks in sets.items():
            for c in checks:
                lo, hi = c["band"]
                lines.append(f"  {v:12s} {name[:24]:24s} {c['check']:8s} {c['dof']:2d} "
                             f"{c['mean_anees']:8.2f} {lo:7.2f}–{hi:<7.2f} "
                             f"{100 * c['fraction_inside']:6.0f}%  "
                             f"{'consistent' if c['consistent'] else 'NOT consistent'}")
    lines += ["", "Each recording's own mean NEES / n (1 when consistent): quantiles over the "
              "recordings, and the most overconfident", f"  {'variant':12s} {'check':8s} "
              f"{'10 %':>6s} {'median':>6s} {'90 %':>6s}  largest"]
    for v, c in ((v, c) for v, sets in result.items() for c in sets["all"]):
        q10, q50, q90 = c["per_recording_q10_q50_q90"]
        top = ", ".join(f"{n} {x:.3g}" for n, x in c["worst"])
        lines.append(f"  {v:12s} {c['check']:8s} {q10:6.2f} {q50:6.2f} {q90:6.2f}  {top}")
    return "\n".join(lines) + "\n"
