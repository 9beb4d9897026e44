"""Magnetometer delay relative to the gyro, estimated from a recording (``triax calibrate lag``).

A magnetometer that lags the gyro by ``d`` reads ``m(t) = m_b(t − d)``. Two estimates, each a scan
over candidate delays of the magnetometer series advanced by ``d``:

- **with a reference attitude** (:func:`scan_reference`): the advanced field taken to the earth
  frame by the reference, ``m_E = R_ref·m(t + d)``, is constant when ``d`` is right; the score is
  the RMS of the angle of its horizontal part about its circular mean (the tilt-compensated
  magnetometer heading against the reference heading), or of its whole direction when the
  reference's vertical is unknown.
- **without one** (:func:`scan_consistency`): the same test with the gyro's own strapdown
  attitude in place of the reference. The strapdown drifts, so ``m_E`` is high-passed over
  ``window_s`` before scoring. A constant rotation rate delays the field into a constant offset
  that no consistency test can see; what the test sees is every change of the rotation, which
  free hand-held motion has plenty of.

Both are pure functions of arrays; each picks the minimum over whole-sample shifts and refines it
with a parabola through its neighbours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from triax.conventions import quat_rotate


@dataclass(frozen=True)
class LagScan:
    method: str  #: "reference" or "consistency"
    lags_s: np.ndarray  #: the candidate delays
    score: np.ndarray  #: the residual RMS for each (degrees for "reference", relative otherwise)
    delay_s: float  #: the refined minimum
    rate_hz: float
    samples: int  #: samples the score used

    @property
    def delay_samples(self) -> float:
        return self.delay_s * self.rate_hz

    @property
    def contrast(self) -> float:
        """How much better the delay found explains the recording than none: score(0) /
        score(best) (≥ 1; near 1, the recording does not show its delay)."""
        zero = float(np.interp(0.0, self.lags_s, self.score))
        best = float(np.min(self.score))
        return zero / best if best > 0 else math.inf

    @property
    def verdict(self) -> str:
        return contrast_verdict(self.contrast)


#: contrast thresholds, from the BROAD trials here: the fast ones 1.3–3.3 (clear), slow rotation
#: 1.06–1.14 (a delay within 2 ms of the fast trials'), slow translation 1.03–1.05 and attached
#: magnets ≤ 1.05 (delays 3–64 ms off)
CLEAR_CONTRAST = 1.3
WEAK_CONTRAST = 1.05


def contrast_verdict(contrast: float) -> str:
    if contrast >= CLEAR_CONTRAST:
        return "clear"
    return "weak" if contrast >= WEAK_CONTRAST else "not shown"


def advance(x: np.ndarray, d_samples: float) -> np.ndarray:
    """``y[k] = x(k + d)`` by linear interpolation (edges held)."""
    n = x.shape[0]
    k = np.arange(n, dtype=float) + d_samples
    k = np.clip(k, 0.0, n - 1.0)
    i0 = np.minimum(np.floor(k).astype(np.int64), n - 2) if n > 1 else np.zeros(n, np.int64)
    f = (k - i0)[:, None]
    return x[i0] * (1.0 - f) + x[np.minimum(i0 + 1, n - 1)] * f


@njit(cache=True)
def strapdown(gyr: np.ndarray, dt: float) -> np.ndarray:
    """Body→start quaternions of the integrated gyro (exact for constant rate per sample)."""
    n = gyr.shape[0]
    q = np.empty((n, 4))
    w, x, y, z = 1.0, 0.0, 0.0, 0.0
    for k in range(n):
        wx, wy, wz = gyr[k, 0], gyr[k, 1], gyr[k, 2]
        r = math.sqrt(wx * wx + wy * wy + wz * wz)
        if r > 1e-12:
            s = math.sin(0.5 * r * dt) / r
            c = math.cos(0.5 * r * dt)
        else:
            s, c = 0.5 * dt, 1.0
        a, b, cc, d = c, wx * s, wy * s, wz * s
        w, x, y, z = (w * a - x * b - y * cc - z * d, w * b + x * a + y * d - z * cc,
                      w * cc - x * d + y * a + z * b, w * d + x * cc - y * b + z * a)
        nq = math.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / nq, x / nq, y / nq, z / nq
        q[k, 0], q[k, 1], q[k, 2], q[k, 3] = w, x, y, z
    return q


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _heading_rms_deg(m_earth: np.ndarray, vertical: int = 2) -> float:
    """RMS of the horizontal field's angle about its circular mean (degrees)."""
    axes = [i for i in range(3) if i != vertical]
    ang = np.arctan2(m_earth[:, axes[1]], m_earth[:, axes[0]])
    mean = np.angle(np.mean(np.exp(1j * ang)))
    res = np.angle(np.exp(1j * (ang - mean)))
    return float(np.degrees(np.sqrt(np.mean(res * res))))


def _direction_rms_deg(m_earth: np.ndarray) -> float:
    u = _unit(m_earth)
    mean = _unit(u.mean(axis=0, keepdims=True))
    c = np.clip(np.sum(u * mean, axis=1), -1.0, 1.0)
    return float(np.degrees(np.sqrt(np.mean(np.arccos(c) ** 2))))


def default_lags(rate_hz: float, max_s: float = 0.05) -> np.ndarray:
    """Candidate delays: −max_s … +max_s in whole samples (at least ±2). Fractional shifts
    would interpolate, and interpolation averages neighbouring samples: it lowers the noise in
    the score by up to half at half-sample shifts and so biases the minimum towards them; the
    parabola through the best whole-sample shift and its neighbours gives the fraction."""
    n = max(2, int(round(max_s * rate_hz)))
    return np.arange(-n, n + 1) / rate_hz


def _finish(method, lags, scores, rate_hz, samples) -> LagScan:
    scores = np.asarray(scores, dtype=float)
    i = int(np.nanargmin(scores))
    best = float(lags[i])
    if 0 < i < len(lags) - 1:
        a, b, c = scores[i - 1], scores[i], scores[i + 1]
        den = a - 2 * b + c
        if den > 0:
            best += 0.5 * (a - c) / den * float(lags[1] - lags[0])
    return LagScan(method, np.asarray(lags, float), scores, best, rate_hz, samples)


def scan_reference(mag, quat_ref, rate_hz: float, mask=None, lags_s=None, *,
                   vertical_known: bool = True) -> LagScan:
    """Delay from a reference attitude (body→earth quaternions, earth z vertical when
    ``vertical_known``): the RMS heading residual of the advanced magnetometer, per delay."""
    mag = np.asarray(mag, float)
    quat_ref = np.asarray(quat_ref, float)
    n = mag.shape[0]
    mask = np.ones(n, bool) if mask is None else np.asarray(mask, bool)
    ok = mask & np.isfinite(quat_ref).all(axis=1) & np.isfinite(mag).all(axis=1)
    ok &= np.linalg.norm(mag, axis=1) > 0
    if ok.sum() < 10:
        raise ValueError("fewer than 10 samples with a finite reference and magnetometer")
    lags = default_lags(rate_hz) if lags_s is None else np.asarray(lags_s, float)
    q = quat_ref[ok]
    scores = []
    for d in lags:
        m = advance(mag, d * rate_hz)[ok]
        me = quat_rotate(q, m)
        scores.append(_heading_rms_deg(me) if vertical_known else _direction_rms_deg(me))
    return _finish("reference", lags, scores, rate_hz, int(ok.sum()))


def _moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving mean over n samples (shorter at the edges)."""
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    k = np.arange(x.shape[0])
    lo = np.clip(k - n // 2, 0, x.shape[0])
    hi = np.clip(k + n // 2 + 1, 0, x.shape[0])
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def scan_consistency(gyr, mag, rate_hz: float, mask=None, lags_s=None, *,
                     window_s: float = 2.0, min_rate_rad_s: float = 0.2) -> LagScan:
    """Delay without a reference: the advanced field in the gyro's strapdown frame should be
    constant; score = RMS of its high-passed direction (relative units), on samples where the
    sensor turns faster than ``min_rate_rad_s`` (elsewhere every delay looks alike)."""
    gyr = np.asarray(gyr, float)
    mag = np.asarray(mag, float)
    n = gyr.shape[0]
    mask = np.ones(n, bool) if mask is None else np.asarray(mask, bool)
    good = np.isfinite(gyr).all(axis=1) & np.isfinite(mag).all(axis=1)
    good &= np.linalg.norm(mag, axis=1) > 0
    g = np.where(good[:, None], gyr, 0.0)
    q = strapdown(np.ascontiguousarray(g), 1.0 / rate_hz)
    win = max(3, int(round(window_s * rate_hz)))
    turning = _moving_mean(np.linalg.norm(g, axis=1)[:, None], win)[:, 0] > min_rate_rad_s
    use = mask & good & turning
    if use.sum() < 10:
        raise ValueError("too little rotation to see a magnetometer delay (need samples "
                         f"turning faster than {min_rate_rad_s} rad/s)")
    lags = default_lags(rate_hz) if lags_s is None else np.asarray(lags_s, float)
    scores = []
    for d in lags:
        mu = _unit(np.where(good[:, None], advance(mag, d * rate_hz), 1.0))
        me = quat_rotate(q, mu)
        hp = me - _moving_mean(me, win)
        scores.append(float(np.sqrt(np.mean(np.sum(hp[use] ** 2, axis=1)))))
    return _finish("consistency", lags, scores, rate_hz, int(use.sum()))
