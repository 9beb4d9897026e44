"""Pairing an IMU stream with a reference recorded at its own times (offline).

A recording's reference (motion capture, a ground-truth estimate, a pose topic) has its own
stamps and rate. :func:`pair_reference` gives every IMU sample the reference at *its* time:

- a reference sample with the IMU sample's stamp is used as it is (``exact``);
- otherwise the two reference samples around the IMU sample are interpolated (slerp) when
  **both** lie within ``tolerance_s`` of it (``interpolated``);
- otherwise the sample has no reference (NaN) and is not scored: ``gaps`` (inside the
  reference's time span, e.g. a motion-capture dropout) or ``outside`` (before the first or
  after the last reference sample). Nothing is extrapolated.

The default tolerance is 1.5 × the reference's median interval: every IMU sample between two
consecutive reference samples is paired, a longer dropout is not bridged. Times are integer
nanoseconds (a float second cannot hold an epoch stamp to the nanosecond).

``triax evaluate`` scores the IMU samples so paired, and ``triax import`` writes the paired
reference with the IMU sample's ``seq``, so that the live evaluator (joining on ``seq``) scores
the same samples.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from triax.conventions import quat_conj, quat_from_rotvec, quat_multiply, quat_normalize

#: Default tolerance, in reference intervals (median).
DEFAULT_TOLERANCE_INTERVALS = 1.5


@dataclass(frozen=True)
class Pairing:
    """How the IMU samples of one trial were paired with its reference."""

    tolerance_s: float
    reference_samples: int  #: finite reference samples with increasing stamps
    exact: int  #: IMU samples with a reference sample at their stamp
    interpolated: int  #: IMU samples slerped between two reference samples within tolerance
    gaps: int  #: inside the reference's span, without a reference sample within tolerance
    outside: int  #: before the first or after the last reference sample

    @property
    def paired(self) -> int:
        return self.exact + self.interpolated

    @property
    def unpaired(self) -> int:
        return self.gaps + self.outside

    def as_dict(self) -> dict:
        return {**asdict(self), "paired": self.paired, "unpaired": self.unpaired}

    def describe(self) -> str:
        n = self.paired + self.unpaired
        text = (f"reference: {self.reference_samples} samples; {self.paired} of {n} IMU "
                f"samples paired ({self.exact} at a reference stamp, {self.interpolated} "
                f"slerped between reference samples within ±{self.tolerance_s * 1e3:.3g} ms)")
        if self.unpaired:
            text += (f"; {self.unpaired} not scored ({self.gaps} with no reference within "
                     f"±{self.tolerance_s * 1e3:.3g} ms, {self.outside} outside the "
                     "reference's time span)")
        return text


def increasing(t_ns: np.ndarray) -> np.ndarray:
    """Mask of the stamps later than every stamp before them (a repeated or backward stamp is
    dropped; the first is kept)."""
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    keep = np.ones(t.shape[0], dtype=bool)
    if t.shape[0] > 1:
        keep[1:] = t[1:] > np.maximum.accumulate(t)[:-1]
    return keep


def default_tolerance_s(t_ref_ns: np.ndarray) -> float:
    """1.5 × the median interval of the reference stamps (0 with fewer than two)."""
    t = np.asarray(t_ref_ns, dtype=np.int64)
    if t.shape[0] < 2:
        return 0.0
    return DEFAULT_TOLERANCE_INTERVALS * float(np.median(np.diff(t))) * 1e-9


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical interpolation ``q0 → q1`` at fractions ``u`` (batches (N, 4), (N,)), along the
    shorter arc."""
    q0 = quat_normalize(q0)
    q1 = quat_normalize(q1)
    q1 = np.where((np.sum(q0 * q1, axis=-1) < 0.0)[..., None], -q1, q1)
    d = quat_multiply(quat_conj(q0), q1)  # w ≥ 0: the shorter arc
    s = np.linalg.norm(d[..., 1:], axis=-1)
    angle = 2.0 * np.arctan2(s, d[..., 0])
    scale = np.where(s > 1e-15, angle / np.where(s > 1e-15, s, 1.0), 2.0)
    rotvec = d[..., 1:] * (scale * np.asarray(u, dtype=float))[..., None]
    return quat_multiply(q0, quat_from_rotvec(rotvec))


def pair_reference(t_imu_ns, t_ref_ns, q_ref, tolerance_s: float | None = None
                   ) -> tuple[np.ndarray, Pairing]:
    """The reference at each IMU stamp, (N, 4), NaN where there is none; and the counts.

    ``t_imu_ns`` and ``t_ref_ns`` must be increasing (see :func:`increasing`); ``q_ref``
    (M, 4) finite. ``tolerance_s`` None: :func:`default_tolerance_s`.
    """
    t_imu = np.asarray(t_imu_ns, dtype=np.int64).reshape(-1)
    t_ref = np.asarray(t_ref_ns, dtype=np.int64).reshape(-1)
    q_ref = np.asarray(q_ref, dtype=float).reshape(-1, 4)
    if q_ref.shape[0] != t_ref.shape[0]:
        raise ValueError(f"{t_ref.shape[0]} reference stamps for {q_ref.shape[0]} quaternions")
    for name, t in (("IMU", t_imu), ("reference", t_ref)):
        if t.shape[0] > 1 and not np.all(np.diff(t) > 0):
            raise ValueError(f"{name} stamps must be increasing")
    tol = default_tolerance_s(t_ref) if tolerance_s is None else float(tolerance_s)
    if not tol >= 0.0:
        raise ValueError(f"tolerance must be ≥ 0 s, got {tolerance_s}")
    n, m = t_imu.shape[0], t_ref.shape[0]
    out = np.full((n, 4), np.nan)
    if m == 0:
        return out, Pairing(tol, 0, 0, 0, 0, n)
    a = np.searchsorted(t_ref, t_imu, side="right") - 1  # t_ref[a] ≤ t < t_ref[a + 1]
    exact = (a >= 0) & (t_ref[np.clip(a, 0, m - 1)] == t_imu)
    inside = (a >= 0) & (a + 1 < m) & ~exact
    ai = np.clip(a, 0, m - 1)
    bi = np.clip(a + 1, 0, m - 1)
    tol_ns = tol * 1e9
    near = inside & ((t_imu - t_ref[ai]) <= tol_ns) & ((t_ref[bi] - t_imu) <= tol_ns)
    out[exact] = quat_normalize(q_ref[ai[exact]])
    if near.any():
        u = (t_imu[near] - t_ref[ai[near]]) / (t_ref[bi[near]] - t_ref[ai[near]])
        out[near] = slerp(q_ref[ai[near]], q_ref[bi[near]], u)
    n_exact, n_near = int(exact.sum()), int(near.sum())
    gaps = int(inside.sum()) - n_near
    return out, Pairing(tol, m, n_exact, n_near, gaps, n - n_exact - n_near - gaps)
