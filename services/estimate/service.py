"""The estimator service: one filter variant on the rig's IMU stream.

:class:`EstimatorCore` is pure (ImuSample in, AttitudeEstimate out; no bus): it takes each
sample's dt from the device timestamps, flags sequence gaps, and counts bad inputs.
:class:`EstimatorService` is the loop around it: the Zenoh callback only puts the sample into an
unbounded FIFO (never drops; Zenoh's callback threads never wait on the filter), the service
thread takes samples out in order, runs the core, publishes the estimate on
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
non-finite gyro, accel or (when used) magnetometer value is not fed to the filter at all: its
estimate repeats the previous one with ``Flag.HELD`` added (``bad_inputs``), and the next valid
sample's dt runs from the last sample the filter saw. (The filters hold on non-finite
gyro/accel themselves, but a sample is safest never reaching the compiled state at all.)
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from triax.schemas import AttitudeEstimate, FilterStateSample, ImuSample, ServiceHealth, keys

from triax.conventions import quat_to_euler
from triax.health import SAMPLES, HealthFields, HealthReporter, Latencies
from triax.sources import Source

from . import Attitude, Flag, make_filter

log = logging.getLogger("triax.estimate")


def service_name(variant: str) -> str:
    """The ``<service>`` part of the health key: ``estimate-<variant>``."""
    return f"estimate-{variant}"


@dataclass(frozen=True)
class EstimatorConfig:
    variant: str
    rig: str = "rig1"
    rate_hz: float = 100.0
    params: dict = field(default_factory=dict)
    use_mag: bool = True
    health_period_s: float = 1.0
    idle_after_s: float = 1.0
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
        self.params_hash = self.filter.params_hash()
        self.counters = {"samples": 0, "gaps": 0, "lost_samples": 0, "time_backwards": 0,
                         "bad_inputs": 0, "held": 0, "nonfinite_outputs": 0}
        self._prev_seq: int | None = None
        self._prev_t_ns: int | None = None
        self._out_seq = 0
        self.last_dt_s: float | None = None
        self._last_att: Attitude | None = None

    def _gap(self, sample: ImuSample) -> bool:
        gap = self._prev_seq is not None and sample.seq != self._prev_seq + 1
        if gap:
            self.counters["gaps"] += 1
            if sample.seq > self._prev_seq + 1:
                self.counters["lost_samples"] += sample.seq - self._prev_seq - 1
        self._prev_seq = sample.seq
        return gap

    def _dt(self, sample: ImuSample) -> float:
        """dt in s since the previous sample fed to the filter (see the module's rule)."""
        if self._prev_t_ns is None:
            dt = 1.0 / self.rate_hz
        elif sample.t_device_ns > self._prev_t_ns:
            dt = (sample.t_device_ns - self._prev_t_ns) * 1e-9
        else:
            self.counters["time_backwards"] += 1
            dt = 1.0 / self.rate_hz
        self._prev_t_ns = sample.t_device_ns
        return dt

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
            flags=int(st.flags), time_jumps=st.time_jumps)

    def process(self, sample: ImuSample, t_receipt_ns: int | None = None
                ) -> AttitudeEstimate | None:
        """The estimate for one sample (``None`` only if the filter's output is not finite,
        which the bus could not carry; counted in ``nonfinite_outputs``).

        ``t_receipt_ns`` (``time.perf_counter_ns()`` when the sample was received) gives
        ``latency_s``: receipt → this estimate is built (just before publication).
        """
        gap = self._gap(sample)
        self.counters["samples"] += 1
        gyr = np.asarray(sample.gyr_rad_s, dtype=np.float64)
        acc = np.asarray(sample.acc_m_s2, dtype=np.float64)
        mag = np.asarray(sample.mag_gauss, dtype=np.float64) if self.use_mag else None
        if (np.isfinite(gyr).all() and np.isfinite(acc).all()
                and (mag is None or np.isfinite(mag).all())):
            dt = self._dt(sample)
            self.last_dt_s = dt
            att = self.filter.update(gyr, acc, mag, dt=dt)
            self._last_att = att
        else:  # not fed to the filter: the previous estimate again, flagged
            self.counters["bad_inputs"] += 1
            self.last_dt_s = None
            prev = self._last_att
            if prev is None:
                q = self.filter.quat
                att = Attitude(q, quat_to_euler(q), int(Flag.HELD | Flag.UNINITIALISED))
            else:
                att = Attitude(prev.quat, prev.euler_rad, int(prev.flags) | int(Flag.HELD))
        if att.flags & Flag.HELD:
            self.counters["held"] += 1
        q = att.quat
        e = att.euler_rad
        if not (np.isfinite(q).all() and np.isfinite(e).all()):
            self.counters["nonfinite_outputs"] += 1
            return None
        latency = 0.0
        if t_receipt_ns is not None:
            latency = max(0.0, (time.perf_counter_ns() - t_receipt_ns) * 1e-9)
        msg = AttitudeEstimate(
            rig=self.rig, seq=self._out_seq, t_device_ns=sample.t_device_ns,
            t_host_ns=time.time_ns(), **self._source, variant=self.variant,
            params_hash=self.params_hash,
            quat_wxyz=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
            euler_rad=(float(e[0]), float(e[1]), float(e[2])), flags=int(att.flags),
            input_seq=sample.seq, input_t_device_ns=sample.t_device_ns,
            input_t_host_ns=sample.t_host_ns, latency_s=latency, gap=gap)
        self._out_seq += 1
        return msg


def warm_up(variant: str, rate_hz: float, params: dict | None, use_mag: bool) -> None:
    """One update on a throwaway filter: numba compiles (or loads its cache) now, not on the
    first real sample."""
    f = make_filter(variant, rate_hz, params or None, frame="NED")
    f.update(np.zeros(3), np.array([0.0, 0.0, -9.81]),
             np.array([0.2, 0.0, 0.4]) if use_mag else None, dt=1.0 / rate_hz)


class EstimatorService:
    """The loop. ``bus`` is a :class:`triax.bus.Bus`."""

    def __init__(self, config: EstimatorConfig, bus) -> None:
        self.cfg = config
        self.bus = bus
        self.core = EstimatorCore(config.variant, config.rig, config.rate_hz,
                                  config.params, use_mag=config.use_mag, source=bus.source)
        self.service = service_name(config.variant)
        self.pub = bus.publisher(AttitudeEstimate, keys.attitude(config.rig, config.variant))
        self.health = HealthReporter(bus, config.rig, self.service, self._health_fields,
                                     period_s=config.health_period_s, logger=log)
        self.state_pub = None
        if config.filter_state_hz > 0 and hasattr(self.core.filter, "state"):
            self.state_pub = bus.publisher(FilterStateSample,
                                           keys.filter_state(config.rig, config.variant),
                                           data=False)
        self._state_seq = 0
        self._last_state = -float("inf")
        self.queue: queue.SimpleQueue = queue.SimpleQueue()  # unbounded FIFO: never drops
        self.sub = None
        self.stop_event = threading.Event()
        self.state = "starting"
        self.received = 0
        self.published = 0
        self.publish_errors = 0
        self.process_errors = 0
        self.latencies = Latencies()
        self._last_input = None

    # ---- bus side (Zenoh threads) -----------------------------------------------------------
    def _on_imu(self, msg: ImuSample) -> None:
        self.queue.put((time.perf_counter_ns(), msg))
        self.received += 1  # a plain int under the GIL; read only for health

    # ---- health -----------------------------------------------------------------------------
    def _health_fields(self) -> HealthFields:
        now = time.monotonic()
        state = self.state
        if state == "running" and (self._last_input is None
                                   or now - self._last_input > self.cfg.idle_after_s):
            state = "waiting" if self._last_input is None else "idle"
        counters = {
            **self.core.counters,
            "received": self.received,
            "published": self.published,
            "queued": self.queue.qsize(),
            "dropped": 0,  # nothing is ever dropped: the FIFO is unbounded
            "publish_errors": self.publish_errors,
            "process_errors": self.process_errors,
            **self.latencies.take(),
            "filter_states": self._state_seq,
        }
        return HealthFields(state, counters, {SAMPLES: self.published, "imu": self.received,
                                              "attitude": self.published})

    def report(self) -> ServiceHealth | None:
        """Publish a health report now."""
        return self.health.report()

    # ---- data -------------------------------------------------------------------------------
    def handle(self, t_receipt_ns: int, sample: ImuSample) -> None:
        self._last_input = time.monotonic()
        try:
            est = self.core.process(sample, t_receipt_ns)
        except Exception as exc:  # noqa: BLE001 — one bad sample never stops the service
            self.process_errors += 1
            self.health.error(f"sample seq {sample.seq}: {exc!r}", f"process:{type(exc)}")
            return
        if est is None:
            return
        try:
            self.pub.put(est)
        except Exception as exc:  # noqa: BLE001
            self.publish_errors += 1
            self.health.error(f"publish failed: {exc!r}", f"publish:{type(exc)}")
            return
        self.published += 1
        self.latencies.add(est.latency_s)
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

    def run(self) -> None:
        warm_up(self.cfg.variant, self.cfg.rate_hz, self.cfg.params, self.cfg.use_mag)
        self.sub = self.bus.subscribe(ImuSample, keys.imu(self.cfg.rig), self._on_imu)
        self.health.watch(self.sub)
        self.state = "running"
        self.health.report()
        try:
            while not self.stop_event.is_set():
                try:
                    item = self.queue.get(timeout=0.05)
                except queue.Empty:
                    self.health.tick()
                    continue
                self.handle(*item)
                self.health.tick()
        finally:
            self.sub.close()
            while True:  # what was accepted before the stop is still processed
                try:
                    item = self.queue.get_nowait()
                except queue.Empty:
                    break
                self.handle(*item)
            self.state = "stopped"
            self.health.report(final=True)

    def stop(self) -> None:
        self.stop_event.set()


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
