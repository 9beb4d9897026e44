"""``triax status``: the running services' health as one table (``--watch`` to follow), and the
health watch ``triax up`` waits on.

The table reads the names every service shares (:mod:`triax.health`): ``rates_hz["samples"]``,
``latency_p50_us`` / ``latency_p99_us``, ``queued``, ``errors``. A service not heard from for
:data:`GONE_S` shows as ``gone``; one service heard from two sessions at once (two processes on
one key) is flagged. Rows are per run and service, so two runs on one bus show as two.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
import time
from dataclasses import dataclass, field

from triax.health import LATENCY_P50, LATENCY_P99, READY_STATES, SAMPLES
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


def format_status(snapshot: dict[tuple[str, str], Seen], now: float | None = None) -> str:
    if not snapshot:
        return "no health messages (is the pipeline running? see triax up)"
    now = time.monotonic() if now is None else now
    runs = {run for run, _ in snapshot}
    header = (f"{'service':24s} {'state':12s} {'samples/s':>9s} {'p50 ms':>7s} {'p99 ms':>7s} "
              f"{'queued':>6s} {'errors':>6s} {'last seen':>9s}")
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
        queued = c.get("queued")
        row = (f"{name:24s} {state:12s} {'—' if rate is None else f'{rate:.1f}':>9s} "
               f"{_ms(c.get(LATENCY_P50)):>7s} {_ms(c.get(LATENCY_P99)):>7s} "
               f"{'—' if queued is None else queued:>6} {c.get('errors', 0):>6d} "
               f"{age:8.1f}s  {msg.last_error or ''}")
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
        f"queue depth, error count and when it was last heard from; silent for {GONE_S:g} s "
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
