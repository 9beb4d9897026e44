"""Offline evaluation: trials × filters in-process, scored with :mod:`.metrics`.

Each filter is constructed per trial with the trial's rate in the ENU frame (the reference's
frame), run causally over the whole trial with :meth:`run`, and scored on the trial's movement
samples. With ``align=True`` the constant rotations ``q_E``/``q_S`` (:mod:`.align`) are estimated
on the scored samples first and applied to the estimate (an optimistic, non-causal score that
removes reference-frame and mounting offsets).
"""

from __future__ import annotations

import functools
import math
import sys
import textwrap
import time
from collections.abc import Callable, Iterable
from typing import TextIO

import numpy as np

from triax.datasets import Trial

from .align import align as estimate_alignment
from .metrics import WrapRule, evaluate_quats, finite_quat, mean_metrics

#: Groups shown first, in this order, when trials belong to them.
_GROUP_ORDER = ("all_trials", "undisturbed", "disturbed")


def resolve_filters(spec: str | Iterable[str], skipped: list[str] | None = None) -> list[str]:
    """Filter names from ``"all"`` (our variants that import), ``"peers"``, or names.

    Raises ``KeyError`` for an unknown name and ``ModuleNotFoundError`` for a peer whose extra is
    missing (when named explicitly). Variants that ``"all"`` skipped because they do not import
    are appended to ``skipped`` as ``"name: reason"``.
    """
    from triax.services.estimate import PEERS, VARIANTS, filter_class

    items = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else list(spec)
    items = [s for s in items if s]
    if not items:
        raise KeyError("no filter given")
    names: list[str] = []
    for item in items:
        if item == "all":
            for v in VARIANTS:
                try:
                    filter_class(v)
                except ImportError as exc:  # not (yet) importable: "all" means what exists
                    if skipped is not None:
                        skipped.append(f"{v}: {exc}")
                    continue
                names.append(v)
        elif item == "peers":
            names.extend(PEERS)
        else:
            filter_class(item)  # KeyError for an unknown name
            names.append(item)
    for name in names:
        if name in PEERS:  # peers import their package when constructed: fail early and clearly
            filter_class(name)(100.0)
    out = list(dict.fromkeys(names))
    if not out:
        raise KeyError(f"no importable filter in {spec!r}")
    return out


def run_filter(name: str, trial: Trial, params=None, *, mag_delay_s: float = 0.0) -> np.ndarray:
    """The filter's body→ENU estimate over the whole trial, (N, 4).

    ``mag_delay_s`` > 0: the magnetometer lags the gyro by that much. Our variants compensate it
    at their input (parameter ``mag_delay_s``); for a peer the same compensation
    (:func:`~triax.services.estimate.kernels.compensate_mag_delay`) is applied to the
    magnetometer before it is fed, so every filter can be compared with it.
    """
    from triax.services.estimate import VARIANTS, make_filter
    from triax.services.estimate.base import sample_intervals
    from triax.services.estimate.kernels import compensate_mag_delay
    from triax.services.estimate.params_file import with_mag_delay

    mag = trial.mag
    if mag_delay_s and name in VARIANTS:
        params = with_mag_delay(params, mag_delay_s)
    elif mag_delay_s and mag is not None:
        dts = sample_intervals(len(trial.gyr), trial.rate_hz, trial.timestamps_s)
        mag = compensate_mag_delay(trial.gyr, mag, dts, mag_delay_s)
    f = make_filter(name, trial.rate_hz, params, frame="ENU")
    res = f.run(trial.gyr, trial.acc, mag, rate_hz=trial.rate_hz,
                timestamps_s=trial.timestamps_s)
    return np.asarray(res.quat, dtype=float)


def score_trial(
    q_est_enu: np.ndarray, trial: Trial, *, align: bool = False, wrap_rule: WrapRule = "wrap"
) -> tuple[dict, dict | None]:
    """Metric dict (and alignment dict when ``align``) of one estimate on one trial."""
    alignment = None
    q = q_est_enu
    if align:
        mask = trial.movement & finite_quat(q_est_enu) & finite_quat(trial.quat_ref_enu)
        if mask.sum() >= 3:
            a = estimate_alignment(q_est_enu, trial.quat_ref_enu, mask)
            q = a.apply(q_est_enu)
            alignment = a.as_dict()
        else:
            nan = float("nan")
            alignment = {"q_E": [nan] * 4, "q_S": [nan] * 4, "q_E_angle_deg": nan,
                         "q_S_angle_deg": nan, "residual_deg": nan}
    return evaluate_quats(q, trial.quat_ref_enu, trial.movement, wrap_rule), alignment


def ordered_groups(trials: list[Trial]) -> list[str]:
    """Every group of the trials: all/undisturbed/disturbed first, then in order of first
    appearance — those named ``kind:value`` (the sim suite's ``errors:consumer``…) kept
    together by kind."""
    seen: list[str] = []
    for t in trials:
        for g in t.groups:
            if g not in seen:
                seen.append(g)
    first = [g for g in _GROUP_ORDER if g in seen]
    rest = [g for g in seen if g not in first]
    kinds = list(dict.fromkeys(g.split(":")[0] if ":" in g else g for g in rest))
    rest.sort(key=lambda g: kinds.index(g.split(":")[0] if ":" in g else g))
    return first + rest


class Progress:
    """A one-line text progress bar on a TTY; silent otherwise."""

    def __init__(self, total: int, stream: TextIO, enabled: bool):
        self.total, self.done, self.stream = max(total, 1), 0, stream
        self.enabled = enabled
        self.t0 = time.monotonic()

    def step(self, label: str) -> None:
        self.done += 1
        if not self.enabled:
            return
        width = 30
        fill = round(width * self.done / self.total)
        el = time.monotonic() - self.t0
        self.stream.write(f"\r[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} "
                          f"{el:5.0f}s {label[:40]:<40}")
        self.stream.flush()

    def clear(self) -> None:
        if self.enabled:
            self.stream.write("\r" + " " * 100 + "\r")
            self.stream.flush()


def evaluate(
    trials: list[Trial],
    filters: list[str],
    *,
    align: bool = False,
    wrap_rule: WrapRule = "wrap",
    params: dict[str, object] | None = None,
    progress: bool | None = None,
    log: TextIO | None | str = "stderr",
    runner: Callable[[str, Trial, object], np.ndarray] = run_filter,
    mag_delay_s: float = 0.0,
) -> dict:
    """Score every filter on every trial; returns the JSON contract (see docs/evaluation.md).

    ``progress``: draw a bar on ``log`` (default: when ``log`` is a TTY). A line per trial is
    written to ``log`` (default: the current ``sys.stderr``) either way; ``log=None`` silences
    everything.
    """
    if not trials:
        raise ValueError("no trials to evaluate")
    if not filters:
        raise ValueError("no filters to evaluate")
    if mag_delay_s:
        runner = functools.partial(runner, mag_delay_s=mag_delay_s)
    params = params or {}
    if log == "stderr":
        log = sys.stderr
    if progress is None:
        progress = log is not None and hasattr(log, "isatty") and log.isatty()
    bar = Progress(len(trials) * len(filters), log, bool(progress and log is not None))
    out: dict = {"filters": list(filters), "trials": {}, "groups": {}, "mean": {}}
    alignment: dict = {}
    runtime: dict = {}
    for trial in trials:
        per: dict = {}
        for name in filters:
            t0 = time.perf_counter()
            q = runner(name, trial, params.get(name))
            runtime.setdefault(trial.name, {})[name] = time.perf_counter() - t0
            metrics, al = score_trial(q, trial, align=align, wrap_rule=wrap_rule)
            per[name] = metrics
            if al is not None:
                alignment.setdefault(trial.name, {})[name] = al
            bar.step(f"{trial.name} {name}")
        out["trials"][trial.name] = per
        if log is not None:
            bar.clear()
            cells = ", ".join(f"{n} {m['total_rmse_deg']:.2f}°" for n, m in per.items())
            warn = "" if trial.reference_frame_known or align else \
                "    (reference frame unknown: use --align)\n"
            log.write(_wrap(f"{trial.name} ({len(trial)} samples), total RMSE: {cells}")
                      + "\n" + warn)
            log.flush()
    bar.clear()
    for g in ordered_groups(trials):
        members = [t.name for t in trials if g in t.groups]
        out["groups"][g] = {
            f: mean_metrics([out["trials"][t][f] for t in members]) for f in filters
        }
    out["mean"] = {f: mean_metrics([out["trials"][t.name][f] for t in trials]) for f in filters}
    out["group_members"] = {g: [t.name for t in trials if g in t.groups] for g in out["groups"]}
    out["settings"] = {"align": bool(align), "wrap_rule": wrap_rule, "frame": "ENU",
                       "mag_delay_s": float(mag_delay_s)}
    out["runtime_s"] = runtime
    if align:
        out["alignment"] = alignment
    return out


# -- output -------------------------------------------------------------------------------------


def _fmt(v, nd=2) -> str:
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


#: The table's columns: BROAD's total, heading and inclination errors, the Z-Y-X Euler errors.
_COLUMNS = (("total", "total_rmse_deg"), ("heading", "heading_rmse_deg"),
            ("incl.", "inclination_rmse_deg"), ("roll", "roll_rmse_deg"),
            ("pitch", "pitch_rmse_deg"), ("yaw", "yaw_rmse_deg"))
WIDTH = 100  #: every line of the report fits a terminal this wide (--json has everything)


def _wrap(text: str) -> str:
    return textwrap.fill(text, WIDTH, subsequent_indent="    ", break_on_hyphens=False,
                         break_long_words=False)


def format_table(title: str, rows: dict[str, dict[str, dict]], filters: list[str]) -> str:
    """Plain text, one block per key of ``rows`` (a trial, a group): a row per filter, a
    column per metric; at most :data:`WIDTH` characters a line."""
    name_w = max(len("filter"), *(len(f) for f in filters))
    header = "  " + "filter".ljust(name_w) + "".join(f"{c:>9}" for c, _ in _COLUMNS)
    lines = [title]
    for key, per in rows.items():
        lines += ["", key[:WIDTH], header]
        for f in filters:
            lines.append(("  " + f.ljust(name_w) + "".join(
                f"{_fmt(per[f][k]):>9}" for _, k in _COLUMNS))[:WIDTH])
    return "\n".join(lines)


def format_group_summary(result: dict, metric: str = "total_rmse_deg") -> str:
    """One line per group, one column per filter (``metric``), and each filter ÷ ``vqf`` on
    the mean when vqf was run: the whole comparison at a glance, for any source."""
    filters = result["filters"]
    name_w = min(28, max(len("group (trials)"), *(len(g) + 5 for g in result["groups"])))
    col = max(8, min(14, (WIDTH - name_w - 2) // max(len(filters), 1)))
    shown = filters[: (WIDTH - name_w - 2) // col]
    head = "  " + "group (trials)".ljust(name_w) + "".join(f"{f[:col - 1]:>{col}}" for f in shown)
    lines = [f"Per group, {metric.replace('_rmse_deg', '')} RMSE (mean of the trials')", head]
    members = result.get("group_members", {})
    rows = dict(result["groups"])
    rows.setdefault("all_trials", result["mean"])
    for g, per in rows.items():
        label = f"{g} ({len(members.get(g, result['trials']))})"
        lines.append("  " + label[:name_w].ljust(name_w) + "".join(
            f"{_fmt(per[f][metric]):>{col}}" for f in shown))
    if "vqf" in filters:
        ref = result["mean"]["vqf"][metric]
        lines.append("  " + "÷ vqf (all)".ljust(name_w) + "".join(
            f"{_fmt(result['mean'][f][metric] / ref if ref else float('nan')):>{col}}"
            for f in shown))
    return "\n".join(lines)


def format_report(result: dict) -> str:
    """The text report (every line at most :data:`WIDTH` wide; ``--json`` has everything)."""
    filters = result["filters"]
    parts = [
        "RMSE in degrees. total, heading, incl.: BROAD's quaternion errors; roll, pitch, yaw:\n"
        "Z-Y-X Euler errors (wrapped). Scored on each trial's movement samples.",
        format_table("Per trial", result["trials"], filters),
        format_table("Per group (mean of the trials' RMSEs)", result["groups"], filters),
        format_table(f"Mean over {len(result['trials'])} trials",
                     {"mean": {f: result["mean"][f] for f in filters}}, filters),
        format_group_summary(result),
        format_group_summary(result, "inclination_rmse_deg"),
    ]
    if "alignment" in result:
        rows = []
        for trial, per in result["alignment"].items():
            for f, a in per.items():
                rows.append(textwrap.fill(
                    f"{trial}  {f}: q_E {_fmt(a['q_E_angle_deg'])}°, q_S "
                    f"{_fmt(a['q_S_angle_deg'])}°, residual {_fmt(a['residual_deg'])}°"))
        parts.append("Alignment (rotation angles of q_E, q_S; residual RMS)\n" + "\n".join(rows))
    if result.get("skipped_trials"):
        n_bad = len(result['skipped_trials'])
        parts.append(f"Not scored: {n_bad} trial{'s' * (n_bad != 1)} could not be read "
                     "(the means above leave them out)\n"
                     + "\n".join(_wrap(f"{name}: {why}")
                                 for name, why in sorted(result["skipped_trials"].items())))
    return "\n\n".join(parts) + "\n"


def to_jsonable(obj):
    """NaN/inf → None (strict JSON), numpy scalars → Python."""
    if isinstance(obj, dict):
        return {k: to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
