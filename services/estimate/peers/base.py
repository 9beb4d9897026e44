"""Peer filters behind the :class:`~..base.AttitudeFilter` interface, for comparison only: the
common machinery. Each peer is one module beside this one, declaring its class as ``PEER``.

Each adapter imports its package (the ``triax[peers]`` extra) inside its constructor, so
importing this module never needs the extra. Peers estimate body→ENU quaternions; with
``frame="NED"`` the output is converted with :func:`triax.conventions.enu_to_ned` (the body frame
is unchanged).

Peers run at one fixed rate: ``run(..., timestamps_s=...)`` uses the mean rate of the timestamps
(``(N − 1) / (t[-1] − t[0])``), ``run(..., dts=...)`` that of the intervals after the first, and
``update(..., dt=...)`` uses ``dt`` only where the peer allows a per-sample interval
(``ahrs_madgwick``, ``fusion``); VQF keeps its constructor rate.

Flags: peers report nothing but :attr:`Flag.NO_MAG` (6D) and :attr:`Flag.HELD` (a non-finite
input sample; the previous estimate is repeated and the peer is not fed the sample).
"""

from __future__ import annotations

import hashlib
import json
from typing import ClassVar

import numpy as np

from triax.conventions import enu_to_ned, ned_to_enu, quat_to_euler

from ..base import Attitude, Flag, Frame, RunResult, _batch3, _vec3


def _mean_rate(timestamps_s, n: int, dts=None) -> float | None:
    if dts is not None:
        if timestamps_s is not None:
            raise ValueError("give timestamps_s or dts, not both")
        d = np.asarray(dts, dtype=np.float64).reshape(-1)
        if d.shape[0] != n:
            raise ValueError(f"dts has {d.shape[0]} entries for {n} samples")
        span = float(np.sum(d[1:])) if n > 1 else np.nan
    elif timestamps_s is None:
        return None
    else:
        t = np.asarray(timestamps_s, dtype=np.float64).reshape(-1)
        if t.shape[0] != n:
            raise ValueError(f"timestamps_s has {t.shape[0]} entries for {n} samples")
        span = t[-1] - t[0] if n > 1 else np.nan
    if not (np.isfinite(span) and span > 0):
        return None
    return (n - 1) / span


class PeerFilter:
    """Common machinery; a peer implements ``_start``, ``_step_enu`` and ``_batch_enu``."""

    name: ClassVar[str]
    defaults: ClassVar[dict] = {}
    #: sorts the peers in listings (VQF, the reference, first)
    order: ClassVar[int] = 100

    def __init__(self, rate_hz: float, params: dict | None = None, *, frame: Frame = "NED",
                 quat0=None):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        if frame not in ("NED", "ENU"):
            raise ValueError(f"frame must be 'NED' or 'ENU', got {frame!r}")
        if params is not None and not isinstance(params, dict):
            raise TypeError(f"{self.name} takes a dict of parameters, got {type(params).__name__}")
        unknown = set(params or {}) - set(self.defaults)
        if unknown:
            raise ValueError(f"{self.name}: unknown parameters {sorted(unknown)}; "
                             f"known: {sorted(self.defaults)}")
        self.rate_hz = float(rate_hz)
        self.params = {**self.defaults, **(params or {})}
        self.frame = frame
        try:
            self._import()
        except ImportError as exc:
            raise ModuleNotFoundError(
                f"filter {self.name!r} needs the peer extra: pip install 'triax[peers]' ({exc})"
            ) from exc
        self.reset(quat0)

    # -- to implement --------------------------------------------------------------------------

    def _import(self) -> None:
        raise NotImplementedError

    def _start(self, rate_hz: float, quat0_enu) -> None:
        """(Re)create the peer's state."""
        raise NotImplementedError

    def _step_enu(self, g, a, m, dt) -> np.ndarray:
        raise NotImplementedError

    def _batch_enu(self, g, a, m) -> np.ndarray:
        """Default: the per-sample loop."""
        n = g.shape[0]
        out = np.empty((n, 4))
        for i in range(n):
            out[i] = self._step_enu(g[i], a[i], None if m is None else m[i], None)
        return out

    # -- interface -----------------------------------------------------------------------------

    def reset(self, quat0=None) -> None:
        q0 = None
        if quat0 is not None:
            q0 = np.asarray(quat0, dtype=np.float64).reshape(4)
            q0 = q0 / np.linalg.norm(q0)
            if self.frame == "NED":
                q0 = ned_to_enu(q0)
        self._quat0_enu = q0
        self._seen = 0
        self._q_enu = np.array([1.0, 0.0, 0.0, 0.0]) if q0 is None else q0.copy()
        self._start(self.rate_hz, q0)

    def params_hash(self) -> str:
        blob = json.dumps({"peer": self.name, **self.params}, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:12]

    @property
    def quat(self) -> np.ndarray:
        return self._out(self._q_enu)

    def _out(self, q_enu: np.ndarray) -> np.ndarray:
        return enu_to_ned(q_enu) if self.frame == "NED" else np.array(q_enu, dtype=float)

    def update(self, gyr, acc, mag=None, dt: float | None = None) -> Attitude:
        g = _vec3(gyr, "gyr")
        a = _vec3(acc, "acc")
        m = None if mag is None else _vec3(mag, "mag")
        flags = Flag(0) if m is not None else Flag.NO_MAG
        if np.isfinite(g).all() and np.isfinite(a).all() and (m is None or np.isfinite(m).all()):
            self._q_enu = np.asarray(self._step_enu(g, a, m, dt), dtype=float).copy()
            self._seen += 1
        else:
            flags |= Flag.HELD
        q = self.quat
        return Attitude(q, quat_to_euler(q), int(flags))

    def run(self, gyr, acc, mag=None, *, rate_hz: float | None = None, timestamps_s=None,
            dts=None):
        g = _batch3(gyr, "gyr", None)
        n = g.shape[0]
        a = _batch3(acc, "acc", n)
        m = None if mag is None else _batch3(mag, "mag", n)
        rate = _mean_rate(timestamps_s, n, dts) or rate_hz or self.rate_hz
        if rate != self.rate_hz:
            if self._seen:
                raise ValueError(
                    f"{self.name}: a peer runs at one rate; it has already run at "
                    f"{self.rate_hz:g} Hz (reset() before running at {rate:g} Hz)"
                )
            self.rate_hz = float(rate)
            self._start(self.rate_hz, self._quat0_enu)
        flags = np.full(n, 0 if m is not None else int(Flag.NO_MAG), dtype=np.int64)
        ok = np.isfinite(g).all(1) & np.isfinite(a).all(1)
        if m is not None:
            ok &= np.isfinite(m).all(1)
        out = np.empty((n, 4))
        if n:
            if ok.all():
                out[:] = self._batch_enu(g, a, m)
            else:  # feed the good samples only, repeat the last estimate on the bad ones
                idx = np.flatnonzero(ok)
                est = self._batch_enu(g[idx], a[idx], None if m is None else m[idx])
                pos = np.searchsorted(idx, np.arange(n), side="right") - 1
                out[:] = np.where((pos >= 0)[:, None], est[np.maximum(pos, 0)], self._q_enu)
                flags[~ok] |= int(Flag.HELD)
            self._q_enu = out[-1].copy()
        self._seen += n
        return RunResult(self._out(out), flags)
