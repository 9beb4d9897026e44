"""``triax report``: figures and an RMS table from a recording, like the thesis's chapter 4.

Estimates (``triax/<rig>/attitude/<variant>``) are joined to the reference
(``triax/<rig>/reference``) by ``input_seq == reference seq``; the matched pairs are scored with
:func:`.metrics.evaluate_quats` (both taken body→NED → ENU, as the offline evaluator scores).
Only reference samples that are in the file are scored: an imported BROAD trial carries the
reference on its movement samples only, so the numbers are the offline evaluator's.

Per variant: ``<rig>_<variant>_angles.png`` (roll, pitch, yaw of the estimate over the
reference, degrees vs seconds) and ``<rig>_<variant>_errors.png`` (the wrapped Z-Y-X errors),
plus ``report.md`` (the table) and ``report.json`` (the numbers). Needs matplotlib (Agg).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from triax.schemas import AttitudeEstimate, ReferenceAttitude

from triax.conventions import ned_to_enu, quat_to_euler
from triax.recording import LogReader

from .metrics import METRIC_KEYS, euler_errors, evaluate_quats

_REF = ReferenceAttitude.SCHEMA_NAME
_EST = AttitudeEstimate.SCHEMA_NAME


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
    truncated: bool = False
    invalid: int = 0  #: messages that fail their schema (left out)
    reader: LogReader | None = None  #: for its ``defects``


def collect(path) -> ReportData:
    """Reference and estimates of one MCAP file (reads a truncated file up to its end; skips
    damaged chunks, see ``data.reader.defects``, and counts invalid messages)."""
    data = ReportData()
    reader = data.reader = LogReader(path)
    schemas = {_REF: ReferenceAttitude, _EST: AttitudeEstimate}
    for rec in reader:
        if not rec.is_bus or rec.schema_name not in schemas:
            continue
        try:
            m = schemas[rec.schema_name].model_validate_json(rec.data)
        except ValueError:
            data.invalid += 1
            continue
        if isinstance(m, ReferenceAttitude):
            s = data.reference.setdefault(m.rig, _Series())
            s.seq.append(m.seq)
            s.t_ns.append(m.t_device_ns)
        else:
            s = data.estimates.setdefault((m.rig, m.variant), _Series())
            s.seq.append(m.input_seq)
            s.t_ns.append(m.input_t_device_ns)
        s.quat.append(list(m.quat_wxyz))
    data.truncated = reader.truncated
    return data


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


def _plot(path: Path, title: str, t_s, series: list[tuple[str, np.ndarray, dict]],
          ylabel: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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


def make_report(path, out_dir, *, plots: bool = True,
                reader_out: list | None = None) -> dict:
    """Write the figures, ``report.md`` and ``report.json``; return the numbers
    ``{"<rig>/<variant>": metric dict}``. ``reader_out`` receives the file's reader (its
    ``defects`` say what was skipped)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = collect(path)
    if reader_out is not None:
        reader_out.append(data.reader)
    results: dict[str, dict] = {}
    images: dict[str, list[str]] = {}
    for (rig, variant), est in sorted(data.estimates.items()):
        name = f"{rig}/{variant}"
        ref = data.reference.get(rig)
        t_ns, q_est, q_ref = join(est, ref) if ref is not None else join(est, _Series())
        results[name] = score(q_est, q_ref)
        if not plots:
            continue
        t0 = min([*est.t_ns[:1], *(ref.t_ns[:1] if ref else [])])
        e_t = (np.asarray(est.t_ns) - t0) * 1e-9
        e_deg = np.degrees(quat_to_euler(np.asarray(est.quat, dtype=float).reshape(-1, 4)))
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
            err = euler_errors(ned_to_enu(q_est), ned_to_enu(q_ref))
            err_deg = np.degrees(np.stack([err["roll"], err["pitch"], err["yaw"]], axis=-1))
            files.append(f"{stem}_errors.png")
            _plot(out / files[1], f"{name}: error against the reference", None,
                  [("error", ((t_ns - t0) * 1e-9, err_deg), {"lw": 0.8, "color": "C3"})], "°")
        images[name] = files
    (out / "report.json").write_text(json.dumps(
        {k: {m: (None if isinstance(v, float) and math.isnan(v) else v) for m, v in r.items()}
         for k, r in results.items()}, indent=2))
    notes = [f"*The file is damaged: {line}.*" for line in data.reader.problems()]
    if data.invalid:
        notes.append(f"*{data.invalid} messages failed their schema and were left out.*")
    (out / "report.md").write_text(format_markdown(path, results, images, data.truncated,
                                                   notes))
    return results


def _f(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


def format_markdown(path, results: dict[str, dict], images: dict[str, list[str]],
                    truncated: bool = False, notes: list[str] = ()) -> str:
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
    for name, files in images.items():
        lines.append(f"## {name}")
        lines.append("")
        lines += [f"![{f}]({f})" for f in files]
        lines.append("")
    return "\n".join(lines)
