"""Constant frame alignment between an estimate and a reference.

Finds the reference-frame rotation ``q_E`` and the mounting rotation ``q_S`` with

    q_ref ≈ q_E ⊗ q_est ⊗ q_S

by alternating least squares: given ``q_S``, ``q_E`` is the quaternion average (Markley et al.
2007: the principal eigenvector of ``Σ q qᵀ``) of ``q_ref ⊗ (q_est ⊗ q_S)⁻¹``; given ``q_E``,
``q_S`` is the average of ``(q_E ⊗ q_est)⁻¹ ⊗ q_ref``. Each step minimises the chordal
(``Σ sin²(θ/2)``) residual over its unknown, so the residual never grows. The iteration starts from
the identity and from a few random rotations and keeps the best.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from triax.conventions import quat_angle, quat_average, quat_canonical, quat_conj, quat_multiply

from .metrics import finite_quat

_ID = np.array([1.0, 0.0, 0.0, 0.0])


class Alignment(NamedTuple):
    q_E: np.ndarray  #: (4,) reference-frame rotation (left factor)
    q_S: np.ndarray  #: (4,) mounting rotation (right factor)
    residual_deg: float  #: RMS angle of ``(q_E ⊗ q_est ⊗ q_S)⁻¹ ⊗ q_ref`` over the samples used
    iterations: int  #: iterations of the best start
    samples: int  #: samples used

    def apply(self, q_est: np.ndarray) -> np.ndarray:
        """``q_E ⊗ q_est ⊗ q_S``: the estimate expressed like the reference."""
        return quat_multiply(quat_multiply(self.q_E, q_est), self.q_S)

    def as_dict(self) -> dict:
        return {
            "q_E": [float(v) for v in self.q_E],
            "q_S": [float(v) for v in self.q_S],
            "q_E_angle_deg": float(np.degrees(quat_angle(self.q_E))),
            "q_S_angle_deg": float(np.degrees(quat_angle(self.q_S))),
            "residual_deg": float(self.residual_deg),
        }


def _residual_rms(q_E, q_S, q_est, q_ref) -> float:
    d = quat_multiply(quat_conj(quat_multiply(quat_multiply(q_E, q_est), q_S)), q_ref)
    return float(np.degrees(np.sqrt(np.mean(quat_angle(d) ** 2))))


def _iterate(q_est, q_ref, q_S, max_iter, tol_deg):
    q_E = _ID
    it = 0
    while it < max_iter:
        it += 1
        q_E_new = quat_average(quat_multiply(q_ref, quat_conj(quat_multiply(q_est, q_S))))
        q_S_new = quat_average(quat_multiply(quat_conj(quat_multiply(q_E_new, q_est)), q_ref))
        step = max(quat_angle(quat_multiply(quat_conj(q_E), q_E_new)),
                   quat_angle(quat_multiply(quat_conj(q_S), q_S_new)))
        q_E, q_S = q_E_new, q_S_new
        if np.degrees(step) < tol_deg:
            break
    return q_E, q_S, it


def align(
    q_est: np.ndarray,
    q_ref: np.ndarray,
    mask=None,
    *,
    max_samples: int = 5000,
    max_iter: int = 100,
    tol_deg: float = 1e-6,
    random_starts: int = 4,
    seed: int = 0,
) -> Alignment:
    """Estimate ``q_E`` and ``q_S`` from the samples in ``mask`` (all finite ones if None).

    At most ``max_samples`` evenly spaced samples are used (for speed).
    """
    q_est = np.asarray(q_est, dtype=float).reshape(-1, 4)
    q_ref = np.asarray(q_ref, dtype=float).reshape(-1, 4)
    if q_est.shape != q_ref.shape:
        raise ValueError(f"estimate {q_est.shape} and reference {q_ref.shape} differ in length")
    ok = finite_quat(q_est) & finite_quat(q_ref)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool).reshape(-1)
    idx = np.flatnonzero(ok)
    if idx.size < 3:
        raise ValueError(f"alignment needs at least 3 valid samples, got {idx.size}")
    if idx.size > max_samples:
        idx = idx[np.linspace(0, idx.size - 1, max_samples).round().astype(int)]
    e = q_est[idx] / np.linalg.norm(q_est[idx], axis=1, keepdims=True)
    r = q_ref[idx] / np.linalg.norm(q_ref[idx], axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    starts = [_ID] + [v / np.linalg.norm(v) for v in rng.standard_normal((random_starts, 4))]
    best = None
    for s in starts:
        q_E, q_S, it = _iterate(e, r, s, max_iter, tol_deg)
        res = _residual_rms(q_E, q_S, e, r)
        if best is None or res < best[2] - 1e-9:
            best = (q_E, q_S, res, it)
    q_E, q_S, res, it = best
    return Alignment(quat_canonical(q_E), quat_canonical(q_S), res, it, int(idx.size))
