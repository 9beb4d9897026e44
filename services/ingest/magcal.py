"""Magnetometer hard- and soft-iron calibration (ellipsoid fit).

Model: ``m_raw = S·m + b`` (soft iron S, hard iron b). The fit finds the ellipsoid through the
raw points and returns ``m = A·(m_raw − b)`` mapping it onto a sphere of radius ``field_gauss``
(the mean field magnitude unless given). The thesis fitted offsets only (``b``); that is
``fit(..., offsets_only=True)`` here.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np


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
        return {"kind": "triax.MagCalibration", "version": 1, "method": self.method,
                "offset_gauss": self.offset_gauss.tolist(), "matrix": self.matrix.tolist(),
                "field_gauss": self.field_gauss, "rms_residual_gauss": self.rms_residual_gauss,
                "n_points": self.n_points}

    def save(self, path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path) -> MagCalibration:
        d = json.loads(Path(path).read_text())
        if d.get("kind") != "triax.MagCalibration":
            raise ValueError(f"{path}: not a triax magnetometer calibration file")
        off = np.asarray(d["offset_gauss"], dtype=float)
        mat = np.asarray(d["matrix"], dtype=float)
        if off.shape != (3,) or mat.shape != (3, 3) or not np.all(np.isfinite(mat)):
            raise ValueError(f"{path}: offset must be 3 numbers and matrix 3×3")
        return cls(off, mat, float(d.get("field_gauss", 0.0)),
                   float(d.get("rms_residual_gauss", 0.0)), int(d.get("n_points", 0)),
                   str(d.get("method", "ellipsoid")))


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
