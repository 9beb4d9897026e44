"""The estimator service: one filter variant on the rig's IMU stream.

:class:`EstimatorCore` is pure (ImuSample in, AttitudeEstimate out; no bus): it takes each
sample's dt from the device timestamps, flags sequence gaps, and counts bad inputs.
:class:`EstimatorService` is the loop around it (:class:`triax.flow.Service`): the Zenoh
callback only puts each decoded batch into the bounded queue (when it is full the bus waits;
nothing is dropped), the service thread takes what is queued in order, runs the core on it in
one go, publishes the estimates (one batch, in the wire codec) on
``triax/<rig>/attitude/<variant>`` and its health (:mod:`triax.health`) on
``triax/<rig>/health/estimate-<variant>`` about once a second. It takes IMU samples of one
source only (:mod:`triax.sources`): another run's, or a second ingest's, are refused and counted
in ``foreign``.

dt rule (per sample, seconds):

- the first sample fed to the filter: ``1 / rate_hz`` (the nominal rate, ``--rate``);
- later samples: ``(t_device_ns − t_device_ns of the previous sample fed) · 1e-9`` — the real
  interval, so a gap or a change of the device's rate is integrated correctly;
- a device time that does not increase (a device clock reset): the nominal interval again, and
  the sample counts in ``time_backwards``.

A sample whose ``seq`` is not the previous one + 1 is published with ``gap=True`` and counted
(``gaps``; ``lost_samples`` adds up the missing seqs of forward jumps). A sample with a
missing or non-finite gyro or accel value is not fed to the filter at all: its estimate
repeats the previous one with ``Flag.HELD`` added (``bad_inputs``), and the next valid
sample's dt runs from the last sample the filter saw. (The filters hold on non-finite
gyro/accel themselves, but a sample is safest never reaching the compiled state at all.) A
sample whose magnetometer alone is missing or non-finite still runs, without it (6D: the
filter flags it ``NO_MAG``; counted in ``mag_missing``), as a dropped-out magnetometer should
not stop the gyro integration.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from triax.schemas import (
    MAX_BATCH,
    AttitudeEstimate,
    FilterStateSample,
    ImuSample,
    ServiceHealth,
    StreamEnd,
    codec,
    keys,
)
from triax.schemas.codec import Columns
from triax.schemas.filter_state import STD_MAX_RAD
from triax.schemas.imu import MISSING_ACC, MISSING_GYR, MISSING_MAG

from triax.conventions import quat_to_euler
from triax.flow import Service
from triax.health import SAMPLES, HealthFields, Latencies
from triax.sources import Source

from . import VARIANTS, Attitude, Flag, make_filter

log = logging.getLogger("triax.estimate")
_VECTOR_MIN = 16  # batches this long go through numpy and run(); shorter ones sample by sample
_HELD = int(Flag.HELD)


def _finite(v) -> bool:
    return bool(np.isfinite(v).all())


def _owned(column) -> np.ndarray:
    """A column as a writeable C-contiguous float64 copy: a decoded batch's columns are
    read-only views of the payload, and numba compiles a read-only array as another type."""
    return np.array(column, dtype=np.float64, order="C")


def service_name(variant: str) -> str:
    """The ``<service>`` part of the health key: ``estimate-<variant>``."""
    return f"estimate-{variant}"


def _claimed(std: float | None) -> float | None:
    """A claimed σ as FilterState carries it: None when there is none, or when it is beyond
    what the schema bounds (an unknown heading grows without limit)."""
    if std is None or not math.isfinite(std) or std > STD_MAX_RAD:
        return None
    return float(std)


@dataclass(frozen=True)
class EstimatorConfig:
    variant: str
    rig: str = "rig1"
    rate_hz: float = 100.0
    params: dict = field(default_factory=dict)
    use_mag: bool = True
    health_period_s: float = 1.0
    idle_after_s: float = 1.0
    queue_samples: int = 8192  #: input samples queued at most (then the bus waits)
    batch_samples: int = MAX_BATCH  #: samples estimated in one go (one message out) at most
    #: publish FilterStateSample on triax/<rig>/filter_state/<variant> at most this often
    #: (Hz); 0 = not at all
    filter_state_hz: float = 0.0


class EstimatorCore:
    """One filter; ImuSample → AttitudeEstimate. Not thread-safe: feed it from one thread."""

    def __init__(self, variant: str, rig: str = "rig1", rate_hz: float = 100.0,
                 params: dict | None = None, *, use_mag: bool = True,
                 source: Source | None = None) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.variant = variant
        self.rig = rig
        self._source = (source or Source()).fields  # stamped on every estimate
        self.rate_hz = float(rate_hz)
        self.use_mag = use_mag
        self.filter = make_filter(variant, self.rate_hz, params or None, frame="NED")
        self._batch_run = variant in VARIANTS  # peers run() at one fixed rate only
        self.params_hash = self.filter.params_hash()
        self.counters = {"samples": 0, "gaps": 0, "lost_samples": 0, "time_backwards": 0,
                         "bad_inputs": 0, "mag_missing": 0, "held": 0, "nonfinite_outputs": 0}
        self._prev_seq: int | None = None
        self._prev_t_ns: int | None = None
        self._out_seq = 0
        self.last_dt_s: float | None = None
        self._last_dt = 0.0
        self._last_att: Attitude | None = None

    def filter_state(self, seq: int) -> FilterStateSample | None:
        """The filter's state after the last sample, as a message (None for a peer, or before
        any sample)."""
        state = getattr(self.filter, "state", None)
        if state is None or self._prev_seq is None:
            return None
        st = state()
        bias = st.gyro_bias_rad_s
        return FilterStateSample(
            rig=self.rig, seq=seq, t_device_ns=self._prev_t_ns or 0, t_host_ns=time.time_ns(),
            **self._source, variant=self.variant, input_seq=self._prev_seq, phase=st.phase,
            gyro_bias_rad_s=(float(bias[0]), float(bias[1]), float(bias[2])),
            acc_innovation=st.acc_innovation, mag_innovation=st.mag_innovation,
            mag_disturbed=st.mag_disturbed, acc_disturbed=st.acc_disturbed,
            flags=int(st.flags), time_jumps=st.time_jumps,
            tilt_std_rad=_claimed(st.get("tilt_std_rad")),
            heading_std_rad=_claimed(st.get("heading_std_rad")))

    # ---- one sample (the reference semantics; the service goes by batches) ------------------
    def process(self, sample: ImuSample, t_receipt_ns: int | None = None
                ) -> AttitudeEstimate | None:
        """The estimate for one sample (``None`` only if the filter's output is not finite,
        which the bus could not carry; counted in ``nonfinite_outputs``).

        ``t_receipt_ns`` (``time.perf_counter_ns()`` when the sample was received) gives
        ``latency_s``: receipt → this estimate is built (just before publication).
        """
        out = self.process_batch(codec.from_messages([sample]),
                                 None if t_receipt_ns is None else [t_receipt_ns])
        return out.message(0) if out is not None else None

    # ---- a batch ----------------------------------------------------------------------------
    def process_batch(self, batch, t_receipt_ns=None) -> Columns | None:
        """The estimates of a batch of samples (:class:`~triax.schemas.codec.Columns`, or a
        pydantic ImuBatch), one per sample in order (samples whose output is not finite are
        left out and counted), exactly as :meth:`process` one by one. ``t_receipt_ns``: per
        sample, ``time.perf_counter_ns()`` at receipt (for ``latency_s``). A small batch goes
        sample by sample (``update()``), a larger one through numpy and the filter's
        ``run()`` with the dts of the rule."""
        n = len(batch)
        self.counters["samples"] += n
        if n < _VECTOR_MIN:
            quat, euler, flags, gap = self._small(batch)
        else:
            quat, euler, flags, gap = self._vector(batch)
        self.counters["held"] += int(np.count_nonzero(flags & _HELD))
        ok = np.isfinite(quat).all(axis=1) & np.isfinite(euler).all(axis=1)
        keep = None if ok.all() else np.flatnonzero(ok)
        if keep is not None:
            self.counters["nonfinite_outputs"] += n - len(keep)
            if not len(keep):
                return None
        return self._estimates(batch, keep, quat, euler, flags, gap, t_receipt_ns)

    def _small(self, batch):
        """Sample by sample: the rule of the module's docstring, literally."""
        n = len(batch)
        gyrs = _owned(batch.gyr_rad_s).reshape(n, 3)
        accs = _owned(batch.acc_m_s2).reshape(n, 3)
        mags = _owned(batch.mag_gauss).reshape(n, 3) \
            if self.use_mag else None
        missing = np.asarray(batch.missing).tolist()
        t_dev = np.asarray(batch.t_device_ns).tolist()
        quat = np.empty((n, 4))
        euler = np.empty((n, 3))
        flags = np.empty(n, dtype=np.int64)
        gaps = np.empty(n, dtype=bool)
        for i, seq in enumerate(np.asarray(batch.seq).tolist()):
            gaps[i] = self._gap_one(seq)
            g, a = gyrs[i], accs[i]
            m = mags[i] if mags is not None else None
            if m is not None and (missing[i] & MISSING_MAG or not _finite(m)):
                self.counters["mag_missing"] += 1
                m = None
            if not missing[i] & (MISSING_GYR | MISSING_ACC) and _finite(g) and _finite(a):
                dt = self._dt_one(t_dev[i])
                self.last_dt_s = dt
                att = self.filter.update(g, a, m, dt=dt)
                self._last_att = att
            else:  # not fed to the filter: the previous estimate again, flagged
                self.counters["bad_inputs"] += 1
                self.last_dt_s = None
                att = self._held(self._last_att)
            quat[i] = att.quat
            euler[i] = att.euler_rad
            flags[i] = int(att.flags)
        return quat, euler, flags, gaps

    def _held(self, prev: Attitude | None) -> Attitude:
        if prev is None:
            q = self.filter.quat
            return Attitude(q, quat_to_euler(q), int(Flag.HELD | Flag.UNINITIALISED))
        return Attitude(prev.quat, prev.euler_rad, int(prev.flags) | int(Flag.HELD))

    def _gap_one(self, seq: int) -> bool:
        gap = self._prev_seq is not None and seq != self._prev_seq + 1
        if gap:
            self.counters["gaps"] += 1
            if seq > self._prev_seq + 1:
                self.counters["lost_samples"] += seq - self._prev_seq - 1
        self._prev_seq = seq
        return gap

    def _dt_one(self, t_ns: int) -> float:
        if self._prev_t_ns is None:
            dt = 1.0 / self.rate_hz
        elif t_ns > self._prev_t_ns:
            dt = (t_ns - self._prev_t_ns) * 1e-9
        else:
            self.counters["time_backwards"] += 1
            dt = 1.0 / self.rate_hz
        self._prev_t_ns = t_ns
        return dt

    def _vector(self, batch):
        """The same rule with numpy over the batch, the good samples through run()."""
        n = len(batch)
        seq = np.asarray(batch.seq, dtype=np.int64)
        t_dev = np.asarray(batch.t_device_ns, dtype=np.int64)
        gap = self._gaps(seq)
        gyr = _owned(batch.gyr_rad_s).reshape(n, 3)
        acc = _owned(batch.acc_m_s2).reshape(n, 3)
        mag = _owned(batch.mag_gauss).reshape(n, 3) \
            if self.use_mag else None
        # a vector that is not finite has its missing bit (the model's and the codec's rule:
        # checked where it arrived), so the mask says it all
        missing = np.asarray(batch.missing, dtype=np.int64)
        if not missing.any():
            q, e, f = self._filter(gyr, acc, mag, self._dts(t_dev))
            self.last_dt_s = float(self._last_dt)
            self._last_att = Attitude(q[-1].copy(), e[-1].copy(), int(f[-1]))
            return q, e, f, gap
        good = (missing & (MISSING_GYR | MISSING_ACC)) == 0
        mag_ok = None
        if mag is not None:
            mag_ok = (missing & MISSING_MAG) == 0
            if mag_ok.all():
                mag_ok = None
            else:
                self.counters["mag_missing"] += int(n - np.count_nonzero(mag_ok))
        quat = np.empty((n, 4))
        euler = np.empty((n, 3))
        flags = np.empty(n, dtype=np.int64)
        prev = self._last_att
        idx = np.flatnonzero(good)
        if idx.size:
            dts = self._dts(t_dev[idx])
            q, e, f = self._segments(gyr[idx], acc[idx], None if mag is None else mag[idx],
                                     None if mag_ok is None else mag_ok[idx], dts)
            quat[idx], euler[idx], flags[idx] = q, e, f
            self.last_dt_s = float(dts[-1]) if good[-1] else None
            self._last_att = Attitude(q[-1].copy(), e[-1].copy(), int(f[-1]))
        if idx.size < n:
            self._hold(~good, prev, quat, euler, flags)
            self.counters["bad_inputs"] += n - idx.size
            if not good[-1]:
                self.last_dt_s = None
        return quat, euler, flags, gap

    def _gaps(self, seq: np.ndarray) -> np.ndarray:
        """Per sample: its seq is not the previous one + 1 (counted: gaps, lost_samples)."""
        expected = np.empty_like(seq)
        expected[1:] = seq[:-1] + 1
        expected[0] = seq[0] if self._prev_seq is None else self._prev_seq + 1
        gap = seq != expected
        if gap.any():
            jump = (seq - expected)[gap]
            self.counters["gaps"] += int(gap.sum())
            self.counters["lost_samples"] += int(jump[jump > 0].sum())
        self._prev_seq = int(seq[-1])
        return gap

    def _dts(self, t_ns: np.ndarray) -> np.ndarray:
        """dt in s of each sample fed to the filter (see the module's rule)."""
        prev = np.empty_like(t_ns)
        prev[1:] = t_ns[:-1]
        prev[0] = t_ns[0] - 1 if self._prev_t_ns is None else self._prev_t_ns
        step = t_ns - prev
        dts = step * 1e-9
        back = step <= 0
        if self._prev_t_ns is None:
            dts[0] = 1.0 / self.rate_hz
        if back.any():
            self.counters["time_backwards"] += int(back.sum())
            dts[back] = 1.0 / self.rate_hz
        self._prev_t_ns = int(t_ns[-1])
        self._last_dt = dts[-1]
        return dts

    def _segments(self, gyr, acc, mag, mag_ok, dts):
        """:meth:`_filter` over each run of consecutive samples with, and without, their
        magnetometer (``mag_ok``: per sample; None: all have it)."""
        if mag_ok is None:
            return self._filter(gyr, acc, mag, dts)
        n = len(dts)
        q = np.empty((n, 4))
        e = np.empty((n, 3))
        f = np.empty(n, dtype=np.int64)
        cuts = [0, *(np.flatnonzero(np.diff(mag_ok.astype(np.int8))) + 1).tolist(), n]
        for i, j in itertools.pairwise(cuts):
            m = mag[i:j] if mag_ok[i] else None
            q[i:j], e[i:j], f[i:j] = self._filter(gyr[i:j], acc[i:j], m, dts[i:j])
        return q, e, f

    def _filter(self, gyr, acc, mag, dts):
        """The filter over consecutive samples with these dts: ``run()`` (our variants), or
        ``update()`` sample by sample (a peer runs at one fixed rate)."""
        if self._batch_run:
            res = self.filter.run(gyr, acc, mag, dts=dts)
            return res.quat, res.euler_rad, res.flags
        n = len(dts)
        q = np.empty((n, 4))
        e = np.empty((n, 3))
        f = np.empty(n, dtype=np.int64)
        for i in range(n):
            att = self.filter.update(gyr[i], acc[i], None if mag is None else mag[i],
                                     dt=float(dts[i]))
            q[i], e[i], f[i] = att.quat, att.euler_rad, att.flags
        return q, e, f

    def _hold(self, bad, prev: Attitude | None, quat, euler, flags) -> None:
        """Samples not fed to the filter repeat the estimate before them (``prev`` before the
        batch), flagged HELD; before any valid sample: the identity, also UNINITIALISED."""
        n = len(bad)
        src = np.maximum.accumulate(np.where(~bad, np.arange(n), -1))
        first = np.flatnonzero(bad & (src < 0))
        if first.size:
            att = self._held(prev)
            quat[first], euler[first], flags[first] = att.quat, att.euler_rad, att.flags
        later = np.flatnonzero(bad & (src >= 0))
        if later.size:
            quat[later], euler[later] = quat[src[later]], euler[src[later]]
            flags[later] = flags[src[later]] | int(Flag.HELD)

    def _estimates(self, batch, keep, quat, euler, flags, gap, t_receipt_ns) -> Columns:
        """The output batch, as columns (trusted: computed here, not checked again)."""
        now = time.perf_counter_ns()
        seq_in = np.asarray(batch.seq)
        t_dev = np.asarray(batch.t_device_ns)
        t_host = np.asarray(batch.t_host_ns)
        if keep is not None:
            seq_in, t_dev, t_host = seq_in[keep], t_dev[keep], t_host[keep]
            quat, euler, flags, gap = quat[keep], euler[keep], flags[keep], gap[keep]
        m = len(seq_in)
        if t_receipt_ns is None:
            latency = np.zeros(m)
        else:
            receipt = np.asarray(t_receipt_ns, dtype=np.int64)
            if keep is not None:
                receipt = receipt[keep]
            latency = np.maximum(0.0, (now - receipt) * 1e-9)
        out = codec.columns(
            AttitudeEstimate, self.rig, self._source["run_id"], self._source["session_id"],
            variant=self.variant, params_hash=self.params_hash,
            seq=np.arange(self._out_seq, self._out_seq + m), t_device_ns=t_dev,
            t_host_ns=np.full(m, time.time_ns()), quat_wxyz=quat, euler_rad=euler,
            flags=flags, input_seq=seq_in, input_t_device_ns=t_dev, input_t_host_ns=t_host,
            latency_s=latency, gap=gap)
        self._out_seq += m
        return out


def warm_up(variant: str, rate_hz: float, params: dict | None, use_mag: bool) -> None:
    """One update and one run on a throwaway filter, called as the service calls them: numba
    compiles (or loads its cache) now, not on the first real samples."""
    f = make_filter(variant, rate_hz, params or None, frame="NED")
    gyr = np.zeros((2, 3))
    acc = np.tile([0.0, 0.0, -9.81], (2, 1))
    mag = np.tile([0.2, 0.0, 0.4], (2, 1)) if use_mag else None
    f.update(gyr[0], acc[0], None if mag is None else mag[0], dt=1.0 / rate_hz)
    f.run(gyr, acc, mag, rate_hz=rate_hz, timestamps_s=np.array([0.0, 1.0 / rate_hz]))


class EstimatorService(Service):
    """The loop (:class:`triax.flow.Service`). ``bus`` is a :class:`triax.bus.Bus`."""

    def __init__(self, config: EstimatorConfig, bus) -> None:
        self.name = service_name(config.variant)
        super().__init__(bus, config.rig, queue_samples=config.queue_samples,
                         health_period_s=config.health_period_s, logger=log)
        self.cfg = config
        self.batch_samples = config.batch_samples
        self.core = EstimatorCore(config.variant, config.rig, config.rate_hz,
                                  config.params, use_mag=config.use_mag, source=bus.source)
        self.service = self.name
        self.pub = bus.publisher(AttitudeEstimate, keys.attitude(config.rig, config.variant))
        self.state_pub = None
        if config.filter_state_hz > 0 and hasattr(self.core.filter, "state"):
            self.state_pub = bus.publisher(FilterStateSample,
                                           keys.filter_state(config.rig, config.variant),
                                           data=False)
        self._state_seq = 0
        self._last_state = -float("inf")
        self.sub = None
        self.received = 0
        self.published = 0
        self.latencies = Latencies()
        self._last_input = None

    # ---- health -----------------------------------------------------------------------------
    def fields(self) -> HealthFields:
        now = time.monotonic()
        state = self.state
        if state == "running" and (self._last_input is None
                                   or now - self._last_input > self.cfg.idle_after_s):
            state = "waiting" if self._last_input is None else "idle"
        counters = {**self.core.counters, "received": self.received,
                    "published": self.published, **self.latencies.take(),
                    "filter_states": self._state_seq}
        return HealthFields(state, counters, {SAMPLES: self.published, "imu": self.received,
                                              "attitude": self.published})

    def report(self) -> ServiceHealth | None:
        """Publish a health report now."""
        return self.health.report()

    # ---- data -------------------------------------------------------------------------------
    def setup(self) -> None:
        warm_up(self.cfg.variant, self.cfg.rate_hz, self.cfg.params, self.cfg.use_mag)
        self.sub = self.subscribe(ImuSample, keys.imu(self.cfg.rig))

    def handle(self, t_receipt_ns: int, sample) -> None:
        """One sample or batch received at ``t_receipt_ns`` (``perf_counter_ns``)."""
        self.handle_batches([(t_receipt_ns, codec.as_columns(sample))])

    def process(self, items: list) -> None:
        self.handle_batches(items)

    def handle_batches(self, items: list) -> None:
        """Batches as queued, ``(t_receipt_ns, batch)``, estimated in one go."""
        self._last_input = time.monotonic()
        batches = [codec.as_columns(b) for _, b in items]
        self.received += sum(len(b) for b in batches)
        batch = batches[0] if len(batches) == 1 else codec.concat(batches)
        receipt = np.repeat([t for t, _ in items], [len(b) for b in batches])
        try:
            est = self.core.process_batch(batch, receipt)
        except Exception as exc:  # noqa: BLE001 — one bad batch never stops the service
            self.process_errors += 1
            self.health.error(f"samples seq {int(batch.seq[0])}…{int(batch.seq[-1])}: "
                              f"{exc!r}", f"process:{type(exc)}")
            return
        if est is None:
            return
        try:
            self.pub.put(est)
        except Exception as exc:  # noqa: BLE001
            self.publish_errors += 1
            self.health.error(f"publish failed: {exc!r}", f"publish:{type(exc)}")
            return
        self.published += len(est)
        self.latencies.extend(est.latency_s)
        self._maybe_filter_state()

    def _maybe_filter_state(self) -> None:
        """At most ``filter_state_hz`` messages a second (the newest state each time)."""
        if self.state_pub is None:
            return
        now = time.monotonic()
        if now - self._last_state < 1.0 / self.cfg.filter_state_hz:
            return
        self._last_state = now
        try:
            msg = self.core.filter_state(self._state_seq)
            if msg is not None:
                self.state_pub.put(msg)
                self._state_seq += 1
        except Exception as exc:  # noqa: BLE001 — inspection never stops the estimator
            self.health.error(f"filter_state publish failed: {exc!r}", "filter_state")

    def on_end(self, key: str, end: StreamEnd, taken: int) -> None:
        """The input stream ended: acknowledge it (health, at once) and end ours too."""
        self.acks.done(key, end, taken)
        try:
            self.pub.end(self.cfg.rig)
        except Exception as exc:  # noqa: BLE001
            self.health.error(f"could not end {self.pub.key}: {exc!r}", "end")
        self.health.report(reliable=True)

    def finish(self) -> None:
        with contextlib.suppress(Exception):  # the bus is closing
            self.pub.end(self.cfg.rig)


def parse_param_value(text: str):
    """``--param name=value`` values: JSON if it parses (numbers, true/false), else the text."""
    import json

    try:
        return json.loads(text)
    except ValueError:
        low = text.strip().lower()
        if low in ("true", "false"):
            return low == "true"
        return text


def load_params(variant: str, path: str | None, pairs: list[str] | None) -> dict:
    """Parameters from a JSON/TOML file (a flat table of the variant's Params, or a table named
    after the variant) overridden by ``name=value`` pairs. Checked against the variant's Params
    by the filter's constructor."""
    from . import PEERS, VARIANTS
    from .params_file import METADATA_KEYS, read_tables

    params: dict = {}
    if path:
        data = read_tables(path)
        if isinstance(data.get(variant), dict):
            data = data[variant]
        else:
            named = [k for k in data if k in VARIANTS or k in PEERS]
            if named:
                raise ValueError(f"{path} has parameters for {', '.join(named)}, not for "
                                 f"{variant}")
            data = {k: v for k, v in data.items() if k not in METADATA_KEYS}
        params.update(data)
    for pair in pairs or []:
        name, sep, value = pair.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"--param wants name=value, got {pair!r}")
        params[name.strip()] = parse_param_value(value.strip())
    return params


__all__ = ["EstimatorConfig", "EstimatorCore", "EstimatorService", "load_params",
           "parse_param_value", "service_name", "warm_up"]
