"""``triax tune``: one common parameter set per variant (BROAD's "TAGP"), cross-validated.

The objective is the mean total RMSE over a set of trials (:mod:`.offline`: the filter runs
causally over each whole trial and is scored on its movement samples). Every evaluation runs the
compiled batch kernels of all trials on a thread pool — the kernels release the GIL, so the
threads use every core.

Search: a deterministic pattern (compass) search in normalised coordinates — each searched field
is mapped to [0, 1] over its range, linearly or in log space — starting from the variant's
defaults: coordinates are visited in a seeded random order, each tried one step up and down,
the first improvement kept; a sweep without improvement halves the step. It needs no
gradients, copes with the thresholds inside the filters, and the same seed gives the same
result.

Cross-validation: the trials are dealt into K folds (stratified by undisturbed/disturbed,
seeded) or, with ``family``, one fold per motion family (:func:`triax.datasets.family_of`:
leave-one-family-out, so a family's trials are never on both sides); for each fold the search
runs on the other folds from the defaults and the result is scored on the held fold, so every
trial is scored once by a parameter set fitted without it. The cross-validated figure is the
mean of those held-out scores; beside the in-sample figure (the fit on all trials, scored on the
same trials) it shows how much of a gain is overfitting — and family-CV, how much of it holds
for a kind of motion the fit never saw.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np

from triax.datasets import Trial, family_of

from .metrics import mean_metrics
from .offline import Progress, run_filter, score_trial


@dataclass(frozen=True)
class Dim:
    """One searched parameter: its field name, range and scale."""

    name: str
    lo: float
    hi: float
    log: bool = True

    def value(self, x: float) -> float:
        x = min(1.0, max(0.0, x))
        if self.log:
            return float(self.lo * (self.hi / self.lo) ** x)
        return float(self.lo + x * (self.hi - self.lo))

    def coord(self, value: float) -> float:
        value = min(self.hi, max(self.lo, float(value)))
        if self.log:
            return math.log(value / self.lo) / math.log(self.hi / self.lo)
        return (value - self.lo) / (self.hi - self.lo)


def at_bounds(dims, params: dict, rel: float = 1e-6) -> dict[str, str]:
    """``{field: "low" | "high"}`` for each searched field whose fitted value lies on an end of
    its range (within ``rel`` of the range, in the search's coordinate): the best value may lie
    beyond it, so the range, or the model, deserves a look."""
    out = {}
    for d in dims:
        if d.name in params:
            x = d.coord(params[d.name])
            if x <= rel:
                out[d.name] = "low"
            elif x >= 1.0 - rel:
                out[d.name] = "high"
    return out


#: The search space of each variant: (field, low, high, log scale?). Ranges are physical and
#: wide; the search starts from the defaults.
SPACES: dict[str, tuple[Dim, ...]] = {
    "gauss_newton": (
        Dim("tau_s", 0.1, 100.0),
    ),
    "madgwick": (
        Dim("beta_rad_s", 1e-3, 1.0),
    ),
    "ekf_quaternion": (
        Dim("gyro_noise_rad_s", 1e-4, 0.1),
        Dim("acc_noise", 0.01, 3.0),
        Dim("mag_noise", 0.01, 3.0),
        Dim("ang_acc_psd", 1.0, 1e5),
    ),
    "ekf_dcm": (
        Dim("gyro_noise_rad_s", 1e-4, 0.1),
        Dim("acc_noise_g", 0.01, 3.0),
        Dim("acc_dynamic_noise_g", 0.1, 10.0),
        Dim("acc_threshold", 0.01, 1.0),
        Dim("mag_noise", 0.01, 3.0),
        Dim("mag_disturbed_noise", 0.1, 30.0),
        Dim("ang_acc_psd", 1.0, 1e5),
    ),
    "ekf_dcm_ext": (
        Dim("gyro_noise_rad_s", 1e-4, 0.1),
        Dim("acc_noise_g", 0.01, 3.0),
        Dim("ext_acc_tau_s", 0.01, 10.0),
        Dim("ext_acc_std_g", 0.01, 1.0),
        Dim("acc_adaptive_gain", 1.0, 1e4),
        Dim("mag_noise", 0.01, 3.0),
        Dim("mag_disturbed_noise", 0.1, 30.0),
        Dim("ang_acc_psd", 1.0, 1e5),
    ),
    "eskf": (
        Dim("gyro_noise_rad_rts", 1e-5, 1e-2),
        Dim("gyro_rate_noise_rts", 0.0, 0.02, log=False),
        Dim("acc_tau_s", 0.0, 10.0, log=False),
        Dim("tilt_noise_rad_rts", 1e-4, 0.3),
        Dim("heading_noise_rad_rts", 1e-3, 1.0),
        Dim("gyro_bias_walk", 1e-6, 1e-3),
        Dim("mag_norm_tol", 0.02, 0.3),
        Dim("mag_dip_tol_deg", 1.0, 30.0),
        Dim("mag_current_tau_s", 0.01, 1.0),
        Dim("mag_ref_tau_s", 1.0, 100.0),
        Dim("mag_min_undisturbed_s", 0.05, 5.0),
    ),
}


def space(variant: str) -> tuple[Dim, ...]:
    try:
        return SPACES[variant]
    except KeyError:
        raise KeyError(f"no search space for {variant!r}; tunable: {', '.join(SPACES)}") from None


def searched(variant: str, fixed: Sequence[str] = ()) -> tuple[Dim, ...]:
    """The variant's search space less the ``fixed`` fields (each must be one of it)."""
    dims = space(variant)
    unknown = sorted(set(fixed) - {d.name for d in dims})
    if unknown:
        raise ValueError(f"cannot fix {', '.join(unknown)}: not searched for {variant} "
                         f"(searched: {', '.join(d.name for d in dims)})")
    left = tuple(d for d in dims if d.name not in set(fixed))
    if not left:
        raise ValueError(f"every searched field of {variant} is fixed: nothing to tune")
    return left


# ---------------------------------------------------------------------------------------------
# the objective


def _budget_off(variant: str) -> dict:
    """The variant's error budget off: it changes only the covariance the filter reports
    (tests/test_error_budget.py), which no RMSE reads, and it makes ekf_dcm_ext about 4 × as
    costly (docs/performance.md)."""
    from triax.services.estimate import VARIANTS
    from triax.services.estimate.error_budget import off

    v = VARIANTS.get(variant)
    return off(v.Params) if v is not None else {}


class Objective:
    """Mean total RMSE of a variant over trials, for parameter dicts; every run of every trial
    on a thread pool; counts evaluations and reports each one to ``on_eval``."""

    def __init__(self, variant: str, trials: Sequence[Trial], *, jobs: int = 1,
                 align: bool = False, base: dict | None = None,
                 runner: Callable = run_filter):
        self.variant, self.trials = variant, list(trials)
        self.jobs, self.align, self.runner = max(1, jobs), align, runner
        self.base = {**dict(base or {}), **_budget_off(variant)}
        self.evaluations = 0
        self.on_eval: Callable[[], None] | None = None
        self._pool = ThreadPoolExecutor(self.jobs) if self.jobs > 1 else None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()

    def metrics(self, params: dict, trials: Sequence[Trial] | None = None) -> list[dict]:
        trials = self.trials if trials is None else list(trials)
        full = {**self.base, **params}

        def one(trial):
            q = self.runner(self.variant, trial, full)
            return score_trial(q, trial, align=self.align)[0]

        if self._pool is None:
            return [one(t) for t in trials]
        return list(self._pool.map(one, trials))

    def __call__(self, params: dict, trials: Sequence[Trial] | None = None) -> float:
        ms = self.metrics(params, trials)
        self.evaluations += 1
        if self.on_eval is not None:
            self.on_eval()
        return total_of(ms)


def total_of(ms: list[dict]) -> float:
    vals = [m["total_rmse_deg"] for m in ms]
    if not vals or not all(math.isfinite(v) for v in vals):
        return math.inf
    return float(np.mean(vals))


# ---------------------------------------------------------------------------------------------
# the search


@dataclass
class SearchResult:
    params: dict  #: the searched fields' values
    score: float
    evaluations: int
    history: list[tuple[int, float]] = field(default_factory=list)  #: (evaluation, best)


def pattern_search(fn: Callable[[dict], float], dims: Sequence[Dim], start: dict, *,
                   budget: int, seed: int = 0, step: float = 0.25,
                   min_step: float = 1.0 / 128) -> SearchResult:
    """Compass search in normalised coordinates from ``start`` (field → value), at most
    ``budget`` evaluations of ``fn``. Deterministic for a given seed."""
    rng = np.random.default_rng(seed)
    x = np.array([d.coord(start[d.name]) for d in dims], dtype=float)
    cache: dict[tuple, float] = {}
    evals = 0

    def params_of(xv) -> dict:
        return {d.name: d.value(v) for d, v in zip(dims, xv, strict=True)}

    def f(xv) -> float:
        nonlocal evals
        key = tuple(np.round(xv, 9))
        if key not in cache:
            evals += 1
            cache[key] = fn(params_of(xv))
        return cache[key]

    best = f(x)
    history = [(evals, best)]
    while evals < budget and step >= min_step:
        improved = False
        for i in rng.permutation(len(dims)):
            for sign in (1.0, -1.0):
                if evals >= budget:
                    break
                y = x.copy()
                y[i] = min(1.0, max(0.0, y[i] + sign * step))
                if y[i] == x[i]:
                    continue
                v = f(y)
                if v < best:
                    x, best, improved = y, v, True
                    history.append((evals, best))
                    break
        if not improved:
            step *= 0.5
    return SearchResult(params_of(x), best, evals, history)


# ---------------------------------------------------------------------------------------------
# folds and the whole procedure


def make_folds(trials: Sequence[Trial], k: int, seed: int = 0) -> list[list[int]]:
    """Indices of ``trials`` dealt into ``k`` folds: no trial in two folds, every trial in one;
    disturbed and undisturbed trials spread evenly (each group shuffled with the seed, then
    dealt in turn)."""
    n = len(trials)
    if not 2 <= k <= n:
        raise ValueError(f"--folds must be between 2 and the number of trials ({n}), got {k}")
    rng = np.random.default_rng(seed)
    strata: dict[str, list[int]] = {}
    for i, t in enumerate(trials):
        key = "disturbed" if "disturbed" in t.groups else "other"
        strata.setdefault(key, []).append(i)
    order: list[int] = []
    for key in sorted(strata):
        idx = strata[key]
        order += [idx[j] for j in rng.permutation(len(idx))]
    folds: list[list[int]] = [[] for _ in range(k)]
    for pos, i in enumerate(order):
        folds[pos % k].append(i)
    return [sorted(f) for f in folds]


def make_family_folds(trials: Sequence[Trial]) -> list[list[int]]:
    """Leave-one-family-out: one fold per motion family (:func:`triax.datasets.family_of`),
    in the order of the families' names; a family is never split."""
    fams: dict[str, list[int]] = {}
    for i, t in enumerate(trials):
        fams.setdefault(family_of(t), []).append(i)
    if len(fams) < 2:
        raise ValueError(f"--folds family needs trials of at least two families, got "
                         f"{len(fams)} ({', '.join(fams)})")
    return [fams[f] for f in sorted(fams)]


FoldSpec = int | str


def parse_folds(text: str | int) -> list[FoldSpec]:
    """``--folds``: ``5``, ``family``, ``5,family`` (each scheme reported beside the others), or
    ``0`` (none)."""
    out: list[FoldSpec] = []
    for item in str(text).split(","):
        item = item.strip()
        if not item:
            continue  # "" (the list of no scheme, as tune() rejoins it)
        if item == "family":
            out.append("family")
        elif item.isdigit():
            if int(item):
                out.append(int(item))
        else:
            raise ValueError(f"--folds takes K (an integer), 'family' or a list of them, got "
                             f"{item!r}")
    return list(dict.fromkeys(out))


def fold_indices(trials: Sequence[Trial], spec: FoldSpec, seed: int = 0) -> list[list[int]]:
    return make_family_folds(trials) if spec == "family" else make_folds(trials, int(spec), seed)


def fold_label(spec: FoldSpec, n_folds: int) -> str:
    return (f"family-CV ({n_folds} families)" if spec == "family"
            else f"cross-validated ({n_folds} folds)")


def _params(variant: str, base: dict | None):
    from triax.services.estimate import filter_class

    return filter_class(variant).Params(**(base or {}))


def default_values(variant: str, dims: Sequence[Dim], base: dict | None = None) -> dict:
    params = _params(variant, base)
    return {d.name: getattr(params, d.name) for d in dims}


def group_means(trials: Sequence[Trial], metrics: Sequence[dict]) -> dict[str, dict]:
    from .offline import ordered_groups

    out = {}
    for g in ordered_groups(list(trials)):
        sel = [m for m, t in zip(metrics, trials, strict=True) if g in t.groups]
        out[g] = mean_metrics(sel)
    return out


def tune(variant: str, trials: Sequence[Trial], *, folds: FoldSpec | Sequence[FoldSpec] = 5,
         budget: int = 150, jobs: int = 1, seed: int = 0, align: bool = False,
         base: dict | None = None, log: TextIO | None = None, progress: bool = False,
         runner: Callable = run_filter, fixed: Sequence[str] = ()) -> dict:
    """Fit on all trials and cross-validate under each fold scheme of ``folds`` (K, "family",
    or a list); returns the report (see docs/evaluation.md). ``report["cross_validated"]`` is
    the first scheme's, ``report["cross_validations"]`` has every one by its name. ``fixed``:
    fields of the search space held at their start value (``base``'s, else the default)."""
    trials = list(trials)
    dims = searched(variant, fixed)
    specs = parse_folds(",".join(map(str, folds))) if isinstance(folds, (list, tuple)) \
        else parse_folds(folds)
    schemes = [(spec, fold_indices(trials, spec, seed)) for spec in specs]
    n_searches = sum(len(f) for _, f in schemes)
    total_budget = budget * (1 + n_searches) + 1 + n_searches
    bar = Progress(total_budget, log, bool(progress and log is not None))
    obj = Objective(variant, trials, jobs=jobs, align=align, base=base, runner=runner)
    phase = ["defaults"]
    obj.on_eval = lambda: bar.step(f"{variant} {phase[0]}")
    start = default_values(variant, dims, base)
    t0 = time.monotonic()
    cvs: dict[str, dict] = {}
    try:
        default_metrics = obj.metrics(start)
        phase[0] = "all trials"
        fit = pattern_search(obj, dims, start, budget=budget, seed=seed)
        in_sample = obj.metrics(fit.params)
        for spec, fold_idx in schemes:
            cvs[str(spec)] = _cross_validate(obj, trials, dims, start, fold_idx, spec,
                                             budget=budget, seed=seed, phase=phase)
    finally:
        obj.close()
        bar.clear()
    report = {
        "variant": variant,
        "trials": [t.name for t in trials],
        "families": {t.name: family_of(t) for t in trials},
        "search": {"dims": [d.__dict__ for d in dims], "budget": budget, "seed": seed,
                   "folds": len(schemes[0][1]) if schemes else 0,
                   "schemes": [str(s) for s, _ in schemes], "evaluations": obj.evaluations,
                   "seconds": time.monotonic() - t0, "start": start, "base": dict(base or {}),
                   "fixed": {f: getattr(_params(variant, base), f) for f in fixed},
                   "at_bounds": at_bounds(dims, fit.params)},
        "params": fit.params,
        "defaults": {"mean": mean_metrics(default_metrics),
                     "groups": group_means(trials, default_metrics)},
        "in_sample": {"mean": mean_metrics(in_sample), "groups": group_means(trials, in_sample),
                      "per_trial": dict(zip([t.name for t in trials], in_sample, strict=True))},
        "history": fit.history,
    }
    if cvs:
        report["cross_validated"] = next(iter(cvs.values()))
        report["cross_validations"] = cvs
    return report


def _cross_validate(obj: Objective, trials: list[Trial], dims, start: dict,
                    fold_idx: list[list[int]], spec: FoldSpec, *, budget: int, seed: int,
                    phase: list[str]) -> dict:
    """Each fold: search on the others from ``start``, score on the fold."""
    held: list[dict | None] = [None] * len(trials)
    fold_reports = []
    for k, idx in enumerate(fold_idx):
        phase[0] = f"{spec} fold {k + 1}/{len(fold_idx)}"
        train = [t for i, t in enumerate(trials) if i not in idx]
        test = [trials[i] for i in idx]
        r = pattern_search(lambda p, train=train: obj(p, train), dims, start,
                           budget=budget, seed=seed)
        ms = obj.metrics(r.params, test)
        for i, m in zip(idx, ms, strict=True):
            held[i] = m
        fold_reports.append({"held_out": [trials[i].name for i in idx],
                             "family": family_of(trials[idx[0]]) if spec == "family" else None,
                             "train_total_deg": r.score, "held_total_deg": total_of(ms),
                             "params": r.params, "evaluations": r.evaluations})
    cv = [m for m in held if m is not None]
    return {"scheme": str(spec), "label": fold_label(spec, len(fold_idx)),
            "mean": mean_metrics(cv), "groups": group_means(trials, cv),
            "per_trial": {t.name: m for t, m in zip(trials, held, strict=True)},
            "folds": fold_reports}


#: Groups shown in the text summary (all are in the JSON report).
REPORT_GROUPS = ("undisturbed", "disturbed", "tapping", "vibration", "stationary_magnet",
                 "attached_magnet")


def _schemes(report: dict) -> list[dict]:
    if "cross_validations" in report:
        return list(report["cross_validations"].values())
    return [report["cross_validated"]] if "cross_validated" in report else []


def format_report(report: dict) -> str:
    """The text summary ``triax tune`` prints."""
    v = report["variant"]
    rows = [("defaults", report["defaults"]), ("in-sample (fit on all)", report["in_sample"])]
    for cv in _schemes(report):
        rows.append((cv["label"], cv))
    groups = [g for g in REPORT_GROUPS if g in report["in_sample"]["groups"]]
    head = f"{'':27s} {'total':>7s} {'heading':>8s} {'incl':>6s}   " + " ".join(
        f"{g[:12]:>12s}" for g in groups)
    lines = [f"triax tune {v}: mean RMSE over {len(report['trials'])} trials (degrees)", head,
             "-" * len(head)]
    for label, r in rows:
        m = r["mean"]
        cells = " ".join(f"{r['groups'][g]['total_rmse_deg']:12.3f}" for g in groups)
        lines.append(f"{label:27s} {m['total_rmse_deg']:7.3f} {m['heading_rmse_deg']:8.3f} "
                     f"{m['inclination_rmse_deg']:6.3f}   {cells}")
    lines.append("")
    lines.append("parameters (fit on all trials):")
    bounds = report["search"].get("at_bounds", {})
    ranges = {d["name"]: (d["lo"], d["hi"]) for d in report["search"]["dims"]}
    for name, value in report["params"].items():
        end = bounds.get(name)
        note = "" if end is None else (
            f"  (at the {'top' if end == 'high' else 'bottom'} of its range "
            f"{ranges[name][0]:g}–{ranges[name][1]:g}: the best may lie beyond)")
        lines.append(f"  {name} = {value:.6g}{note}")
    for name, value in report["search"].get("fixed", {}).items():
        lines.append(f"  {name} = {value:.6g}  (fixed, not searched)")
    for cv in _schemes(report):
        lines.append("")
        lines.append(f"{cv['label']}: folds (fit on the others → held-out total):")
        for k, f in enumerate(cv["folds"]):
            lines.append(f"  {k + 1}: train {f['train_total_deg']:.3f} → held "
                         f"{f['held_total_deg']:.3f}  ({', '.join(f['held_out'])})")
    s = report["search"]
    lines.append(f"\n{s['evaluations']} evaluations in {s['seconds']:.0f} s")
    return "\n".join(lines) + "\n"
