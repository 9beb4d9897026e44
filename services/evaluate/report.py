"""``triax report``: figures and an RMS table from a recording, like the thesis's chapter 4.

Estimates (``triax/<rig>/attitude/<variant>``) are joined to the reference
(``triax/<rig>/reference``) by ``input_seq == reference seq``; the matched pairs are scored with
:func:`.metrics.evaluate_quats` (both taken body→NED → ENU, as the offline evaluator scores).
Only reference samples that are in the file are scored: an imported BROAD trial carries the
reference on its movement samples only, so the numbers are the offline evaluator's.

Per rig, as the thesis's figures: ``<rig>_roll.png``, ``<rig>_pitch.png``, ``<rig>_yaw.png``
(that angle of every variant over the reference, and every variant's error), and
``<rig>_error_cdf.png`` (the distribution of the total, roll, pitch and yaw errors of every
variant, with its 95th percentile). Per variant: ``<rig>_<variant>_angles.png`` (its roll, pitch,
yaw over the reference) and ``<rig>_<variant>_errors.png`` (its wrapped Z-Y-X errors). Plus
``report.md`` (the table and the figures) and ``report.json`` (the numbers). Needs matplotlib
(Agg).

**Declination**: the estimates' heading is magnetic, the reference's true north; as the live
evaluator does, the site's declination is added to every estimate's heading before scoring —
by default the one the run's evaluator used (``declination_deg`` of the recording's
EvaluationStats of that variant), or ``declination_deg`` given.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from triax.schemas import AttitudeEstimate, EvaluationStats, ReferenceAttitude

from triax.conventions import ned_to_enu, quat_from_axis_angle, quat_multiply, quat_to_euler
from triax.recording import LogReader

from .metrics import METRIC_KEYS, broad_errors, euler_errors, evaluate_quats

#: the records read: reference, estimates (and their batch forms), the evaluator's statistics
_WANTED = {s.SCHEMA_NAME for s in (ReferenceAttitude, ReferenceAttitude.BATCH, AttitudeEstimate,
                                   AttitudeEstimate.BATCH, EvaluationStats)}
ANGLES = ("roll", "pitch", "yaw")


@dataclass
class _Series:
    seq: list[int] = field(default_factory=list)
    t_ns: list[int] = field(default_factory=list)
    quat: list[list[float]] = field(default_factory=list)


@dataclass
class ReportData:
    """What the report uses of a recording, as arrays."""

    reference: dict[str, _Series] = field(default_factory=dict)  #: by rig
    estimates: dict[tuple[str, str], _Series] = field(default_factory=dict)  #: by (rig, var)
    #: the declination the run's evaluator scored each (rig, variant) with (degrees)
    declination: dict[tuple[str, str], float] = field(default_factory=dict)
    truncated: bool = False
    invalid: int = 0  #: messages that fail their schema (left out)
    reader: LogReader | None = None  #: for its ``defects``


def collect(path) -> ReportData:
    """Reference and estimates of one MCAP file (reads a truncated file up to its end; skips
    damaged chunks, see ``data.reader.defects``, and counts invalid messages)."""
    data = ReportData()
    reader = data.reader = LogReader(path)
    for rec in reader:
        if not rec.is_bus or rec.schema_name not in _WANTED:
            continue
        if rec.schema_name == EvaluationStats.SCHEMA_NAME:
            try:
                m = EvaluationStats.model_validate_json(rec.data)
            except ValueError:
                data.invalid += 1
                continue
            data.declination[(m.rig, m.variant)] = m.declination_deg
            continue
        cols = rec.batch()  # a batch's samples (or an older file's single message)
        if cols is None:
            data.invalid += 1
            continue
        _collect(data, cols)
    data.truncated = reader.truncated
    return data


def _collect(data: ReportData, cols) -> None:
    if cols.sample is ReferenceAttitude:
        s = data.reference.setdefault(cols.rig, _Series())
        s.seq.extend(np.asarray(cols.seq).tolist())
        s.t_ns.extend(np.asarray(cols.t_device_ns).tolist())
    else:
        s = data.estimates.setdefault((cols.rig, cols.variant), _Series())
        s.seq.extend(np.asarray(cols.input_seq).tolist())
        s.t_ns.extend(np.asarray(cols.input_t_device_ns).tolist())
    s.quat.extend(np.asarray(cols.quat_wxyz, dtype=float).tolist())


def join(est: _Series, ref: _Series) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_device_ns, q_est_ned, q_ref_ned) of the estimates whose input_seq has a reference."""
    index = {s: i for i, s in enumerate(ref.seq)}
    pairs = [(i, index[s]) for i, s in enumerate(est.seq) if s in index]
    if not pairs:
        return np.empty(0, dtype=np.int64), np.empty((0, 4)), np.empty((0, 4))
    ie, ir = (np.array(v) for v in zip(*pairs, strict=True))
    q_est = np.asarray(est.quat, dtype=float)[ie]
    q_ref = np.asarray(ref.quat, dtype=float)[ir]
    return np.asarray(ref.t_ns, dtype=np.int64)[ir], q_est, q_ref


def score(q_est_ned: np.ndarray, q_ref_ned: np.ndarray) -> dict:
    """The metric dict (:data:`.metrics.METRIC_KEYS`) of matched NED quaternions."""
    return evaluate_quats(ned_to_enu(q_est_ned), ned_to_enu(q_ref_ned))


def true_north(q_est_ned: np.ndarray, declination_deg: float) -> np.ndarray:
    """Estimates' magnetic heading turned to true north: ``q_z(δ) ⊗ q`` in NED."""
    if not declination_deg or not len(q_est_ned):
        return q_est_ned
    return quat_multiply(quat_from_axis_angle(np.array([0.0, 0.0, 1.0]),
                                              np.radians(declination_deg)), q_est_ned)


def _errors_deg(q_est_ned: np.ndarray, q_ref_ned: np.ndarray) -> dict[str, np.ndarray]:
    """Per-sample total, roll, pitch, yaw errors in degrees (the metrics' definitions)."""
    est, ref = ned_to_enu(q_est_ned), ned_to_enu(q_ref_ned)
    e = {**euler_errors(est, ref), "total": broad_errors(est, ref)["total"]}
    return {k: np.degrees(v) for k, v in e.items()}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot(path: Path, title: str, t_s, series: list[tuple[str, np.ndarray, dict]],
          ylabel: str) -> None:
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(10, 7))
    for k, (ax, name) in enumerate(zip(axes, ("roll", "pitch", "yaw"), strict=True)):
        for label, values, style in series:
            ax.plot(values[0], values[1][:, k], label=label, **style)
        ax.set_ylabel(f"{name} {ylabel}")
        ax.grid(True, alpha=0.3)
    axes[0].set_title(title)
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("time, s")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


@dataclass
class _Scored:
    """One variant's estimates and their matched pairs, for the figures."""

    variant: str
    t_s: np.ndarray  #: estimates' device time, s from the start
    euler_deg: np.ndarray  #: (N, 3) of the estimates (declination added)
    pair_t_s: np.ndarray  #: matched pairs' device time
    errors_deg: dict[str, np.ndarray]  #: total, roll, pitch, yaw errors of the pairs


def _plot_comparison(path: Path, rig: str, k: int, scored: list[_Scored], ref_t, ref_deg):
    """One angle of every variant over the reference (above), and their errors (below)."""
    plt = _pyplot()
    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(10, 6.5),
                                      gridspec_kw={"height_ratios": [3, 2]})
    if ref_t is not None:
        top.plot(ref_t, ref_deg[:, k], color="k", lw=1.6, ls="--", label="reference")
    for i, s in enumerate(scored):
        top.plot(s.t_s, s.euler_deg[:, k], lw=0.8, color=f"C{i}", label=s.variant)
        bottom.plot(s.pair_t_s, s.errors_deg[ANGLES[k]], lw=0.7, color=f"C{i}",
                    label=s.variant)
    top.set_ylabel(f"{ANGLES[k]}, °")
    bottom.set_ylabel(f"{ANGLES[k]} error, °")
    bottom.set_xlabel("time, s")
    top.set_title(f"{rig}: {ANGLES[k]} (Z-Y-X, NED) of every variant and the reference")
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
    top.legend(loc="upper right", ncol=3, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _plot_cdf(path: Path, rig: str, scored: list[_Scored]) -> None:
    """The distribution of |error| per variant: total, roll, pitch, yaw."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 4, sharey=True, figsize=(13, 4))
    for ax, name in zip(axes, ("total", *ANGLES), strict=True):
        for i, s in enumerate(scored):
            e = np.sort(np.abs(s.errors_deg[name][np.isfinite(s.errors_deg[name])]))
            if not len(e):
                continue
            p95 = float(np.percentile(e, 95))
            ax.plot(e, np.arange(1, len(e) + 1) / len(e), color=f"C{i}", lw=1.1,
                    label=f"{s.variant} (95 %: {p95:.2f}°)")
        ax.set_xlabel(f"|{name} error|, °")
        ax.set_xscale("log")
        ax.set_xlim(left=0.01)
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(loc="lower right", fontsize=7)
    axes[0].set_ylabel("fraction of samples")
    fig.suptitle(f"{rig}: error distribution (CDF) of every variant")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def make_report(path, out_dir, *, plots: bool = True, declination_deg: float | None = None,
                reader_out: list | None = None) -> dict:
    """Write the figures, ``report.md`` and ``report.json``; return the numbers
    ``{"<rig>/<variant>": metric dict}``. ``declination_deg``: added to the estimates' heading
    (default: what the run's evaluator used). ``reader_out`` receives the file's reader (its
    ``defects`` say what was skipped)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = collect(path)
    if reader_out is not None:
        reader_out.append(data.reader)
    results: dict[str, dict] = {}
    images: dict[str, list[str]] = {}
    by_rig: dict[str, list[_Scored]] = {}
    t0s: dict[str, int] = {}
    declinations: dict[str, float] = {}
    for (rig, variant), est in sorted(data.estimates.items()):
        name = f"{rig}/{variant}"
        ref = data.reference.get(rig)
        decl = declination_deg if declination_deg is not None else \
            data.declination.get((rig, variant), 0.0)
        declinations[name] = decl
        t_ns, q_est, q_ref = join(est, ref) if ref is not None else join(est, _Series())
        q_est = true_north(q_est, decl)
        results[name] = score(q_est, q_ref)
        if not plots:
            continue
        t0 = t0s.setdefault(rig, min([*est.t_ns[:1], *(ref.t_ns[:1] if ref else [])]))
        e_t = (np.asarray(est.t_ns) - t0) * 1e-9
        q_all = true_north(np.asarray(est.quat, dtype=float).reshape(-1, 4), decl)
        e_deg = np.degrees(quat_to_euler(q_all))
        errors = _errors_deg(q_est, q_ref) if len(t_ns) else \
            {k: np.empty(0) for k in ("total", *ANGLES)}
        by_rig.setdefault(rig, []).append(
            _Scored(variant, e_t, e_deg, (t_ns - t0) * 1e-9, errors))
        series = [(variant, (e_t, e_deg), {"lw": 0.8})]
        if ref is not None and ref.seq:
            r_t = (np.asarray(ref.t_ns) - t0) * 1e-9
            r_deg = np.degrees(quat_to_euler(np.asarray(ref.quat, dtype=float)))
            series.insert(0, ("reference", (r_t, r_deg), {"lw": 0.8, "color": "k",
                                                          "ls": "", "marker": ".", "ms": 1}))
        stem = f"{rig}_{variant}"
        files = [f"{stem}_angles.png"]
        _plot(out / files[0], f"{name}: Euler angles (Z-Y-X, NED)", e_t, series, "°")
        if len(t_ns):
            err_deg = np.stack([errors[a] for a in ANGLES], axis=-1)
            files.append(f"{stem}_errors.png")
            _plot(out / files[1], f"{name}: error against the reference", None,
                  [("error", ((t_ns - t0) * 1e-9, err_deg), {"lw": 0.8, "color": "C3"})], "°")
        images[name] = files
    comparisons: dict[str, list[str]] = {}
    for rig, scored in by_rig.items():
        ref = data.reference.get(rig)
        ref_t = ref_deg = None
        if ref is not None and ref.seq:
            ref_t = (np.asarray(ref.t_ns) - t0s[rig]) * 1e-9
            ref_deg = np.degrees(quat_to_euler(np.asarray(ref.quat, dtype=float)))
        files = []
        for k, angle in enumerate(ANGLES):
            files.append(f"{rig}_{angle}.png")
            _plot_comparison(out / files[-1], rig, k, scored, ref_t, ref_deg)
        if any(len(s.pair_t_s) for s in scored):
            files.append(f"{rig}_error_cdf.png")
            _plot_cdf(out / files[-1], rig, scored)
        comparisons[rig] = files
    (out / "report.json").write_text(json.dumps(
        {k: {**{m: (None if isinstance(v, float) and math.isnan(v) else v)
                for m, v in r.items()}, "declination_deg": declinations[k]}
         for k, r in results.items()}, indent=2))
    notes = [f"*The file is damaged: {line}.*" for line in data.reader.problems()]
    if data.invalid:
        notes.append(f"*{data.invalid} messages failed their schema and were left out.*")
    used = sorted({d for d in declinations.values() if d})
    if used:
        notes.append("*The estimates' heading is magnetic; the site's declination "
                     f"({', '.join(f'{d:g}°' for d in used)}, as the run's evaluator scored) "
                     "is added to it before scoring (`--declination` to change).*")
    (out / "report.md").write_text(format_markdown(path, results, images, data.truncated,
                                                   notes, comparisons))
    return results


def _f(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


def format_markdown(path, results: dict[str, dict], images: dict[str, list[str]],
                    truncated: bool = False, notes: list[str] = (),
                    comparisons: dict[str, list[str]] | None = None) -> str:
    lines = [f"# Report: {Path(path).name}", ""]
    if truncated:
        lines += ["*The file is truncated (not finalised); read up to its last complete "
                  "chunk.*", ""]
    for note in notes:
        lines += [note, ""]
    lines += ["RMS errors in degrees over the estimates matched to a reference sample "
              "(`input_seq` = reference `seq`); roll/pitch/yaw are wrapped Z-Y-X errors in NED, "
              "total/heading/inclination BROAD's quaternion errors.", "",
              "| variant | samples | total | heading | inclination | roll | pitch | yaw |",
              "|---|---|---|---|---|---|---|---|"]
    for name, m in results.items():
        cells = [_f(m[k]) for k in METRIC_KEYS[:6]]
        lines.append(f"| {name} | {m['samples']} | " + " | ".join(cells) + " |")
    lines.append("")
    for rig, files in (comparisons or {}).items():
        lines += [f"## {rig}: every variant against the reference", "",
                  "Each angle of every variant over the reference, with their errors below; "
                  "then the distribution of the errors (the fraction of samples whose error is "
                  "at most x).", ""]
        lines += [f"![{f}]({f})" for f in files]
        lines.append("")
    for name, files in images.items():
        lines.append(f"## {name}")
        lines.append("")
        lines += [f"![{f}]({f})" for f in files]
        lines.append("")
    return "\n".join(lines)
