"""Filter consistency against a truth: NEES (normalised estimation error squared, ``eᵀ P⁻¹ e``)
of a Kalman variant's own covariance against its real error — on the sim suite, where the truth
is exact, and on recordings with a reference (BROAD's optical one, a motion-capture system's),
where the truth is the reference and its own error counts against the filter.

Each recording (a :class:`TruthRun`) is run in one-second chunks (``run`` on consecutive
chunks is the same as one run); after each chunk the state snapshot gives the estimate and its
covariance, the recording's truth the error. Per variant, what is checked (its degrees of
freedom *n*):

- ``tilt`` (n = 2) and ``heading`` (n = 1): the variant's own claim
  (:mod:`triax.services.estimate.claimed`, which says how each variant's error is read off
  the truth and which block of its covariance, with its error budget, it is compared with);
- ``acc_nis`` (n = 3, ``ekf_dcm`` and ``ekf_dcm_ext``): not an estimation error but the NIS of
  the accelerometer triple at that sample, ``νᵀS⁻¹ν`` (state ``acc_nis``, before any gate), which
  is χ²(3) when the measurement model (the accelerometer's variance, the a_e model) holds;
- ``ext_acc`` (n = 3, ``ekf_dcm_ext`` only, the sim suite only): the external-acceleration
  states against the true ``a_e = −f_true/g − c3_true`` (g; the specific force without sensor
  errors), ``(P_tilt + E_tilt)[6:9, 6:9]``.

The verdict is Bar-Shalom's: at each grid time *k* (1 s apart, from 5 s after the rest — a
recording's start when the rest is not known — for as long as at least half of the
recordings last) the mean NEES over the *M* recordings present, ``ANEES_k``; if the
covariance is right, ``M·ANEES_k ~ χ²(n·M)``, so ``ANEES_k`` lies in
``[χ²_{nM}(0.025)/M, χ²_{nM}(0.975)/M]`` 95 % of the time.
Reported: the mean ANEES over the grid (n when consistent), the band, and the fraction of grid
times inside it; **consistent** when the mean ANEES is inside the band and at least 90 % of the
grid times are (their errors are correlated from one second to the next, so the fraction
varies more than a binomial's). Where a recording has ended, or its reference is missing (an
optical dropout), a grid time takes the recordings that have it, with the band of their
number, if at least half of them do; otherwise it is left out. (Until session 33 the grid
stopped at the shortest recording's end, and an error late in a longer one was never seen.)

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

from triax.conventions import GRAVITY_M_S2, enu_to_ned, quat_to_matrix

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


def sample_nees(variant: str, st, q_true_ned, acc_true=None) -> dict[str, float]:
    """NEES of each check of ``variant`` from one state snapshot and the truth at its sample
    (``acc_true`` None: no ``ext_acc``)."""
    from triax.services.estimate import VARIANTS

    claim = VARIANTS[variant].claim(st)
    out = {"tilt": _nees(claim.tilt_error(q_true_ned), claim.tilt),
           "heading": _nees(np.array([claim.heading_error(q_true_ned)]),
                            np.array([[claim.heading]]))}
    if "acc_nis" in CHECKS[variant]:
        out["acc_nis"] = float(st.acc_nis)
    if variant == "ekf_dcm_ext" and acc_true is not None:
        from triax.services.estimate.claimed import tilt_covariance

        C3 = quat_to_matrix(q_true_ned)[2]
        ae = -np.asarray(acc_true) / GRAVITY_M_S2 - C3
        out["ext_acc"] = _nees(ae - st.x_tilt[6:9], tilt_covariance(st)[6:9, 6:9])
    return out


@dataclass
class TruthRun:
    """One recording and its truth at every sample, as the NEES needs them."""

    trial: object  #: a :class:`triax.datasets.Trial`
    quat_true_ned: np.ndarray  #: (N, 4) body→NED, NaN where unknown
    acc_true: np.ndarray | None = None  #: (N, 3) specific force without sensor errors, m/s²
    start_s: float = SETTLE_S  #: the first grid time (s from the first sample)
    budget: dict | None = None  #: the recording's error budget (budget_*), if known

    @property
    def name(self) -> str:
        return self.trial.name


def from_sim(sim, datasheet: bool = False) -> TruthRun:
    """A sim-suite recording (:class:`.sim_suite.SimTrial`); ``datasheet``: with its chip's
    and its platform's error budget (:func:`.sim_suite.datasheet_budget`)."""
    from .sim_suite import REST_S, datasheet_budget

    e = sim.entry
    return TruthRun(sim.trial, sim.truth["quat_true_ned"], sim.truth["acc_true"],
                    REST_S + SETTLE_S,
                    datasheet_budget(e.errors, e.duration_s, e.profile) if datasheet else None)


def from_reference(trial) -> TruthRun:
    """A recording with a reference (body→ENU, NaN where missing): the reference is the truth,
    in the filters' earth frame (NED), as scored — no alignment fitted."""
    return TruthRun(trial, enu_to_ned(np.asarray(trial.quat_ref_enu, dtype=float)))


def _as_dict(params) -> dict:
    """A variant's parameters as given (its ``Params``, a dict or None) as a dict."""
    return params.model_dump() if hasattr(params, "model_dump") else dict(params or {})


def checks_of(variant: str, run: TruthRun) -> dict[str, int]:
    """The checks of ``variant`` that ``run``'s truth allows, with their degrees of freedom."""
    return {c: n for c, n in CHECKS[variant].items()
            if c != "ext_acc" or run.acc_true is not None}


def run_nees(variant: str, run: TruthRun, params=None, grid_s: float = GRID_S) -> dict:
    """``{"t_s": (K,), check: (K,)}``: NEES at every ``grid_s`` of one recording from its
    ``start_s``; NaN while calibrating, and where the truth is missing."""
    from triax.services.estimate import make_filter
    from triax.services.estimate.base import sample_intervals

    tr = run.trial
    if "acc_nis" in CHECKS[variant]:  # an infinite gate: the NIS computed, nothing gated
        given = _as_dict(params)
        if not given.get("acc_nis_gate"):
            params = {**given, "acc_nis_gate": math.inf}
    f = make_filter(variant, tr.rate_hz, params)
    # the intervals of the whole recording, as the scored run has them (its timestamps)
    dts = sample_intervals(len(tr), tr.rate_hz, tr.timestamps_s)
    step = max(1, int(round(grid_s * tr.rate_hz)))
    start = int(round(run.start_s * tr.rate_hz))
    checks = checks_of(variant, run)
    out: dict[str, list] = {"t_s": [], **{c: [] for c in checks}}
    done = 0
    for k in range(start, len(tr), step):
        mag = None if tr.mag is None else tr.mag[done:k + 1]
        f.run(tr.gyr[done:k + 1], tr.acc[done:k + 1], mag, dts=dts[done:k + 1])
        done = k + 1
        st = f.state()
        out["t_s"].append(k / tr.rate_hz)
        q_true = run.quat_true_ned[k]
        acc = None if run.acc_true is None else run.acc_true[k]
        vals = (sample_nees(variant, st, q_true, acc)
                if st.phase == "running" and np.isfinite(q_true).all() else {})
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
    k = max(len(r["t_s"]) for r in runs)
    names = names or [f"#{i}" for i in range(len(runs))]
    out = []
    for check, dof in CHECKS[variant].items():
        if check not in runs[0]:
            continue
        m = np.full((len(runs), k), np.nan)
        for i, r in enumerate(runs):
            m[i, :len(r[check])] = r[check]
        have = np.isfinite(m)
        count = have.sum(axis=0)  # the recordings with a value, at each grid time
        ok = count >= math.ceil(len(runs) / 2)
        lo, hi = band(dof, len(runs))
        if not ok.any():
            out.append(Verdict(check, dof, len(runs), 0, math.nan, (lo, hi), 0.0))
            continue
        m, have, count = m[:, ok], have[:, ok], count[ok]
        anees = np.where(have, m, 0.0).sum(axis=0) / count  # over the recordings, each time
        bands = {c: band(dof, int(c)) for c in np.unique(count)}
        inside = [bands[c][0] <= a <= bands[c][1] for a, c in zip(anees, count, strict=True)]
        per = np.array([row[h].mean() / dof if h.any() else np.nan  # each recording's
                        for row, h in zip(m, have, strict=True)])
        order = [i for i in np.argsort(-np.nan_to_num(per, nan=-np.inf)) if np.isfinite(per[i])]
        top = tuple((names[i], float(per[i])) for i in order[:worst])
        out.append(Verdict(check, dof, len(runs), int(ok.sum()), float(anees.mean()), (lo, hi),
                           float(np.mean(inside)), tuple(float(v) for v in np.nanquantile(
                               per, [0.1, 0.5, 0.9])), top))
    return out


def _params_for(variant: str, params, run: TruthRun):
    """``params`` of the variant, and the recording's error budget over them (the budget fields
    the variant has), if it has one and the variant takes one."""
    from triax.services.estimate import filter_class
    from triax.services.estimate.error_budget import fields_of

    from .sim_suite import for_variant

    fields = fields_of(filter_class(variant).Params)
    if not (run.budget and fields):
        return params
    return {**_as_dict(params), **for_variant(run.budget, fields)}


def suite_consistency(variants: list[str], truth_runs: list[TruthRun],
                      params: dict | None = None, jobs: int = 1, groups: bool = True) -> dict:
    """Every variant's verdicts over the recordings, and (``groups``) per group of the accuracy
    tables (the trials' groups besides all_trials: the sim suite's error model, motion profile,
    magnetic disturbance, taps, rate; BROAD's)."""
    from concurrent.futures import ThreadPoolExecutor

    params = params or {}
    out: dict = {}
    for v in variants:
        with ThreadPoolExecutor(max(1, jobs)) as pool:
            runs = list(pool.map(lambda r, v=v: run_nees(
                v, r, _params_for(v, params.get(v), r)), truth_runs))
        names = [r.name for r in truth_runs]
        res = {"all": [x.as_dict() for x in verdicts(v, runs, names)]}
        if groups:
            for g in dict.fromkeys(g for r in truth_runs for g in r.trial.groups
                                   if g != "all_trials"):
                sel = [i for i, r in enumerate(truth_runs) if g in r.trial.groups]
                res[g] = [x.as_dict() for x in verdicts(
                    v, [runs[i] for i in sel], [names[i] for i in sel])]
        out[v] = res
    return out


def format_consistency(result: dict, against: str = "on the sim suite") -> str:
    lines = [f"NEES {against} (Bar-Shalom: mean over the recordings at each second; "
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
