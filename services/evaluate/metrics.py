"""Error metrics: BROAD's quaternion errors and the thesis's Euler-angle errors.

All functions are pure and vectorised over samples. Quaternions are scalar-first, body→earth.

BROAD (Laidig et al. 2021), in the **ENU** earth frame (z up), with ``q_err = q_est ⊗ q_ref⁻¹``:

- total error = rotation angle of ``q_err``;
- heading error = ``2·atan(|z/w|)`` of ``q_err`` (the rotation about the vertical);
- inclination error = ``2·acos(√(w² + z²))`` (what is left: the tilt error).

Euler errors (thesis): both quaternions in **NED**, Z-Y-X Euler angles
(:func:`triax.conventions.quat_to_euler`), difference wrapped into [−180°, 180°). With
``wrap_rule="zero"`` a sample whose raw difference exceeds 180° in magnitude (an error caused by
the ±180° wrap) scores 0 instead.

RMSE is taken over the scored samples: ``movement`` samples whose reference and estimate are both
finite. ``nan_outputs`` counts the estimate's non-finite samples over the whole trial.
"""

from __future__ import annotations

from collections import deque
from typing import Literal

import numpy as np

from triax.conventions import enu_to_ned, quat_conj, quat_multiply, quat_to_euler

WrapRule = Literal["wrap", "zero"]

#: The metric keys, in the order tables and the JSON contract use them.
METRIC_KEYS = (
    "total_rmse_deg",
    "heading_rmse_deg",
    "inclination_rmse_deg",
    "roll_rmse_deg",
    "pitch_rmse_deg",
    "yaw_rmse_deg",
    "samples",
    "nan_outputs",
)
#: Keys of the per-sample error arrays (radians) that :func:`sample_errors` returns.
ERROR_KEYS = ("total", "heading", "inclination", "roll", "pitch", "yaw")


def finite_quat(q: np.ndarray) -> np.ndarray:
    """Boolean mask of samples whose four components are finite and not all zero."""
    q = np.asarray(q, dtype=float)
    return np.isfinite(q).all(axis=-1) & (np.abs(q).sum(axis=-1) > 0)


def broad_errors(q_est_enu: np.ndarray, q_ref_enu: np.ndarray) -> dict[str, np.ndarray]:
    """Per-sample total / heading / inclination errors in radians (BROAD definitions, ENU)."""
    e = quat_multiply(q_est_enu, quat_conj(q_ref_enu))
    e = e / np.linalg.norm(e, axis=-1, keepdims=True)
    w, z = e[..., 0], e[..., 3]
    aw = np.abs(w)
    total = 2.0 * np.arctan2(np.linalg.norm(e[..., 1:], axis=-1), aw)
    with np.errstate(divide="ignore", invalid="ignore"):
        heading = 2.0 * np.arctan2(np.abs(z), aw)  # = 2·atan(|z/w|), safe at w = 0
    inclination = 2.0 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0.0, 1.0))
    return {"total": total, "heading": heading, "inclination": inclination}


def euler_errors(
    q_est_enu: np.ndarray, q_ref_enu: np.ndarray, wrap_rule: WrapRule = "wrap"
) -> dict[str, np.ndarray]:
    """Per-sample roll / pitch / yaw errors in radians, both quaternions taken to NED first."""
    if wrap_rule not in ("wrap", "zero"):
        raise ValueError(f"wrap_rule must be 'wrap' or 'zero', got {wrap_rule!r}")
    raw = quat_to_euler(enu_to_ned(q_est_enu)) - quat_to_euler(enu_to_ned(q_ref_enu))
    wrapped = (raw + np.pi) % (2.0 * np.pi) - np.pi
    if wrap_rule == "zero":
        wrapped = np.where(np.abs(raw) > np.pi, 0.0, wrapped)
    return {"roll": wrapped[..., 0], "pitch": wrapped[..., 1], "yaw": wrapped[..., 2]}


def sample_errors(
    q_est_enu: np.ndarray, q_ref_enu: np.ndarray, wrap_rule: WrapRule = "wrap"
) -> dict[str, np.ndarray]:
    """All six per-sample errors (radians), keys :data:`ERROR_KEYS`."""
    return {**broad_errors(q_est_enu, q_ref_enu), **euler_errors(q_est_enu, q_ref_enu, wrap_rule)}


class RunningRmse:
    """Sums of squares of the six errors, updated in chunks or sample by sample.

    ``update`` takes per-sample error arrays in radians (as :func:`sample_errors` returns) and an
    optional mask of samples to score; ``result`` gives the metric dict in degrees. Feeding a
    trial in pieces gives the same numbers as :func:`evaluate_quats` on the whole trial.
    """

    def __init__(self) -> None:
        self.sumsq = dict.fromkeys(ERROR_KEYS, 0.0)
        self.samples = 0
        self.nan_outputs = 0

    def update(self, errors: dict[str, np.ndarray], mask=None, nan_outputs: int = 0) -> None:
        n = np.size(errors["total"])
        m = np.ones(n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(n)
        for k in ERROR_KEYS:
            e = np.asarray(errors[k], dtype=float).reshape(n)[m]
            self.sumsq[k] += float(np.dot(e, e))
        self.samples += int(m.sum())
        self.nan_outputs += int(nan_outputs)

    def result(self) -> dict:
        out = {}
        for k in ERROR_KEYS:
            ms = self.sumsq[k] / self.samples if self.samples else np.nan
            out[f"{k}_rmse_deg"] = float(np.degrees(np.sqrt(ms)))
        out["samples"] = self.samples
        out["nan_outputs"] = self.nan_outputs
        return {k: out[k] for k in METRIC_KEYS}


class WindowSums:
    """Column sums of rows over the last ``window_s`` seconds of device time, exactly: the rows
    whose time lies in ``(newest − window_s, newest]``, ``newest`` given by the caller (the
    newest scored time, which may belong to another stream than this one).

    Rows are kept in the chunks they came in, oldest first, each with its sums; a chunk goes
    once all of it is older than the window. So memory is the window's rows plus at most one
    chunk, and :meth:`sums` costs one masked sum per chunk the window's edge cuts. Chunks may
    come out of time order (a row outside the window is never counted).
    """

    def __init__(self, window_s: float, width: int) -> None:
        self.window_ns = int(window_s * 1e9)
        self.width = width
        self._chunks: deque[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]] = deque()

    def add(self, t_ns: np.ndarray, rows: np.ndarray) -> None:
        """``t_ns`` (n,) device times, ``rows`` (n, width)."""
        t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if t.size:
            r = np.asarray(rows, dtype=float).reshape(t.size, self.width)
            self._chunks.append((int(t.min()), int(t.max()), t, r, r.sum(axis=0)))

    def prune(self, newest_ns: int) -> None:
        """Drop the chunks wholly older than the window that ends at ``newest_ns``."""
        cut = newest_ns - self.window_ns
        while self._chunks and self._chunks[0][1] <= cut:
            self._chunks.popleft()

    def sums(self, newest_ns: int) -> tuple[int, np.ndarray]:
        """(rows inside the window ending at ``newest_ns``, their column sums)."""
        cut = newest_ns - self.window_ns
        n, total = 0, np.zeros(self.width)
        for t_min, t_max, t, r, s in self._chunks:
            if t_min > cut and t_max <= newest_ns:
                n += t.size
                total += s
            else:
                keep = (t > cut) & (t <= newest_ns)
                n += int(keep.sum())
                total += r[keep].sum(axis=0)
        return n, total

    def clear(self) -> None:
        self._chunks.clear()

    def rows_kept(self) -> int:
        """Rows held (inside the window or in a chunk it still cuts): the memory bound's measure."""
        return sum(c[2].size for c in self._chunks)


def evaluate_quats(
    q_est_enu: np.ndarray,
    q_ref_enu: np.ndarray,
    movement=None,
    wrap_rule: WrapRule = "wrap",
) -> dict:
    """The metric dict (keys :data:`METRIC_KEYS`) of an estimate against a reference, both ENU.

    Scored samples: ``movement`` (all if None) where both quaternions are finite. Non-finite
    estimates are counted in ``nan_outputs`` (over all samples) and left out of the RMS.
    """
    q_est = np.asarray(q_est_enu, dtype=float).reshape(-1, 4)
    q_ref = np.asarray(q_ref_enu, dtype=float).reshape(-1, 4)
    if q_est.shape != q_ref.shape:
        raise ValueError(f"estimate {q_est.shape} and reference {q_ref.shape} differ in length")
    n = q_est.shape[0]
    mv = np.ones(n, dtype=bool) if movement is None else np.asarray(movement, bool).reshape(n)
    est_ok = finite_quat(q_est)
    mask = mv & est_ok & finite_quat(q_ref)
    acc = RunningRmse()
    errs = sample_errors(q_est[mask], q_ref[mask], wrap_rule)
    acc.update(errs, nan_outputs=int(n - est_ok.sum()))
    return acc.result()


def mean_metrics(dicts: list[dict]) -> dict:
    """Mean of metric dicts over trials: RMSEs averaged (NaNs ignored), counts summed."""
    out = {}
    for k in METRIC_KEYS:
        vals = [d[k] for d in dicts]
        if k in ("samples", "nan_outputs"):
            out[k] = int(sum(vals))
        else:
            arr = np.array(vals, dtype=float)
            out[k] = float(np.nanmean(arr)) if np.isfinite(arr).any() else float("nan")
    return out
