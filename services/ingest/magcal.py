"""Magnetometer hard- and soft-iron calibration (ellipsoid fit).

Model: ``m_raw = S·m + b`` (soft iron S, hard iron b). The fit finds the ellipsoid through the
raw points and returns ``m = A·(m_raw − b)`` mapping it onto a sphere of radius ``field_gauss``
(the mean field magnitude unless given). The thesis fitted offsets only (``b``); that is
``fit(..., offsets_only=True)`` here.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from triax.schemas.magcal import FILE_KIND, calibration_file


@dataclass(frozen=True)
class MagCalibration:
    offset_gauss: np.ndarray  # b, (3,)
    matrix: np.ndarray  # A, (3, 3)
    field_gauss: float = 0.0
    rms_residual_gauss: float = 0.0
    n_points: int = 0
    method: str = "ellipsoid"

    def apply(self, m_raw) -> np.ndarray:
        m = np.asarray(m_raw, dtype=float)
        return (m - self.offset_gauss) @ self.matrix.T

    @classmethod
    def identity(cls) -> MagCalibration:
        return cls(np.zeros(3), np.eye(3), method="identity")

    def to_dict(self) -> dict:
        return calibration_file(self.offset_gauss, self.matrix, self.field_gauss,
                                self.rms_residual_gauss, self.n_points, self.method)

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path) -> MagCalibration:
        d = json.loads(Path(path).read_text())
        if d.get("kind") != FILE_KIND:
            raise ValueError(f"{path}: not a triax magnetometer calibration file")
        off = np.asarray(d["offset_gauss"], dtype=float)
        mat = np.asarray(d["matrix"], dtype=float)
        if off.shape != (3,) or mat.shape != (3, 3) or not np.all(np.isfinite(mat)):
            raise ValueError(f"{path}: offset must be 3 numbers and matrix 3×3")
        return cls(off, mat, float(d.get("field_gauss", 0.0)),
                   float(d.get("rms_residual_gauss", 0.0)), int(d.get("n_points", 0)),
                   str(d.get("method", "ellipsoid")))


def run_calibration(folder, rig: str, run_id: str) -> Path | None:
    """The newest calibration the recorder saved for ``rig`` in run ``run_id`` in ``folder``
    (``*_magcal_<rig>.json`` with that ``run_id``), or None."""
    if not run_id or not folder:
        return None
    found = []
    for path in Path(folder).glob(f"*_magcal_{rig}.json"):
        try:
            if json.loads(path.read_text()).get("run_id") == run_id:
                found.append((path.stat().st_mtime, path))
        except (OSError, ValueError, AttributeError):
            continue
    return max(found)[1] if found else None


def fit(points, field_gauss: float | None = None, offsets_only: bool = False) -> MagCalibration:
    """Least-squares ellipsoid (or sphere, ``offsets_only``) through raw magnetometer points."""
    p = np.asarray(points, dtype=float)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < (4 if offsets_only else 9) * 3:
        raise ValueError(f"too few magnetometer points for a fit: {len(p)}")
    x, y, z = p.T
    if offsets_only:
        # |m − b|² = r²  →  2b·m + (r² − |b|²) = |m|²
        a = np.column_stack([2 * x, 2 * y, 2 * z, np.ones_like(x)])
        sol, *_ = np.linalg.lstsq(a, x * x + y * y + z * z, rcond=None)
        b = sol[:3]
        radius = np.sqrt(sol[3] + b @ b)
        scale = (field_gauss or radius) / radius
        cal_a = np.eye(3) * scale
    else:
        # general quadric  m·M·m + 2 v·m = 1 (fitted as a linear system)
        d = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z,
                             2 * x, 2 * y, 2 * z])
        sol, *_ = np.linalg.lstsq(d, np.ones_like(x), rcond=None)
        mq = np.array([[sol[0], sol[3], sol[4]], [sol[3], sol[1], sol[5]],
                       [sol[4], sol[5], sol[2]]])
        v = sol[6:9]
        b = -np.linalg.solve(mq, v)
        k = 1.0 + b @ mq @ b
        e = mq / k  # (m−b)ᵀ E (m−b) = 1
        w, vecs = np.linalg.eigh(e)
        if np.any(w <= 0):
            raise ValueError("the points do not describe an ellipsoid (rotate the sensor "
                             "through more orientations)")
        sqrt_e = vecs @ np.diag(np.sqrt(w)) @ vecs.T  # symmetric: maps ellipsoid → unit sphere
        radii = 1.0 / np.sqrt(w)
        target = field_gauss or float(np.cbrt(np.prod(radii)))
        cal_a = target * sqrt_e
        scale = target
    cal = MagCalibration(b, cal_a, float(field_gauss or (scale if not offsets_only
                                                          else radius * scale)))
    resid = np.linalg.norm(cal.apply(p), axis=1) - cal.field_gauss
    return MagCalibration(b, cal_a, cal.field_gauss, float(np.sqrt(np.mean(resid ** 2))),
                          len(p), "offsets" if offsets_only else "ellipsoid")


# ---- self-calibration while the sensor turns ---------------------------------------------------
def _sym(p) -> np.ndarray:
    a, b, c, d, e, f = p
    return np.array([[a, d, e], [d, b, f], [e, f, c]])


def offset_uncertainty(cal: MagCalibration, points) -> np.ndarray:
    """1σ of the fitted hard-iron offset per axis (gauss), from the geometric residuals
    ``‖A(m − b)‖ − field`` linearised at the fit: ``σ²·(JᵀJ)⁻¹`` over the 9 parameters (b and the
    symmetric A). Large along an axis the directions do not span (a sensor turned about one
    axis only determines nothing along it). ``inf`` when the fit is not determined at all."""
    p = np.asarray(points, dtype=float)
    a = cal.matrix
    x0 = np.concatenate([cal.offset_gauss, [a[0, 0], a[1, 1], a[2, 2], a[0, 1], a[0, 2],
                                            a[1, 2]]])

    def residuals(x):
        return np.linalg.norm((p - x[:3]) @ _sym(x[3:]).T, axis=1) - cal.field_gauss

    r0 = residuals(x0)
    jac = np.empty((len(p), 9))
    for i in range(9):
        h = 1e-7 * max(1.0, abs(x0[i]))
        dx = np.zeros(9)
        dx[i] = h
        jac[:, i] = (residuals(x0 + dx) - r0) / h
    s2 = float(r0 @ r0) / max(1, len(p) - 9)
    try:
        cov = s2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return np.full(3, np.inf)
    var = np.diag(cov)[:3]
    return np.where(var >= 0, np.sqrt(np.abs(var)), np.inf)


@dataclass(frozen=True)
class AutoCalSettings:
    """When a self-calibration is tried, and when it is good enough to apply. Ratios are of
    the field's magnitude (any unit)."""

    cells_per_face: int = 4  #: the sphere of directions in 6·k² cells (k = 4: ~20° each)
    points_per_cell: int = 3  #: a cell counts as covered with this many samples
    max_points_per_cell: int = 100  #: the newest this many are kept per cell (bounded memory)
    min_coverage: float = 0.2  #: fraction of cells covered before a fit is tried
    min_points: int = 300
    refit_s: float = 5.0  #: seconds of sensor time between fits
    max_residual: float = 0.01  #: RMS of ‖m‖ − field after calibration (noise: ~0.3 %)
    max_residual_p99: float = 0.03  #: its 99th percentile: a field disturbance
    max_offset_sd: float = 0.003  #: 1σ of each offset component: the directions determine it
    max_axis_ratio: float = 1.5  #: soft iron: longest / shortest axis of the ellipsoid
    disturbance_gate: float = 0.15  #: a sample this far off the median norm is not collected


def direction_cell(m, k: int) -> int:
    """The cube-map cell (0 … 6k² − 1, equal angles on each face) of direction ``m``."""
    x, y, z = (float(v) for v in m)
    ax = max(range(3), key=lambda i: abs((x, y, z)[i]))
    v = (x, y, z)
    big = abs(v[ax])
    u1, u2 = v[(ax + 1) % 3] / big, v[(ax + 2) % 3] / big
    face = 2 * ax + (v[ax] > 0)

    def index(u: float) -> int:
        return min(k - 1, max(0, int((math.atan(u) / (math.pi / 4) + 1) / 2 * k)))

    return (face * k + index(u1)) * k + index(u2)


@dataclass(frozen=True)
class Refusal:
    """Why a fit was not applied, in words a user can act on."""

    kind: str  #: the reason's name: the same kind again is no news (ingest logs each change)
    text: str  #: what was wrong, with the numbers, then what to do
    restart: bool = False  #: the samples were not of one field: the collection starts afresh


class AutoCalibrator:
    """Collects raw magnetometer samples while the sensor turns, fits hard and soft iron
    (:func:`fit`) once their directions cover enough of the sphere, and hands out the accepted
    calibration; keeps collecting and refits every ``refit_s`` of sensor time, replacing the
    calibration only by a better-determined one. Pure: samples in, calibrations out.

    A fit is **refused** (never applied; the reason in ``last_refusal``) when the directions
    do not determine it (an offset's 1σ over ``max_offset_sd``, or a degenerate ellipsoid), the
    calibrated norm scatters (``max_residual``) or has outliers (``max_residual_p99``: the field
    was disturbed while collecting — the collection then starts afresh), or the soft iron is
    implausible (``max_axis_ratio``). Samples far off the median norm (``disturbance_gate``)
    are not collected but counted (``disturbed``).
    """

    def __init__(self, settings: AutoCalSettings | None = None) -> None:
        self.s = settings or AutoCalSettings()
        self.cells: dict[int, deque] = {}
        self.calibration: MagCalibration | None = None
        self.offset_sd: np.ndarray | None = None  #: of the applied calibration
        self.fits = 0  #: accepted fits
        self.refusals = 0
        self.disturbed = 0
        self.last_refusal: str | None = None
        self.last_refusal_kind: str | None = None  #: None again once a fit is accepted
        self.resumed = False  #: started from this run's saved fit (:meth:`resume`)
        self.collected = 0
        self._norms: deque = deque(maxlen=501)
        self._median = 0.0  #: of the recent norms, updated every 50 samples
        self._off_norm = 0  #: consecutive samples off the median
        self._next_fit_ns: int | None = None

    @property
    def n_cells(self) -> int:
        return 6 * self.s.cells_per_face ** 2

    @property
    def coverage(self) -> float:
        """Fraction of the sphere's cells with enough samples."""
        full = sum(1 for c in self.cells.values() if len(c) >= self.s.points_per_cell)
        return full / self.n_cells

    @property
    def n_points(self) -> int:
        return sum(len(c) for c in self.cells.values())

    def points(self) -> np.ndarray:
        return np.array([p for c in self.cells.values() for p in c], dtype=float).reshape(-1, 3)

    def resume(self, cal: MagCalibration) -> None:
        """Start from a calibration this run already fitted (a restarted ingest): applied
        from the first sample; any accepted fit replaces it."""
        self.calibration, self.offset_sd = cal, None
        self.resumed = True

    def apply(self, m_raw):
        """The calibrated field, or ``m_raw`` while no calibration is accepted."""
        return m_raw if self.calibration is None else self.calibration.apply(m_raw)

    def add(self, m_raw, t_ns: int) -> bool:
        """One raw sample at sensor time ``t_ns``; True when a new calibration was accepted."""
        m = tuple(float(v) for v in m_raw)
        n = math.sqrt(m[0] ** 2 + m[1] ** 2 + m[2] ** 2)
        if not math.isfinite(n) or n == 0.0:
            return False
        if self._median > 0.0 and abs(n / self._median - 1.0) > self.s.disturbance_gate:
            self.disturbed += 1
            self._off_norm += 1
            if self._off_norm >= self._norms.maxlen:  # not a passing disturbance: a new field
                self._norms.clear()
                self._median = 0.0
            return False
        self._off_norm = 0
        self._norms.append(n)
        if (self.collected + self.disturbed) % 50 == 0:
            self._median = float(np.median(self._norms))
        cell = self.cells.get(c := direction_cell(m, self.s.cells_per_face))
        if cell is None:
            cell = self.cells[c] = deque(maxlen=self.s.max_points_per_cell)
        cell.append(m)
        self.collected += 1
        if self._next_fit_ns is None:
            self._next_fit_ns = t_ns
        if t_ns < self._next_fit_ns or self.n_points < self.s.min_points \
                or self.coverage < self.s.min_coverage:
            return False
        self._next_fit_ns = t_ns + int(self.s.refit_s * 1e9)
        return self._try_fit()

    def _try_fit(self) -> bool:
        pts = self.points()
        try:
            cal = fit(pts)
        except (ValueError, np.linalg.LinAlgError):
            return self._refuse(Refusal(
                "undetermined", "the directions seen so far do not determine an ellipsoid yet: "
                "turn the sensor through more orientations"))
        refusal, sd = judge(cal, pts, self.s)
        if refusal is not None:
            if refusal.restart:
                self.cells.clear()  # those samples are not of one field: start afresh
            return self._refuse(refusal)
        if self.offset_sd is not None and sd.max() > self.offset_sd.max():
            return False  # not better determined than the one applied: keep that one
        self.calibration, self.offset_sd = cal, sd
        self.fits += 1
        self.last_refusal_kind = None
        return True

    def _refuse(self, refusal: Refusal) -> bool:
        self.refusals += 1
        self.last_refusal = refusal.text
        self.last_refusal_kind = refusal.kind
        return False


def judge(cal: MagCalibration, points, s: AutoCalSettings) -> tuple[Refusal | None, np.ndarray]:
    """Why ``cal`` (fitted to ``points``) must not be applied — or None — and its offsets' 1σ."""
    f = cal.field_gauss
    if not (math.isfinite(f) and f > 0):
        return Refusal("no_field", "the fit has no field magnitude: keep turning the sensor"), \
            np.full(3, np.inf)
    sd = offset_uncertainty(cal, points)
    resid = np.abs(np.linalg.norm(cal.apply(points), axis=1) - f) / f
    rms = float(np.sqrt(np.mean(resid ** 2)))
    if rms > s.max_residual:
        return Refusal("scatters", (
            f"the calibrated field scatters (residual {rms:.2%} of the field, at most "
            f"{s.max_residual:.2%} allowed): the field was disturbed while collecting, or the "
            f"directions do not determine an ellipsoid; collecting afresh: keep magnets and "
            f"iron away and turn the sensor through more orientations"), restart=True), sd
    p99 = float(np.percentile(resid, 99))
    if p99 > s.max_residual_p99:
        return Refusal("disturbed", (
            f"the field was disturbed while collecting (1 % of the samples off by more than "
            f"{p99:.1%} of the field); collecting afresh: keep magnets and iron away from the "
            f"sensor"), restart=True), sd
    radii = np.linalg.eigvalsh(cal.matrix)
    if radii.min() <= 0 or radii.max() / radii.min() > s.max_axis_ratio:
        return Refusal("soft_iron", (
            f"implausible soft iron (the field's ellipsoid is "
            f"{radii.max() / max(radii.min(), 1e-12):.2f}× longer one way than another, at most "
            f"{s.max_axis_ratio} for a sensor): is iron or a magnet fixed near it?")), sd
    if not np.all(sd <= s.max_offset_sd * f):
        worst = float(sd.max() / f)
        return Refusal("offsets", (
            f"the directions seen so far do not determine the offsets yet (their 1σ is "
            f"{worst:.2%} of the field, at most {s.max_offset_sd:.2%} allowed): turn the "
            f"sensor through more orientations, about another axis too")), sd
    return None, sd
