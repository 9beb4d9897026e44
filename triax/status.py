"""``triax status``: the running services' health as one table (``--watch`` to follow), and the
health watch ``triax up`` waits on.

The table reads the names every service shares (:mod:`triax.health`): ``rates_hz["samples"]``,
``latency_p50_us`` / ``latency_p99_us``, ``queued`` and ``lag_ms`` (the backlog in a service's
queue and the longest wait in it), ``errors``. :func:`wait_for_ends` reads the stream-end
acknowledgements (``in_<stream>``, ``eos_<stream>…``) for ``triax replay`` and the bench. A
service not heard from for :data:`GONE_S` shows as ``gone``; one service heard from two
sessions at once (two processes on one key) is flagged. Rows are per run and service, so two
runs on one bus show as two.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
import time
from dataclasses import dataclass, field

from triax.health import (
    BAD_INPUT,
    ENDED_PREFIX,
    ENDED_SAMPLES_SUFFIX,
    EOS_PREFIX,
    EOS_SOURCE_SUFFIX,
    EOS_TAKEN_SUFFIX,
    ERROR_AGE,
    IN_PREFIX,
    LAG_MS,
    LATENCY_P50,
    LATENCY_P99,
    QUEUED,
    READY_STATES,
    SAMPLES,
    source_tag,
)
from triax.runner import on_stop_signals

GONE_S = 3.0  #: a service silent this long is shown as gone
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass
class Seen:
    at: float  #: monotonic time of the latest message
    msg: object  #: the latest ServiceHealth
    sessions: dict[str, float] = field(default_factory=dict)  #: session → last heard


class HealthWatch:
    """Collects ServiceHealth messages of one rig (``triax/<rig>/health/*``; ``"*"``: every
    rig), of one run (``run_id``) or of every run (``None``)."""

    def __init__(self, bus, rig: str, run_id: str | None = None):
        from triax.schemas import ServiceHealth, keys

        self.run_id = run_id
        self.opened_at = time.monotonic()
        self.latest: dict[tuple[str, str], Seen] = {}  # (run id, service) → what was seen
        self.rigs: dict[str, str] = {}  # run id → rig
        self._lock = threading.Lock()
        self._sub = bus.subscribe(ServiceHealth, keys.health(rig, "*"), self._on,
                                  all_sources=True)

    def _on(self, msg) -> None:
        if self.run_id is not None and msg.run_id != self.run_id:
            return
        now = time.monotonic()
        with self._lock:
            key = (msg.run_id, msg.service)
            seen = self.latest.get(key)
            if seen is None:
                seen = self.latest[key] = Seen(now, msg)
            seen.at, seen.msg = now, msg
            seen.sessions[msg.session_id] = now
            self.rigs[msg.run_id] = msg.rig

    def ready(self, service: str, max_age_s: float = GONE_S) -> bool:
        now = time.monotonic()
        with self._lock:
            return any(s == service and now - seen.at <= max_age_s
                       and seen.msg.state in READY_STATES
                       for (_, s), seen in self.latest.items())

    def snapshot(self) -> dict[tuple[str, str], Seen]:
        with self._lock:
            return {k: Seen(v.at, v.msg, dict(v.sessions)) for k, v in self.latest.items()}

    def close(self) -> None:
        self._sub.close()


@dataclass
class EndReport:
    """Who acknowledged which stream end (see :func:`wait_for_ends`)."""

    #: consumer → stream → samples it took (None: it has not acknowledged the end)
    taken: dict[str, dict[str, int | None]] = field(default_factory=dict)
    #: stream → samples its publisher sent
    sent: dict[str, int] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return all(n is not None for streams in self.taken.values() for n in streams.values())

    def lost(self) -> dict[tuple[str, str], int | None]:
        """(consumer, stream) → samples it lacks (None: not acknowledged, amount unknown);
        only the pairs that lack something."""
        out: dict[tuple[str, str], int | None] = {}
        for consumer, streams in self.taken.items():
            for stream, n in streams.items():
                if n is None:
                    out[(consumer, stream)] = None
                elif n < self.sent[stream]:
                    out[(consumer, stream)] = self.sent[stream] - n
        return out

    def describe(self) -> str:
        if not self.taken:
            return "no consumer reported taking these streams"
        parts = []
        for consumer, streams in sorted(self.taken.items()):
            got = ", ".join(f"{s} {'—' if n is None else n}" for s, n in sorted(streams.items()))
            parts.append(f"{consumer} ({got})")
        return "; ".join(parts)


@dataclass(frozen=True)
class EndSeen:
    """What a stream end says that its consumers acknowledge: a
    :class:`~triax.schemas.StreamEnd`'s fields, or its publisher's ``ended_`` health."""

    next_seq: int
    samples: int
    session_id: str


def end_report(snapshot: dict, ends: dict[str, object]) -> EndReport:
    """What the consumers in ``snapshot`` (a :meth:`HealthWatch.snapshot`) acknowledged of
    ``ends`` (key → :class:`~triax.schemas.StreamEnd` published)."""
    from triax.schemas import keys

    return stream_report(snapshot, {name: e for k, e in ends.items()
                                    if (name := keys.stream(k)) is not None})


def health_ends(msg) -> dict[str, EndSeen]:
    """The stream ends a service's health says it published (``ended_<stream>``): stream →
    :class:`EndSeen`, of the report's session."""
    c = msg.counters
    out = {}
    for k, v in c.items():
        if k.startswith(ENDED_PREFIX) and not k.endswith(ENDED_SAMPLES_SUFFIX):
            name = k[len(ENDED_PREFIX):]
            out[name] = EndSeen(v, c.get(k + ENDED_SAMPLES_SUFFIX, 0), msg.session_id)
    return out


def stream_report(snapshot: dict, streams: dict[str, object]) -> EndReport:
    """What the consumers in ``snapshot`` acknowledged of the ends of ``streams`` (stream →
    a :class:`~triax.schemas.StreamEnd` or :class:`EndSeen`). A consumer of a stream is a
    service that reports ``in_<stream>``; it has the stream when it reports
    ``eos_<stream>`` = the end's ``next_seq`` from the end's session."""
    report = EndReport(sent={name: end.samples for name, end in streams.items()})
    for (_, service), seen in snapshot.items():
        c = seen.msg.counters
        for name, end in streams.items():
            if IN_PREFIX + name not in c:
                continue
            eos = EOS_PREFIX + name
            mine = (c.get(eos) == end.next_seq
                    and c.get(eos + EOS_SOURCE_SUFFIX) == source_tag(end.session_id))
            report.taken.setdefault(service, {})[name] = \
                c.get(eos + EOS_TAKEN_SUFFIX) if mine else None
    return report


def wait_for_ends(watch: HealthWatch, ends: dict[str, object], timeout_s: float,
                  min_watch_s: float = 1.5, stop=None,
                  consumers: list[str] | None = None) -> EndReport:
    """Wait until every consumer of ``ends`` has acknowledged them, or ``timeout_s``. The
    consumers are known from their health (``in_<stream>``), so the answer counts only once the
    watch has listened for at least ``min_watch_s`` (a report period and a half) and every
    service still alive has reported since the ends were published: a consumer that had not
    yet said it takes a stream — a short replay, a slow consumer — is not overlooked.
    ``consumers``: the services known to take some of these streams; then the answer counts as
    soon as each of them has acknowledged what it takes."""
    start = time.monotonic()
    deadline = start + timeout_s
    while True:
        snap = watch.snapshot()
        report = end_report(snap, ends)
        now = time.monotonic()
        if consumers is not None:  # each has said it takes some of them (and .complete)
            listened = all(c in report.taken for c in consumers)
        else:
            listened = now - watch.opened_at >= min_watch_s and all(
                seen.at >= start or now - seen.at > GONE_S for seen in snap.values())
        if (listened and report.complete) or now >= deadline or \
                (stop is not None and stop()):
            return report
        time.sleep(0.05)


def runs_on(endpoint: str, listen_s: float = 2.0) -> dict[str, str] | None:
    """The runs heard on the bus at ``endpoint`` within ``listen_s`` (run id → rig; ``""``
    for services outside any run), or None when no Zenoh session answers there."""
    from triax.bus import BusSettings, open_bus

    try:
        bus = open_bus(BusSettings(connect=(endpoint,), mode="client",
                                   connect_timeout_s=listen_s))
    except Exception:  # noqa: BLE001 — not a Zenoh endpoint, or gone
        return None
    try:
        watch = HealthWatch(bus, "*")
        time.sleep(listen_s)
        with watch._lock:
            return dict(watch.rigs)
    finally:
        bus.close()


def _ms(us) -> str:
    return f"{us / 1000:.2f}" if isinstance(us, int) and us > 0 else "—"


#: Counters of samples that never arrived (seq gaps, a restarted producer's, a rig's reset).
LOST_COUNTERS = ("lost_samples", "lost_frames", "restart_gaps")


def lost(counters: dict[str, int]) -> int:
    """Samples a service knows it missed."""
    return sum(counters.get(k, 0) for k in LOST_COUNTERS)


def last_error(msg, heard_s_ago: float = 0.0) -> str:
    """The service's last error with its age (``error_age_s``: how long before that report)."""
    if not msg.last_error:
        return ""
    age = msg.counters.get(ERROR_AGE)
    return msg.last_error if age is None else f"{msg.last_error} ({age + heard_s_ago:.0f} s ago)"


def format_status(snapshot: dict[tuple[str, str], Seen], now: float | None = None) -> str:
    if not snapshot:
        return "no health messages (is the pipeline running? see triax up)"
    now = time.monotonic() if now is None else now
    runs = {run for run, _ in snapshot}
    header = (f"{'service':24s} {'state':12s} {'samples/s':>9s} {'p50 ms':>7s} {'p99 ms':>7s} "
              f"{'queued':>6s} {'errors':>6s} {'bad in':>6s} {'lost':>6s} {'intruders':>9s} "
              f"{'lag ms':>6s} {'last seen':>9s}")
    if len(runs) > 1:
        header = f"{'run':28s} " + header
    rows = [header + "  last error"]
    for (run, name), seen in sorted(snapshot.items()):
        msg = seen.msg
        age = now - seen.at
        state = "gone" if age > GONE_S else msg.state
        live = sum(1 for t in seen.sessions.values() if now - t <= GONE_S)
        if live > 1:
            state += f" ×{live}"  # two processes report as this service
        rate = msg.rates_hz.get(SAMPLES)
        c = msg.counters
        queued = c.get(QUEUED)
        lag = c.get(LAG_MS)
        bad = c.get(BAD_INPUT)
        row = (f"{name:24s} {state:12s} {'—' if rate is None else f'{rate:.1f}':>9s} "
               f"{_ms(c.get(LATENCY_P50)):>7s} {_ms(c.get(LATENCY_P99)):>7s} "
               f"{'—' if queued is None else queued:>6} {c.get('errors', 0):>6d} "
               f"{'—' if bad is None else bad:>6} {lost(c):>6d} {c.get('intruders', 0):>9d} "
               f"{'—' if lag is None else lag:>6} {age:8.1f}s  {last_error(msg, age)}")
        rows.append((f"{run or '(no run)':28s} " if len(runs) > 1 else "") + row)
    return "\n".join(rows)


def cmd_status(args: argparse.Namespace) -> int:
    from triax.bus import BusSettings, open_bus

    settings = BusSettings.from_args(args)
    if not settings.explicit:
        settings = BusSettings(connect=(DEFAULT_ENDPOINT,), mode="client",
                               run_id=settings.run_id)
    timeout = args.timeout if args.timeout is not None else (3.0 if args.check else 1.5)
    settings = dataclasses.replace(settings, connect_timeout_s=timeout)
    stop = threading.Event()
    on_stop_signals(stop.set)
    with open_bus(settings) as bus:
        watch = HealthWatch(bus, args.rig, settings.run_id or None)
        try:
            if args.check:
                deadline = time.monotonic() + timeout
                while time.monotonic() < deadline and not stop.is_set():
                    if watch.ready(args.check):
                        return 0
                    stop.wait(0.1)
                return 1
            if not args.watch:
                stop.wait(timeout)
                snap = watch.snapshot()
                print(format_status(snap))
                return 0 if snap else 1
            while not stop.wait(1.0):
                text = format_status(watch.snapshot())
                if sys.stdout.isatty():
                    sys.stdout.write("\x1b[H\x1b[2J")
                print(text, flush=True)
            return 0
        finally:
            watch.close()


def register(sub) -> None:
    from triax.bus import add_bus_arguments

    status = sub.add_parser(
        "status", help="the running services' health: one table, or --watch",
        description="Listen to triax/<rig>/health/* for --timeout seconds, print one table and "
        "exit (1 if no service was heard): per service its state, samples/s, latency p50/p99, "
        "queue depth (samples), error count, the input it counted and skipped as unusable (bad "
        "in: ingest's bad lines, CRC errors, frames of another system …), the longest wait in "
        "the queue (lag ms) and when "
        f"it was last heard from; silent for {GONE_S:g} s "
        "means gone. --watch refreshes the table every second until Ctrl-C. Without --run-id "
        "every run on the bus is shown; without bus flags it connects to "
        f"{DEFAULT_ENDPOINT} (triax up's default).",
    )
    status.add_argument("--rig", default="rig1", help="rig id ('*': every rig)")
    status.add_argument("--watch", action="store_true", help="follow: a new table every second")
    status.add_argument("--check", metavar="SERVICE",
                        help="exit 0 if SERVICE reports running within --timeout s, else 1 "
                        "(container health checks)")
    status.add_argument("--timeout", type=float, default=None,
                        help="seconds to listen (and to wait for the bus) before answering "
                        "(default 1.5; 3 with --check)")
    add_bus_arguments(status)
    status.set_defaults(func=cmd_status)
