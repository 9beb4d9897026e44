"""The one interface every attitude filter offers, and the declaration of a variant.

A variant is declared once, in its own module under :mod:`.variants`, as a :class:`Variant`: its
name, its pydantic ``Params``, its state and scratch (:class:`~.layout.Var`), the kernel
parameters derived from ``Params`` (:class:`~.layout.Derived`) and its two compiled functions.
Calling the declaration builds an :class:`AttitudeFilter`, which keeps its state, parameters and
scratch in one record buffer (:mod:`.layout`) and exposes ``update`` (one sample), ``run`` (a
batch) and ``state()`` (a named snapshot). ``update`` and ``run`` call the same compiled ``step``
(see :mod:`.kernels`), so ``run`` equals successive ``update`` calls exactly.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from enum import IntFlag
from typing import Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from triax.conventions import GRAVITY_M_S2, Q_ENU_FROM_NED, quat_multiply, quat_to_euler

from . import driver as D
from .jit import cache_dir, compile_lock, is_cached
from .layout import Derived, Layout, Var, params_record

Frame = Literal["NED", "ENU"]


class Flag(IntFlag):
    """Per-sample status bits returned with every estimate."""

    HELD = D.F_HELD  #: gyro/accel/dt not finite (or dt ≤ 0): the state was held
    NO_MAG = D.F_NO_MAG  #: processed without a magnetometer (none given, invalid or zero)
    ACC_REJECTED = D.F_ACC_REJECTED  #: accelerometer correction skipped (zero norm)
    CALIBRATING = D.F_CALIBRATING  #: initial rest: estimating gyro bias, attitude from accel/mag
    UNINITIALISED = D.F_UNINITIALISED  #: no valid sample yet; the output is the identity
    MAG_DISTURBED = D.F_MAG_DISTURBED  #: magnetometer judged disturbed, its weight reduced
    ACC_DISTURBED = D.F_ACC_DISTURBED  #: external acceleration detected, accel weight reduced
    #: dt exceeded ``max_dt_s``: the attitude was re-initialised from this sample's accel/mag
    #: (the gyro bias kept); during the initial rest, the interval was not counted
    TIME_JUMP = D.F_TIME_JUMP


class CommonParams(BaseModel):
    """Parameters every variant shares: the initial-rest gyro-bias calibration and the input
    stage (time jumps, magnetometer delay).

    BROAD-like recordings start at rest; averaging the gyro there removes its bias (the thesis's
    factory-calibrated ADIS16405 made this unnecessary). The rest ends at the first sample whose
    low-passed gyro or accel leaves the tolerance around the running mean, or after
    ``rest_max_s``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    gyro_bias_from_rest: bool = Field(
        True, description="Estimate the gyro bias over the initial rest and subtract it."
    )
    rest_gyr_tol_rad_s: float = Field(
        0.02, gt=0, description="Rest ends when the low-passed |gyr − mean| exceeds this "
        "(rad/s)."
    )
    rest_acc_tol_m_s2: float = Field(
        0.5, gt=0, description="Rest ends when the low-passed |acc − mean| exceeds this (m/s²)."
    )
    rest_gyr_max_rad_s: float = Field(
        0.1, gt=0, description="No rest while the low-passed |gyr| exceeds this (rad/s): the "
        "largest gyro bias taken for plausible, so that a steady rotation is not mistaken for one."
    )
    rest_filter_tau_s: float = Field(
        0.05, gt=0, le=1.0, description="The rest's tests take the gyro and accel low-passed "
        "with this time constant (s), so that sensor noise does not end the rest at a high rate "
        "(the low-pass leaves it at noise density / (2·√τ)); the bias leaves out the rest's last "
        "2–4 τ, where the low-pass has not yet seen a motion start."
    )
    rest_min_s: float = Field(
        0.5, ge=0, description="A shorter rest gives no bias estimate (s)."
    )
    rest_max_s: float = Field(10.0, gt=0, description="The rest phase lasts at most this long (s).")
    gravity_m_s2: float = Field(GRAVITY_M_S2, gt=0, description="Local gravity (m/s²).")
    max_dt_s: float = Field(
        0.5, gt=0, description="A sample interval longer than this (s) is a time jump: the "
        "attitude is re-initialised from that sample's accel/mag instead of integrating one "
        "gyro reading over the gap (flag TIME_JUMP). 0.5 s is longer than the interval of any "
        "IMU stream (≥ 2 Hz) and a short dropout, and shorter than the time over which a held "
        "rate goes wrong by more than one accel/mag fix does (≈ 1 rad/s · 0.5 s ≫ a few "
        "degrees)."
    )
    mag_delay_s: float = Field(
        0.0, ge=0, le=D.MAX_MAG_DELAY_S, description="The magnetometer lags the gyro by this "
        "much (s): each magnetometer sample is rotated forward by the bias-corrected gyro "
        "rotation over this interval before the filter sees it (causal). 0 = off."
    )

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


def _batch3(v, name: str, n: int | None) -> np.ndarray:
    a = np.ascontiguousarray(v, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n):
        want = f"({n}, 3)" if n is not None else "(N, 3)"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    return a


def sample_intervals(n: int, rate_hz: float | None, timestamps_s, dts=None) -> np.ndarray:
    """Per-sample dt: as given (``dts``, seconds before each sample), from timestamps (the first
    sample gets the median interval) or a rate.

    Non-increasing timestamps (a dt ≤ 0) or a non-finite dt give a held sample (kernel).
    """
    if dts is not None:
        if timestamps_s is not None:
            raise ValueError("give timestamps_s or dts, not both")
        d = np.ascontiguousarray(dts, dtype=np.float64).reshape(-1)
        if d.shape[0] != n:
            raise ValueError(f"dts has {d.shape[0]} entries for {n} samples")
        return d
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


class Variant:
    """The one declaration of a filter variant.

    ``init(s, p, w, q, acc_mean, mag_mean, has_mag)`` sets the variant's states around the
    attitude ``q`` (body→NED) and the mean accel/mag seen at rest; ``update(s, p, w, gyr, acc,
    mag, use_mag, dt) -> flags`` advances one sample (bias-corrected gyro, delay-compensated
    magnetometer) and leaves the estimate in ``s.q``. ``state`` and ``work`` are the variant's
    own entries of the state and scratch records (after the driver's, :data:`.kernels.
    DRIVER_STATE`); ``derived`` its kernel parameters beyond the ``Params`` fields. ``order``
    sorts the variants in listings (the thesis's order for its five). ``bias_state`` names a
    state entry (3,) holding a gyro bias the variant learns on top of the driver's (reported
    with it as ``gyro_bias_rad_s``). ``claim(state) -> AttitudeClaim`` (:mod:`.claimed`): what a
    Kalman variant's covariance says of its attitude error (None: it has none).
    """

    def __init__(self, name: str, Params: type[CommonParams], init, update, *,
                 state: Sequence[Var] = (), work: Sequence[Var] = (),
                 derived: Sequence[Derived] = (), uses_mag: bool = True, order: int = 100,
                 summary: str = "", bias_state: str | None = None, claim=None):
        self.name = name
        self.claim = claim
        self.Params = Params
        self.uses_mag = uses_mag
        self.order = order
        self.summary = summary
        self.bias_state = bias_state
        self.layout = Layout((*D.DRIVER_STATE, *state), (*D.DRIVER_WORK, *work), Params, derived)
        self.update_kernel, self.run_kernel = D.make_driver(init, update, name)
        self._core = (init, update)
        self.compiled = False

    def signatures(self) -> tuple[tuple, tuple]:
        """The argument types :class:`AttitudeFilter` calls ``update_kernel`` and ``run_kernel``
        with (the only ones they are compiled for)."""
        from numba import typeof, types

        buf = typeof(np.zeros(1, self.layout.buffer))
        f8, b1, vec, rows = types.float64, types.boolean, types.float64[::1], types.float64[:, ::1]
        return ((buf, vec, vec, vec, b1, f8, b1, vec, vec),
                (buf, rows, rows, rows, b1, vec, rows, types.int64[::1]))

    def _core_signatures(self) -> tuple[tuple, tuple]:
        """The argument types the driver calls the variant's ``init`` and ``update`` with."""
        from numba import typeof, types

        rec = typeof(np.zeros(1, self.layout.buffer)).dtype
        s, p, w = rec.typeof("s"), rec.typeof("p"), rec.typeof("w")
        v3, q4, b1 = w.typeof("acc_in"), w.typeof("q_init"), types.boolean
        return (s, p, w, q4, v3, v3, b1), (s, p, w, v3, v3, v3, b1, types.float64)

    def compile(self, progress: Callable[[str], None] | None = None) -> None:
        """Compile this variant's entry points, or load them from the cache (a warm start: no
        compiling at all), and close them to other argument types. Called by the first
        ``update``/``run``; ``triax estimate`` calls it first to show ``progress`` (one text per
        step, only when something is compiled)."""
        with _COMPILING:
            if self.compiled:
                return
            t0 = time.monotonic()
            sigs = self.signatures()
            entries = self._entries
            cold = not self._cached(sigs)
            say = progress if progress is not None and cold else _silent
            if cold:
                # another process starting this variant (a second triax, a test worker) waits
                # for this one's files and loads them, rather than compiling it too
                with compile_lock(self.update_kernel, self.name) as waited:
                    cold = not (waited and self._cached(sigs))
                    if cold:
                        self._compile_cold(sigs, say)
                    else:
                        say(f"{self.name}: another process compiled it: loading it")
            if not cold:
                for d, sig in zip(entries, sigs, strict=True):
                    d.compile(sig)
            for d in entries:
                d.disable_compile()
            self.compiled = True
            if cold:
                where = cache_dir(self.update_kernel)
                say(f"{self.name} compiled in {time.monotonic() - t0:.1f} s (cached in "
                    f"{where} for the next start)")

    @property
    def _entries(self) -> tuple:
        return self.update_kernel, self.run_kernel

    def _cached(self, sigs) -> bool:
        """Whether the disk cache holds both entry points for the current sources."""
        return all(is_cached(d, sig) for d, sig in zip(self._entries, sigs, strict=True))

    def _compile_cold(self, sigs, say: Callable[[str], None]) -> None:
        """The variant's own functions first (another process may hold the shared driver's lock
        meanwhile), then the shared driver, then the two entry points."""
        head = f"compiling {self.name}"
        say(f"{head}, step 1 of 4: its filter (no cached build of this code: the first start "
            "after a change or an install)")
        for fn, sig in zip(self._core, self._core_signatures(), strict=True):
            fn.compile(sig)
        cached = D.shared_cached(params_record(CommonParams))

        def shared(waited: bool | None) -> None:
            how = ("already loaded by this process" if waited is None else
                   "another process compiled it: loading" if waited else
                   "loading it" if cached else "compiling it once for every variant")
            say(f"{head}, step 2 of 4: the shared driver ({how})")

        D.compile_shared(params_record(CommonParams), shared)
        say(f"{head}, step 3 of 4: update()")
        self.update_kernel.compile(sigs[0])
        say(f"{head}, step 4 of 4: run()")
        self.run_kernel.compile(sigs[1])

    def __call__(self, rate_hz: float, params: CommonParams | dict | None = None, *,
                 frame: Frame = "NED", quat0=None) -> AttitudeFilter:
        return AttitudeFilter(self, rate_hz, params, frame=frame, quat0=quat0)

    def __repr__(self) -> str:
        return f"Variant({self.name!r})"


_PHASES = ("uninitialised", "calibrating", "running")
_COMPILING = threading.RLock()


def _silent(text: str) -> None:
    pass


class FilterState(Mapping):
    """A named snapshot (copies) of a filter's state, like VQF's ``getState()``: read entries as
    attributes or keys; :meth:`describe` says what each one is."""

    def __init__(self, values: dict, docs: dict):
        self._values = values
        self._docs = docs

    def __getitem__(self, name):
        return self._values[name]

    def __getattr__(self, name):
        try:
            return self._values[name]
        except KeyError:
            raise AttributeError(name) from None

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def doc(self, name: str) -> str:
        return self._docs.get(name, "")

    def describe(self) -> str:
        width = max(len(k) for k in self._values)
        return "\n".join(f"{k:{width}s}  {self._docs.get(k, '')}" for k in self._values)

    def __repr__(self) -> str:
        return f"FilterState({', '.join(self._values)})"


_ZERO3 = np.zeros(3)  # the magnetometer of a 6D sample (never written)
_empty = np.empty
_tuple_new = tuple.__new__  # Attitude._make without its call: a NamedTuple is its tuple
_ndarray = np.ndarray


def _vec3(v, name: str) -> np.ndarray:
    """``v`` as a float64 array of 3 the kernels take (itself when it is one, else a copy)."""
    if (type(v) is np.ndarray and v.shape == (3,) and v.dtype == np.float64
            and v.flags.c_contiguous and v.flags.writeable):
        return v
    a = np.array(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{name} must have 3 components, got shape {np.shape(v)}")
    return a


class AttitudeFilter:
    """One filter instance of a :class:`Variant` (build it with ``variant(rate_hz, params)`` or
    :func:`triax.services.estimate.make_filter`)."""

    def __init__(self, variant: Variant, rate_hz: float,
                 params: CommonParams | dict | None = None, *, frame: Frame = "NED",
                 quat0=None):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        if frame not in ("NED", "ENU"):
            raise ValueError(f"frame must be 'NED' or 'ENU', got {frame!r}")
        if params is None:
            params = variant.Params()
        elif isinstance(params, dict):
            params = variant.Params(**params)
        elif not isinstance(params, variant.Params):
            got = type(params).__name__
            raise TypeError(f"{variant.name} takes {variant.Params.__name__}, got {got}")
        D.check_mag_delay(params.mag_delay_s, 1.0 / rate_hz)
        self.variant = variant
        self.rate_hz = float(rate_hz)
        self.params = params
        self.frame = frame
        self._buf = variant.layout.new_buffer(params)
        self._uses_mag = variant.uses_mag
        self._dt = 1.0 / self.rate_hz
        self._enu = frame == "ENU"
        #: the compiled update once the variant is (closed to other argument types: a call with
        #: others raises TypeError instead of compiling again)
        self._update_kernel = variant.update_kernel if variant.compiled else None
        self.reset(quat0)

    @property
    def name(self) -> str:
        return self.variant.name

    @property
    def Params(self) -> type[CommonParams]:  # noqa: N802 — the class attribute of old
        return self.variant.Params

    @property
    def uses_mag(self) -> bool:
        return self.variant.uses_mag

    # -- state ---------------------------------------------------------------------------------

    def reset(self, quat0=None) -> None:
        """Forget everything; start again from the next valid sample, or from ``quat0``
        (scalar-first, body→earth in this filter's frame) if given."""
        s = self._buf["s"]
        s[...] = np.zeros((), dtype=s.dtype)
        s["q"] = [1.0, 0.0, 0.0, 0.0]
        if quat0 is not None:
            q = np.asarray(quat0, dtype=np.float64).reshape(4)
            q = q / np.linalg.norm(q)
            if self.frame == "ENU":
                q = quat_multiply(Q_ENU_FROM_NED, q)
            s["has_q0"] = True
            s["q0"] = q
            s["q"] = q

    def _to_frame(self, q_ned: np.ndarray) -> np.ndarray:
        return quat_multiply(Q_ENU_FROM_NED, q_ned) if self.frame == "ENU" else q_ned

    @property
    def quat(self) -> np.ndarray:
        return self._to_frame(self._buf["s"]["q"][0].copy())

    @property
    def gyro_bias_rad_s(self) -> np.ndarray:
        """The whole gyro bias: the rest calibration's plus what the variant learns."""
        s = self._buf["s"][0]
        bias = s["bias"].copy()
        if self.variant.bias_state is not None:
            bias += s[self.variant.bias_state]
        return bias

    def state(self) -> FilterState:
        """A named, documented snapshot: the estimate, gyro bias, phase, the last sample's
        flags and innovations, and every public state entry of the variant (its Kalman states
        and covariance blocks, its references)."""
        s = self._buf["s"][0]
        flags = Flag(int(s["flags"]))
        values = {
            "quat": self.quat,
            "gyro_bias_rad_s": self.gyro_bias_rad_s,
            "phase": _PHASES[int(s["phase"])],
            "flags": flags,
            "mag_disturbed": bool(flags & Flag.MAG_DISTURBED),
            "acc_disturbed": bool(flags & Flag.ACC_DISTURBED),
            "acc_innovation": float(np.sqrt(s["acc_innov_sq"])),
            "mag_innovation": float(np.sqrt(s["mag_innov_sq"])),
            "time_jumps": int(s["time_jumps"]),
        }
        docs = {
            "quat": f"the estimate, body→{self.frame}, scalar first",
            "gyro_bias_rad_s": "gyro bias subtracted from the input (rad/s), with the "
            "variant's own estimate",
            "phase": "uninitialised, calibrating (initial rest) or running",
            "flags": "the last sample's Flag bits",
            "mag_disturbed": "the last sample's magnetometer was judged disturbed",
            "acc_disturbed": "the last sample's accelerometer was judged disturbed",
            "acc_innovation": "norm of the last accelerometer innovation (measured − predicted "
            "gravity direction, before the correction)",
            "mag_innovation": "norm of the last magnetometer innovation",
            "time_jumps": "samples whose dt exceeded max_dt_s",
        }
        driver = {v.name for v in D.DRIVER_STATE}
        for v in self.variant.layout.state_vars:
            if v.public and v.name not in driver:
                values[v.name] = np.array(s[v.name])
                docs[v.name] = v.doc
        if self.variant.claim is not None:
            std = (math.nan, math.nan)  # no covariance before the initial rest is over
            if values["phase"] == "running":
                c = self.variant.claim(FilterState(values, docs))
                std = (c.tilt_std_rad, c.heading_std_rad)
            values["tilt_std_rad"], values["heading_std_rad"] = std
            docs["tilt_std_rad"] = ("the RMS tilt error the covariance claims (rad, "
                                    "services/estimate/claimed.py; NaN until running)")
            docs["heading_std_rad"] = "the heading error's 1-σ the covariance claims (rad)"
        return FilterState(values, docs)

    def params_hash(self) -> str:
        return self.params.digest()

    def kernel_params(self) -> dict[str, float]:
        """The parameter record the compiled kernels read, by name."""
        return self.variant.layout.unpack_params(self._buf)

    # -- processing ----------------------------------------------------------------------------

    def update(self, gyr, acc, mag=None, dt: float | None = None) -> Attitude:
        """One sample: gyro rad/s, accel m/s² (specific force), mag any unit or None (6D).

        The compiled kernel takes float64 arrays of 3 and a float dt as they are (its argument
        types are checked by numba's dispatcher, in C); anything else is converted first —
        lists and tuples without asking the dispatcher, whose refusal costs ~1 ms."""
        q = _empty(4)
        e = _empty(3)
        use_mag = mag is not None and self._uses_mag
        flags = -1
        kernel = self._update_kernel
        if kernel is not None and type(gyr) is _ndarray and type(acc) is _ndarray and (
                mag is None or type(mag) is _ndarray):
            try:  # noqa: SIM105 — contextlib.suppress costs more than the call itself
                flags = kernel(self._buf, gyr, acc, _ZERO3 if mag is None else mag, use_mag,
                               self._dt if dt is None else dt, self._enu, q, e)
            except TypeError:  # arguments of other types: converted below
                pass
        if flags < 0:
            flags = self._update_converted(gyr, acc, mag, use_mag, dt, q, e)
        return _tuple_new(Attitude, (q, e, flags))

    def _update_converted(self, gyr, acc, mag, use_mag, dt, q, e) -> int:
        """The first call (compiles the variant, or loads it), or inputs to convert."""
        self.variant.compile()
        self._update_kernel = self.variant.update_kernel
        g = _vec3(gyr, "gyr")
        a = _vec3(acc, "acc")
        m = _vec3(mag, "mag") if mag is not None else _ZERO3
        step_dt = self._dt if dt is None else float(dt)
        return self.variant.update_kernel(self._buf, g, a, m, use_mag, step_dt, self._enu, q, e)

    def run(self, gyr, acc, mag=None, *, rate_hz: float | None = None, timestamps_s=None,
            dts=None) -> RunResult:
        """N samples at once; the same as N successive :meth:`update` calls (to the last bits:
        the two are compiled apart, and fastmath's contraction may round them differently).

        Each sample's dt: ``dts`` (N,), the seconds before each sample (what :meth:`update`
        takes as ``dt``), or from ``timestamps_s`` (N,): their differences, the first sample
        the median one; else ``1 / rate_hz`` (default: the constructor's rate).
        """
        g = _batch3(gyr, "gyr", None)
        n = g.shape[0]
        a = _batch3(acc, "acc", n)
        use_mag = mag is not None and self.variant.uses_mag
        m = _batch3(mag, "mag", n) if mag is not None else np.zeros((n, 3))
        d = sample_intervals(n, rate_hz or self.rate_hz, timestamps_s, dts)
        out_q = np.empty((n, 4))
        out_f = np.empty(n, dtype=np.int64)
        self.variant.compile()
        try:
            self.variant.run_kernel(self._buf, g, a, m, use_mag, d, out_q, out_f)
        except TypeError:  # read-only inputs: the kernel takes writable arrays only
            g, a, m, d = (np.array(x, dtype=np.float64) for x in (g, a, m, d))
            self.variant.run_kernel(self._buf, g, a, m, use_mag, d, out_q, out_f)
        if self.frame == "ENU":
            out_q = quat_multiply(Q_ENU_FROM_NED, out_q)
        return RunResult(out_q, out_f)
