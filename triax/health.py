"""One health reporter for every service: :class:`ServiceHealth` on
``triax/<rig>/health/<service>`` about once a second.

A service gives :class:`HealthReporter` a function that says its state, its cumulative
counters and the totals its rates come from; the reporter keeps the sequence number and the
clock, turns totals into rates over the report interval, adds what the service's subscriptions
counted (``invalid``, ``foreign``, ``handler_errors``) and the sum of every error counter
(``errors``), keeps the latest error text (logged once per kind), and publishes without ever
raising.

Names every service shares — ``triax status`` and the dashboard read these:

- ``rates_hz["samples"]`` — the service's main throughput (ingest: IMU samples published;
  estimator: estimates; evaluator: estimates received; recorder: messages written; dashboard:
  messages received);
- counters ``received``, ``published`` (samples: a batch counts its samples), ``queued``
  (samples waiting in the service's queue now), ``queued_peak``, ``lag_ms`` (the longest a
  sample waited in that queue over the last interval), ``dropped``, ``invalid`` (payloads
  that failed validation), ``foreign`` (valid messages of another source, refused:
  :mod:`triax.sources`), ``intruders`` (a second producer on an owned key, an unlisted
  variant: refused), ``handovers`` (a key passed to a new producer, its old one gone),
  ``handler_errors``, ``errors`` (the sum of :data:`ERROR_COUNTERS`),
  ``latency_p50_us`` / ``latency_p99_us`` (over the last interval);
- per input stream (``imu``, ``reference``, ``attitude.<variant>`` …, :func:`keys.stream`):
  ``in_<stream>`` (samples taken) and, once its publisher has ended it, ``eos_<stream>`` (the
  ``next_seq`` of the :class:`~triax.schemas.StreamEnd` processed), ``eos_<stream>_taken``
  (the samples taken from that publisher when its end was processed) and
  ``eos_<stream>_source`` (whose end: :func:`source_tag` of its session): :class:`EndAcks`;
- per data stream it published and has ended (:meth:`triax.bus.Publisher.end`):
  ``ended_<stream>`` (the end's ``next_seq``) and ``ended_<stream>_samples`` (its
  ``samples``), from the report's own session — so a service's final report says what its
  consumers must acknowledge (``triax up`` waits for that before it stops the next one);
- states: ``starting``, ``running``, ``waiting`` (no data yet), ``idle`` (none lately),
  ``stalled``, ``no-frames``, ``connecting``, ``disconnected``, ``error``, ``stopped``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from triax.schemas import ServiceHealth, keys
from triax.schemas.base import MAX_COUNT, MAX_NAME_LEN, MAX_TEXT_LEN

SAMPLES = "samples"
LATENCY_P50 = "latency_p50_us"
LATENCY_P99 = "latency_p99_us"
QUEUED = "queued"
LAG_MS = "lag_ms"
ERROR_AGE = "error_age_s"  #: seconds since ``last_error`` was noted (absent: no error)
#: States a service is in while something is wrong; an error noted in one of them is over
#: (cleared) once the service runs again.
TROUBLE_STATES = ("connecting", "disconnected", "error", "stalled", "no-frames", "starting")
IN_PREFIX = "in_"
EOS_PREFIX = "eos_"
EOS_TAKEN_SUFFIX = "_taken"
EOS_SOURCE_SUFFIX = "_source"
ENDED_PREFIX = "ended_"
ENDED_SAMPLES_SUFFIX = "_samples"
#: A source's input counted and skipped as unusable (ingest: bad lines, CRC errors, frames of
#: another system …; the format's own counters say which): not in ``errors`` — a board's
#: banner and header lines are no fault — but shown by ``triax status`` ("bad in").
BAD_INPUT = "bad_input"


def source_tag(session_id: str) -> int:
    """A session id as a counter value (its first 12 hex digits; 0 if it is not hex), so an
    acknowledgement says whose stream end it is."""
    try:
        return int(session_id[:12], 16)
    except ValueError:
        return 0
#: Counters that count something going wrong; ``errors`` is their sum.
ERROR_COUNTERS = frozenset({
    "invalid", "foreign", "intruders", "handler_errors", "dropped", "process_errors",
    "publish_errors",
    "write_errors", "convert_errors", "port_errors", "open_failures", "client_errors",
})
READY_STATES = ("running", "waiting", "idle")  # subscribed and able to take data
_MAX_KINDS = 100  # error kinds remembered for the log-once
_MAX_LATENCIES = 100_000  # latencies kept per interval
_MAX_STREAMS = 64  # input streams acknowledged per service


@dataclass
class HealthFields:
    """What a service reports: its state, counters, and the totals its rates come from."""

    state: str
    counters: dict[str, int] = field(default_factory=dict)
    totals: dict[str, int] = field(default_factory=dict)  #: rate name → cumulative count


class Latencies:
    """Latencies of the current report interval → ``latency_p50_us`` / ``latency_p99_us``."""

    def __init__(self) -> None:
        self._chunks: list[np.ndarray] = []
        self._n = 0

    def add(self, seconds: float) -> None:
        self.extend([seconds])

    def extend(self, seconds) -> None:
        values = np.asarray(seconds, dtype=np.float64).ravel()
        self._chunks.append(values)
        self._n += len(values)
        while self._n - len(self._chunks[0]) > _MAX_LATENCIES:  # keep a bounded sample
            self._n -= len(self._chunks.pop(0))

    def take(self) -> dict[str, int]:
        """The interval's percentiles (0 when empty); starts a new interval."""
        chunks, self._chunks, self._n = self._chunks, [], 0
        if not chunks:
            return {LATENCY_P50: 0, LATENCY_P99: 0}
        p50, p99 = np.percentile(np.concatenate(chunks) * 1e6, [50, 99])
        return {LATENCY_P50: int(p50), LATENCY_P99: int(p99)}


def queue_fields(q) -> dict[str, int]:
    """A service's :class:`~triax.flow.BoundedQueue` as health counters (``queued``,
    ``queued_peak``, ``lag_ms``, ``dropped``, ``blocked``; ``lag_ms`` starts a new interval)."""
    return {QUEUED: q.depth, "queued_peak": q.peak, LAG_MS: int(q.take_lag_s() * 1000),
            "dropped": q.dropped, "blocked": q.blocked, "after_stop": q.after_close}


def ended_counters(ends: dict) -> dict[str, int]:
    """``ended_<stream>`` / ``ended_<stream>_samples`` of the stream ends published (key →
    :class:`~triax.schemas.StreamEnd`)."""
    out: dict[str, int] = {}
    for key, end in list(ends.items()):
        name = keys.stream(key)
        if name is not None:
            out[ENDED_PREFIX + name] = end.next_seq
            out[ENDED_PREFIX + name + ENDED_SAMPLES_SUFFIX] = end.samples
    return _named(out)


def _named(counters: dict[str, int]) -> dict[str, int]:
    """The counters whose names fit a health message (a long stream name drops its own)."""
    return {k: v for k, v in counters.items() if len(k) <= MAX_NAME_LEN}


class EndAcks:
    """A consumer's acknowledgements of stream ends, and its input per stream, as health
    counters (see the module's names). ``watch`` the subscriptions; call :meth:`done` when a
    :class:`~triax.schemas.StreamEnd` has been *processed* (everything before it is), then
    report at once (``report(reliable=True)``)."""

    def __init__(self) -> None:
        self._subs: list = []
        self._done: dict[str, tuple[int, int, int]] = {}  # stream → (next_seq, taken, src)

    def watch(self, *subscriptions) -> None:
        """Subscriptions with a ``taken`` table ((key, session) → samples)."""
        self._subs.extend(subscriptions)

    def done(self, key: str, end, taken: int) -> None:
        name = keys.stream(key)
        if name is not None and (name in self._done or len(self._done) < _MAX_STREAMS):
            self._done[name] = (end.next_seq, taken, source_tag(end.session_id))

    def counters(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for sub in self._subs:
            for (key, _), n in list(getattr(sub, "taken", {}).items()):
                name = keys.stream(key)
                if name is not None:
                    c = IN_PREFIX + name
                    out[c] = out.get(c, 0) + n
        for name, (next_seq, taken, src) in list(self._done.items()):
            out[EOS_PREFIX + name] = next_seq
            out[EOS_PREFIX + name + EOS_TAKEN_SUFFIX] = taken
            out[EOS_PREFIX + name + EOS_SOURCE_SUFFIX] = src
        return _named(out)


class HealthReporter:
    """Publishes one service's health. ``fields()`` is called at each report (from the thread
    that calls :meth:`tick`/:meth:`report`)."""

    def __init__(self, bus, rig: str, service: str, fields: Callable[[], HealthFields], *,
                 period_s: float = 1.0, logger: logging.Logger | None = None,
                 clock: Callable[[], float] = time.monotonic, history: int = 10) -> None:
        self.rig = rig
        self.service = service
        self.period_s = period_s
        self._fields = fields
        self._log = logger or logging.getLogger(f"triax.{service}")
        self._clock = clock
        key = keys.health(rig, service)
        self._pub = bus.publisher(ServiceHealth, key, data=False)  # dropped under congestion
        self._ends: dict = getattr(bus, "ends", {})  # the stream ends this session published
        self._final_pub = bus.publisher(ServiceHealth, key)  # the last word: never dropped
        self._source = bus.source.fields
        self._subs: list = []
        self._seq = 0
        self._t_start = clock()
        self._last_t = self._t_start
        self._last_totals: dict[str, int] = {}
        self._kinds: dict[str, int] = {}
        self._last_foreign: str | None = None
        self._error_at: float | None = None  # when last_error was noted
        self._error_in_trouble = False  # noted while the service was in a TROUBLE_STATE
        self._prev_state: str | None = None
        self._publish_failed = False
        self._lock = threading.Lock()
        self.last_error: str | None = None
        self.history: deque[ServiceHealth] = deque(maxlen=history)

    # ---- inputs ---------------------------------------------------------------------------
    def watch(self, *subscriptions) -> None:
        """Subscriptions whose ``invalid``/``foreign``/``handler_errors`` the reports add up."""
        self._subs.extend(subscriptions)

    def error(self, text: str, kind: str | None = None, *, log: bool = True) -> None:
        """Note an error: it becomes ``last_error``; the first of each kind is logged (unless
        ``log=False``: the caller has said it already)."""
        kind = kind or text
        with self._lock:
            n = self._kinds.get(kind, 0)
            if n or len(self._kinds) < _MAX_KINDS:
                self._kinds[kind] = n + 1
            self._note(text)
        if n == 0 and log:
            self._log.warning("%s", text)

    def _note(self, text: str) -> None:
        self.last_error = text[:MAX_TEXT_LEN]
        self._error_at = self._clock()
        self._error_in_trouble = self._prev_state in TROUBLE_STATES

    def _recover(self, state: str) -> None:
        """An error noted while the service was in trouble (e.g. connecting: the rig refused)
        is cleared once it runs again; any other stays, with its age."""
        if state == "running" and self._prev_state != "running" and self._error_in_trouble:
            self.last_error = None
            self._error_at = None
            self._error_in_trouble = False
        if state in TROUBLE_STATES and self.last_error is not None:
            self._error_in_trouble = True  # the error belongs to this spell of trouble
        self._prev_state = state

    # ---- reports --------------------------------------------------------------------------
    def due(self) -> bool:
        return self._clock() - self._last_t >= self.period_s

    def tick(self) -> ServiceHealth | None:
        """Report if a period has passed since the last report."""
        return self.report() if self.due() else None

    def build(self) -> ServiceHealth:
        """The report now (starts a new rate interval)."""
        f = self._fields()
        now = self._clock()
        dt = now - self._last_t
        rates = {k: (v - self._last_totals.get(k, 0)) / dt if dt > 0 else 0.0
                 for k, v in f.totals.items()}
        counters = dict(f.counters)
        self._add_subscriptions(counters)
        counters.update(ended_counters(self._ends))
        self._recover(f.state)
        if self._error_at is not None and self.last_error is not None:
            counters[ERROR_AGE] = int(now - self._error_at)
        counters["errors"] = sum(v for k, v in counters.items() if k in ERROR_COUNTERS)
        counters = {k: min(max(int(v), 0), MAX_COUNT) for k, v in counters.items()}
        msg = ServiceHealth(
            rig=self.rig, seq=self._seq, t_device_ns=time.monotonic_ns(),
            t_host_ns=time.time_ns(), **self._source, service=self.service, state=f.state,
            uptime_s=max(0.0, now - self._t_start), rates_hz=rates, counters=counters,
            last_error=self.last_error)
        self._seq += 1
        self._last_t = now
        self._last_totals = dict(f.totals)
        self.history.append(msg)
        return msg

    def report(self, *, final: bool = False, reliable: bool = False) -> ServiceHealth | None:
        """Build and publish a report now; never raises (a failure is logged once). Reports
        are dropped under congestion, except a ``final`` one (``stopped``, ``error``) and a
        ``reliable`` one (a stream end acknowledged), which wait for the bus."""
        try:
            msg = self.build()
            (self._final_pub if final or reliable else self._pub).put(msg)
        except Exception as exc:  # noqa: BLE001 — health must never stop a service
            if not self._publish_failed:
                self._log.warning("health report failed: %r", exc)
            self._publish_failed = True
            return None
        return msg

    def run_every_period(self, stop: threading.Event) -> threading.Thread:
        """Report once a period on a thread of its own until ``stop`` is set."""
        def loop() -> None:
            while not stop.wait(self.period_s):
                self.report()

        t = threading.Thread(target=loop, name=f"{self.service}-health", daemon=True)
        t.start()
        return t

    def _add_subscriptions(self, counters: dict[str, int]) -> None:
        if not self._subs:
            return
        for name in ("invalid", "foreign", "intruders", "handovers", "handler_errors"):
            counters.setdefault(name, sum(getattr(s, name, 0) for s in self._subs))
        for s in self._subs:
            guard = getattr(s, "guard", s)  # a subscription's guard, or a guard itself
            text = getattr(guard, "last_foreign", None)
            if text is not None and text != self._last_foreign:
                self._last_foreign = text
                self._note(text)
