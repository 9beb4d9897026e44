"""The one interface every attitude filter offers.

A filter is constructed from a sample rate and a typed parameter object, keeps its state in one
flat array, and exposes ``update`` (one sample) and ``run`` (a batch). Both call the same compiled
``step`` (see :mod:`.kernels`), so ``run`` equals successive ``update`` calls exactly.
"""

from __future__ import annotations

import hashlib
import json
from enum import IntFlag
from typing import ClassVar, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from triax.conventions import GRAVITY_M_S2, Q_ENU_FROM_NED, quat_multiply, quat_to_euler

from . import kernels as K

Frame = Literal["NED", "ENU"]


class Flag(IntFlag):
    """Per-sample status bits returned with every estimate."""

    HELD = K.F_HELD  #: gyro/accel/dt not finite (or dt ≤ 0): the state was held
    NO_MAG = K.F_NO_MAG  #: processed without a magnetometer (none given, invalid or zero)
    ACC_REJECTED = K.F_ACC_REJECTED  #: accelerometer correction skipped (zero norm)
    CALIBRATING = K.F_CALIBRATING  #: initial rest: estimating gyro bias, attitude from accel/mag
    UNINITIALISED = K.F_UNINITIALISED  #: no valid sample yet; the output is the identity
    MAG_DISTURBED = K.F_MAG_DISTURBED  #: magnetometer judged disturbed, its weight reduced
    ACC_DISTURBED = K.F_ACC_DISTURBED  #: external acceleration detected, accel weight reduced


class CommonParams(BaseModel):
    """Parameters every variant shares: the initial-rest gyro-bias calibration.

    BROAD-like recordings start at rest; averaging the gyro there removes its bias (the thesis's
    factory-calibrated ADIS16405 made this unnecessary). The rest ends at the first sample whose
    gyro or accel leaves the tolerance around the running mean, or after ``rest_max_s``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    gyro_bias_from_rest: bool = Field(
        True, description="Estimate the gyro bias over the initial rest and subtract it."
    )
    rest_gyr_tol_rad_s: float = Field(
        0.05, gt=0, description="Rest ends when |gyr − mean| exceeds this (rad/s)."
    )
    rest_acc_tol_m_s2: float = Field(
        0.5, gt=0, description="Rest ends when |acc − mean| exceeds this (m/s²)."
    )
    rest_gyr_max_rad_s: float = Field(
        0.1, gt=0, description="No rest while |gyr| exceeds this (rad/s): the largest gyro bias "
        "taken for plausible, so that a steady rotation is not mistaken for one."
    )
    rest_min_s: float = Field(
        0.5, ge=0, description="A shorter rest gives no bias estimate (s)."
    )
    rest_max_s: float = Field(10.0, gt=0, description="The rest phase lasts at most this long (s).")
    gravity_m_s2: float = Field(GRAVITY_M_S2, gt=0, description="Local gravity (m/s²).")

    def pack(self) -> np.ndarray:
        """Parameters as the float array the compiled kernels read (common slots first)."""
        common = [
            float(self.gyro_bias_from_rest),
            self.rest_gyr_tol_rad_s,
            self.rest_acc_tol_m_s2,
            self.rest_min_s,
            self.rest_max_s,
            self.gravity_m_s2,
            self.rest_gyr_max_rad_s,
        ]
        common += [0.0] * (K.P_CORE - len(common))
        return np.array(common + [float(v) for v in self.core_values()], dtype=np.float64)

    def core_values(self) -> list[float]:
        """The variant's own parameters, in the order its kernel reads them."""
        return []

    def digest(self) -> str:
        """Short stable hash of the parameters (published with every estimate)."""
        blob = json.dumps(self.model_dump(mode="json"), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:12]


class Attitude(NamedTuple):
    quat: np.ndarray  #: (4,) scalar-first, body→earth (frame as constructed)
    euler_rad: np.ndarray  #: (3,) roll, pitch, yaw (Z-Y-X), radians
    flags: int  #: :class:`Flag` bits


class RunResult(NamedTuple):
    quat: np.ndarray  #: (N, 4) scalar-first, body→earth
    flags: np.ndarray  #: (N,) :class:`Flag` bits

    @property
    def euler_rad(self) -> np.ndarray:
        return quat_to_euler(self.quat)


def _vec3(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must have 3 components, got shape {np.shape(v)}")
    return a


def _batch3(v, name: str, n: int | None) -> np.ndarray:
    a = np.ascontiguousarray(v, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n):
        want = f"({n}, 3)" if n is not None else "(N, 3)"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    return a


def sample_intervals(n: int, rate_hz: float | None, timestamps_s) -> np.ndarray:
    """Per-sample dt: from timestamps (the first sample gets the median interval) or a rate.

    Non-increasing timestamps give dt ≤ 0, which the kernel treats as a held sample.
    """
    if timestamps_s is not None:
        t = np.asarray(timestamps_s, dtype=np.float64).reshape(-1)
        if t.shape[0] != n:
            raise ValueError(f"timestamps_s has {t.shape[0]} entries for {n} samples")
        dts = np.empty(n)
        if n == 0:
            return dts
        dts[1:] = np.diff(t)
        good = dts[1:][np.isfinite(dts[1:]) & (dts[1:] > 0)]
        dts[0] = float(np.median(good)) if good.size else (1.0 / rate_hz if rate_hz else np.nan)
        return dts
    if rate_hz is None or not rate_hz > 0:
        raise ValueError("give a positive rate_hz or timestamps_s")
    return np.full(n, 1.0 / rate_hz)


class AttitudeFilter:
    """Base class: a variant sets ``name``, ``Params``, ``state_size`` and its compiled kernels."""

    name: ClassVar[str]
    Params: ClassVar[type[CommonParams]] = CommonParams
    state_size: ClassVar[int]
    uses_mag: ClassVar[bool] = True
    _step: ClassVar = None
    _run: ClassVar = None

    def __init__(
        self,
        rate_hz: float,
        params: CommonParams | dict | None = None,
        *,
        frame: Frame = "NED",
        quat0=None,
    ):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        if frame not in ("NED", "ENU"):
            raise ValueError(f"frame must be 'NED' or 'ENU', got {frame!r}")
        if params is None:
            params = self.Params()
        elif isinstance(params, dict):
            params = self.Params(**params)
        elif not isinstance(params, self.Params):
            got = type(params).__name__
            raise TypeError(f"{self.name} takes {self.Params.__name__}, got {got}")
        self.rate_hz = float(rate_hz)
        self.params = params
        self.frame = frame
        self._prm = params.pack()
        self._state = np.zeros(self.state_size, dtype=np.float64)
        self._zero3 = np.zeros(3)
        self._out = np.empty(7)
        self.reset(quat0)

    # -- state ---------------------------------------------------------------------------------

    def reset(self, quat0=None) -> None:
        """Forget everything; start again from the next valid sample, or from ``quat0``
        (scalar-first, body→earth in this filter's frame) if given."""
        self._state[:] = 0.0
        self._state[0] = 1.0
        if quat0 is not None:
            q = np.asarray(quat0, dtype=np.float64).reshape(4)
            q = q / np.linalg.norm(q)
            if self.frame == "ENU":
                q = quat_multiply(Q_ENU_FROM_NED, q)
            self._state[K.HAS_Q0] = 1.0
            self._state[K.Q0 : K.Q0 + 4] = q
            self._state[0:4] = q

    @property
    def quat(self) -> np.ndarray:
        q = self._state[0:4].copy()
        return quat_multiply(Q_ENU_FROM_NED, q) if self.frame == "ENU" else q

    @property
    def gyro_bias_rad_s(self) -> np.ndarray:
        return self._state[K.BIAS : K.BIAS + 3].copy()

    def params_hash(self) -> str:
        return self.params.digest()

    # -- processing ----------------------------------------------------------------------------

    def update(self, gyr, acc, mag=None, dt: float | None = None) -> Attitude:
        """One sample: gyro rad/s, accel m/s² (specific force), mag any unit or None (6D)."""
        g = _vec3(gyr, "gyr")
        a = _vec3(acc, "acc")
        use_mag = mag is not None and self.uses_mag
        m = _vec3(mag, "mag") if mag is not None else self._zero3
        step_dt = 1.0 / self.rate_hz if dt is None else float(dt)
        flags = self._step(self._state, self._prm, g, a, m, use_mag, step_dt)
        out = self._out
        K.output(self._state, self.frame == "ENU", out)
        return Attitude(out[0:4].copy(), out[4:7].copy(), int(flags))

    def run(self, gyr, acc, mag=None, *, rate_hz: float | None = None, timestamps_s=None):
        """N samples at once; identical to N successive :meth:`update` calls.

        ``rate_hz`` defaults to the constructor's rate; ``timestamps_s`` (N,) gives each sample
        its real dt instead.
        """
        g = _batch3(gyr, "gyr", None)
        n = g.shape[0]
        a = _batch3(acc, "acc", n)
        use_mag = mag is not None and self.uses_mag
        m = _batch3(mag, "mag", n) if mag is not None else np.zeros((n, 3))
        dts = sample_intervals(n, rate_hz or self.rate_hz, timestamps_s)
        out_q = np.empty((n, 4))
        out_f = np.empty(n, dtype=np.int64)
        self._run(self._state, self._prm, g, a, m, use_mag, dts, out_q, out_f)
        if self.frame == "ENU":
            out_q = quat_multiply(Q_ENU_FROM_NED, out_q)
        return RunResult(out_q, out_f)
