"""The dashboard server: bus messages → decimated display events → browsers over SSE.

- :class:`DashboardCore` is pure (messages in, display events out; no bus, no sockets). It
  shows the evaluator's error stream (``triax/<rig>/error/<variant>``: the pairs it scored,
  thinned; nothing is paired again here), decimated to ``rate_hz`` by host receive time per
  variant and for the reference (the estimate as scored, its reference and their Z-Y-X Euler
  error — the evaluator's), keeps the last ``history_s`` of shown points, the latest
  statistics per variant and the latest health per service, and hands a snapshot of all that
  to a page that connects. A variant with no error stream (no reference on the bus: a user's
  own IMU, the board's filter) is shown from its estimates instead, decimated the same way,
  without an error; once its error stream flows, its estimates are only counted. The unscored
  variants' estimates also go to :class:`.consensus.Consensus`: paired by ``input_seq``, each
  variant against the consensus of the others (agreement, not accuracy), which the page shows
  in place of the RMS table while nothing is scored.
- :class:`ClientQueue` is one page's bounded queue of encoded events: when a page falls behind,
  the oldest events are dropped (and counted) — display data only; what the bus carries is
  never dropped (the subscriptions' callbacks only append and return).
- :class:`DashboardApp` ties the core to the clients (one lock, so a page's snapshot and its
  first queued event never overlap or leave a gap); :func:`make_http_server` serves the page,
  ``/events`` (Server-Sent Events) and ``/api/snapshot`` (JSON) from the standard library's
  ``ThreadingHTTPServer``.
- :class:`DashboardService` (:class:`triax.flow.Service`) subscribes on the bus to the
  thinned streams a page draws (the error stream, statistics, filter states, health, magcal)
  and to the
  estimates, which it draws only for variants nobody scores — messages of one source per key only
  (:mod:`triax.sources`: another run's are refused and counted in ``foreign``, shown in its
  health and in the ``status`` event) — and publishes the dashboard's own health
  (:mod:`triax.health`) about once a second.

Event stream (``GET /events``): ``event: <name>`` / ``data: <json>`` pairs, names ``snapshot``
(first, the state so far), ``att`` (one variant's attitude), ``ref`` (the reference), ``stats``
(EvaluationStats), ``claim`` (the σ of tilt and heading a Kalman variant's covariance claims,
from its FilterState), ``health`` (ServiceHealth, with its ``problems``: the nonzero counters of
something going wrong, :data:`PROBLEM`), ``magcal`` (ingest's magnetometer calibration),
``consensus`` (the unscored variants' agreement, at most every :data:`CONSENSUS_PERIOD_S`),
``forget`` (a variant or service dropped to keep the page bounded), ``status`` (the dashboard,
once a second with this page's drop count); a ``: ping`` comment when idle. Angles in the
events are degrees.

The bus may be hostile, so what the core keeps is bounded: at most ``max_variants`` variants
and ``max_services`` services — a new name beyond them evicts the one silent longest (counted:
``evicted_variants``, ``evicted_services``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import mimetypes
import re
import socket
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import urlsplit

from triax.schemas import (
    MAX_BATCH,
    AttitudeError,
    AttitudeEstimate,
    EvaluationStats,
    FilterStateSample,
    MagCalibrationState,
    ServiceHealth,
    keys,
)
from triax.schemas.codec import Columns

from triax.flow import Service
from triax.health import SAMPLES, HealthFields

from .consensus import Consensus

log = logging.getLogger("triax.dashboard")
SERVICE = "dashboard"
STATIC_DIR = Path(__file__).resolve().parent / "static"
_DEG = 180.0 / math.pi
#: A variant whose error stream was heard this recently is shown from it, not its estimates.
SCORED_HOLD_S = 2.0
#: How often the agreement table of unscored variants (``consensus`` event) goes to the pages.
CONSENSUS_PERIOD_S = 0.5
#: Counters that count something going wrong — errors, losses, gaps, doubts about the data:
#: the page shows them when nonzero. (Totals that grow on a healthy run, such as the
#: evaluator's ``refs_retired``, must not match.)
PROBLEM = re.compile(r"err|fail|invalid|drop|lost|gap|missing|expired|crc|bad|nonfinite|"
                     r"truncat|reconnect|mismatch|skipped|backwards|reset|stale|alarm|foreign",
                     re.IGNORECASE)


#: Totals of the ``error`` streams' messages (the evaluator's scored pairs, triax/<rig>/error/
#: <variant>) as services count every stream they take, end, write or publish: they grow on a
#: healthy run, and only their stream's name looks like a problem.
ERROR_STREAM_TOTAL = re.compile(r"^(in|eos|written|published)_error(\.|$)|^errors_out$")


def problems(counters: dict[str, int]) -> dict[str, int]:
    """The nonzero problem counters (:data:`PROBLEM`) of a health report."""
    return {k: v for k, v in counters.items()
            if v and PROBLEM.search(k) and not ERROR_STREAM_TOTAL.search(k)}


@dataclass(frozen=True)
class DashboardConfig:
    rig: str = "rig1"
    host: str = "127.0.0.1"
    port: int = 8080
    rate_hz: float = 25.0  # attitude updates per stream sent to the page
    history_s: float = 30.0  # span of the time plots
    queue_len: int = 2000  # events per page before the oldest are dropped
    health_period_s: float = 1.0
    health_silent_s: float = 3.0  # the page marks a service silent after this long
    run_id: str = ""  # the run shown ("" outside a run)
    allowed_hosts: tuple[str, ...] = ()  # Host header names besides loopback ("*": any)
    idle_timeout_s: float = 10.0  # a connection silent (or not reading) this long is closed
    request_timeout_s: float = 10.0  # the request line and headers must arrive within this
    max_connections: int = 256  # open connections (pages included) before new ones get 503
    max_per_client: int = 16  # open connections of one address before its new ones get 503
    queue_samples: int = 8192  # bus samples waiting for the display before more are dropped
    max_variants: int = 32  # variants kept (streams, statistics); beyond: the longest silent goes
    max_services: int = 64  # services kept in the health table, likewise
    consensus_window_s: float = 10.0  # unscored variants' agreement: RMS over this (device) time


def _num(x: float, nd: int) -> float | None:
    """Rounded for display; JSON has no NaN/inf, so those become null."""
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def _round3(v) -> list[float | None]:
    return [_num(float(a), 3) for a in v]


def _rms_dict(rms) -> dict | None:
    if rms is None:
        return None
    return {k: _num(v, 3) for k, v in rms.model_dump().items()}


Event = tuple[str, dict]


class _Stream:
    """One attitude stream's decimation state and shown history."""

    def __init__(self, maxlen: int) -> None:
        self.last_emit = -math.inf
        self.received = 0
        self.shown = 0
        self.history: deque[dict] = deque(maxlen=maxlen)

    def keep(self, point: dict, history_s: float) -> None:
        if self.history and point["t"] is not None and self.history[-1]["t"] is not None \
                and point["t"] < self.history[-1]["t"] - 1.0:
            self.history.clear()  # the device clock went back (rig restarted)
        self.history.append(point)
        while self.history and point["t"] is not None and self.history[0]["t"] is not None \
                and self.history[0]["t"] < point["t"] - history_s:
            self.history.popleft()


class DashboardCore:
    """Bus messages → display events. Not thread-safe: call under one lock."""

    def __init__(self, config: DashboardConfig,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = config
        self.clock = clock
        self._period = 1.0 / config.rate_hz if config.rate_hz > 0 else 0.0
        self._maxlen = int(config.rate_hz * config.history_s * 1.5) + 16
        self.streams: dict[str, _Stream] = {}
        self.reference = _Stream(self._maxlen)
        self.stats: dict[str, dict] = {}
        self.claims: dict[str, dict] = {}  # variant → the σ its covariance claims
        self.health: dict[str, dict] = {}
        self._health_seen: OrderedDict[str, float] = OrderedDict()  # oldest-silent first
        self._variant_seen: OrderedDict[str, float] = OrderedDict()
        self.magcal: dict | None = None
        self.counts = {"attitude": 0, "reference": 0, "stats": 0, "claim": 0, "health": 0,
                       "magcal": 0}
        self.evicted = {"variants": 0, "services": 0}
        self.outbox: list[Event] = []  # events besides the one returned (evictions)
        self._scored: dict[str, float] = {}  # variant → when its error stream was last heard
        # the unscored variants, each against the consensus of the others (no reference)
        self.consensus = Consensus(config.consensus_window_s, hold_s=SCORED_HOLD_S,
                                   max_variants=config.max_variants, clock=clock)
        self._consensus_emit = -math.inf
        self._consensus_sent: dict | None = None

    def _seen(self, table: OrderedDict, name: str, limit: int, kind: str) -> None:
        """``name`` was heard from now; beyond ``limit`` names the longest silent is dropped."""
        table[name] = self.clock()
        table.move_to_end(name)
        while len(table) > limit:
            old, _ = table.popitem(last=False)
            self.evicted[kind] += 1
            if kind == "variants":
                self.streams.pop(old, None)
                self.stats.pop(old, None)
                self.claims.pop(old, None)
                self.consensus.forget(old)
                self.outbox.append(("forget", {"variant": old}))
            else:
                self.health.pop(old, None)
                self.outbox.append(("forget", {"service": old}))

    # ---- inputs --------------------------------------------------------------------------
    def _due(self, stream: _Stream) -> bool:
        now = self.clock()
        if now - stream.last_emit < self._period:
            return False
        stream.last_emit = now
        return True

    def on_errors(self, batch) -> list[Event]:
        """A batch of one variant's error stream (columns): its last pair's reference is shown
        when the reference is due, the pair when the variant is due; the others only count
        (``attitude`` and ``reference``: per error sample, each carries both)."""
        n = len(batch)
        variant = batch.variant
        self.counts["attitude"] += n
        self._seen(self._variant_seen, variant, self.cfg.max_variants, "variants")
        if variant in self.consensus.variants:
            self.consensus.forget(variant)  # scored against the reference from now on
            self._consensus_sent = self.consensus.report() or {"variants": {}}
            self.outbox.append(("consensus", self._consensus_sent))
        self._scored[variant] = self.clock()
        if len(self._scored) > self.cfg.max_variants:
            self._scored.pop(next(iter(self._scored)))
        stream = self.streams.get(variant)
        if stream is None:
            stream = self.streams[variant] = _Stream(self._maxlen)
        stream.received += n
        self.reference.received += n
        self.counts["reference"] += n
        i = n - 1
        t = _num(int(batch.t_device_ns[i]) * 1e-9, 4)
        events: list[Event] = []
        if self._due(self.reference):
            point = {"t": t, "q": [_num(float(v), 5) for v in batch.ref_quat_wxyz[i]],
                     "e": _round3(batch.ref_euler_deg[i])}
            self.reference.shown += 1
            self.reference.keep(point, self.cfg.history_s)
            events.append(("ref", point))
        if self._due(stream):
            point = {"v": variant, "t": t,
                     "q": [_num(float(v), 5) for v in batch.quat_wxyz[i]],
                     "e": _round3(batch.euler_deg[i]), "err": _round3(batch.error_deg[i]),
                     "total": _num(float(batch.total_deg[i]), 3)}
            stream.shown += 1
            stream.keep(point, self.cfg.history_s)
            events.append(("att", point))
        return events

    def on_estimates(self, batch) -> list[Event]:
        """A batch of one variant's estimates (columns): shown (its last sample, when due, with
        no error) only while the variant has no error stream — nothing scores it; otherwise
        the error stream shows it and this is not counted twice. Unscored estimates also go to
        :attr:`consensus` (paired with the other unscored variants' by ``input_seq``), whose
        table is sent as a ``consensus`` event every :data:`CONSENSUS_PERIOD_S`."""
        variant = batch.variant
        heard = self._scored.get(variant)
        if heard is not None and self.clock() - heard < SCORED_HOLD_S:
            return []
        n = len(batch)
        self.counts["attitude"] += n
        self._seen(self._variant_seen, variant, self.cfg.max_variants, "variants")
        stream = self.streams.get(variant)
        if stream is None:
            stream = self.streams[variant] = _Stream(self._maxlen)
        stream.received += n
        self.consensus.add(variant, batch.input_seq, batch.input_t_device_ns, batch.quat_wxyz)
        events: list[Event] = []
        if self._due(stream):
            i = n - 1
            point = {"v": variant, "t": _num(int(batch.input_t_device_ns[i]) * 1e-9, 4),
                     "q": [_num(float(v), 5) for v in batch.quat_wxyz[i]],
                     "e": [_num(math.degrees(float(v)), 3) for v in batch.euler_rad[i]],
                     "err": None, "total": None}
            stream.shown += 1
            stream.keep(point, self.cfg.history_s)
            events.append(("att", point))
        events += self.tick()
        return events

    def tick(self) -> list[Event]:
        """The agreement table (``consensus``) when :data:`CONSENSUS_PERIOD_S` has passed
        since the last and it changed — also with no estimate arriving (the last input_seqs
        are scored once they waited; the service calls this between drains)."""
        now = self.clock()
        if now - self._consensus_emit < CONSENSUS_PERIOD_S:
            return []
        self._consensus_emit = now
        report = self.consensus.report()
        if report is None or report == self._consensus_sent:
            return []
        self._consensus_sent = report
        return [("consensus", report)]

    def on_stats(self, msg: EvaluationStats) -> Event:
        self.counts["stats"] += 1
        self._seen(self._variant_seen, msg.variant, self.cfg.max_variants, "variants")
        data = {"v": msg.variant, "decl": _num(msg.declination_deg, 3),
                "run": _rms_dict(msg.run), "window": _rms_dict(msg.window),
                "window_s": _num(msg.window_s, 3), "n_run": msg.n_run,
                "n_window": msg.n_window, "n_missing": msg.n_missing, "seq": msg.seq}
        self.stats[msg.variant] = data
        return "stats", data

    def on_filter_state(self, msg: FilterStateSample) -> Event:
        """What the variant's covariance claims about its error (1 σ, degrees; None without a
        claim: no covariance, not running yet, or no magnetometer for the heading), to set
        beside the RMS it reaches — or, with no reference, the only accuracy figure there is."""
        self.counts["claim"] += 1
        self._seen(self._variant_seen, msg.variant, self.cfg.max_variants, "variants")

        def deg(std_rad: float | None) -> float | None:
            return None if std_rad is None else _num(std_rad * _DEG, 3)
        data = {"v": msg.variant, "phase": msg.phase, "tilt_deg": deg(msg.tilt_std_rad),
                "heading_deg": deg(msg.heading_std_rad), "seq": msg.seq}
        self.claims[msg.variant] = data
        return "claim", data

    def on_health(self, msg: ServiceHealth) -> Event:
        self.counts["health"] += 1
        data = {"service": msg.service, "state": msg.state,
                "rates_hz": {k: _num(v, 2) for k, v in msg.rates_hz.items()},
                "counters": dict(msg.counters), "problems": problems(msg.counters),
                "last_error": msg.last_error,
                "uptime_s": _num(msg.uptime_s, 1), "seq": msg.seq, "age_s": 0.0}
        self.health[msg.service] = data
        self._seen(self._health_seen, msg.service, self.cfg.max_services, "services")
        return "health", data

    def on_magcal(self, msg: MagCalibrationState) -> Event:
        self.counts["magcal"] += 1
        mg = 1e3
        data = {"mode": msg.mode, "state": msg.state,
                "coverage_pct": _num(100 * msg.coverage, 1),
                "min_coverage_pct": _num(100 * msg.min_coverage, 1), "n_points": msg.n_points,
                "fits": msg.fits, "refusals": msg.refusals, "disturbed": msg.disturbed,
                "last_refusal": msg.last_refusal, "applied_from_seq": msg.applied_from_seq,
                "field_gauss": None if msg.field_gauss is None else _num(msg.field_gauss, 4),
                "residual_mgauss": None if msg.rms_residual_gauss is None
                else _num(msg.rms_residual_gauss * mg, 2),
                "offset_mgauss": None if msg.offset_gauss is None
                else [_num(v * mg, 1) for v in msg.offset_gauss]}
        self.magcal = data
        return "magcal", data

    # ---- outputs -------------------------------------------------------------------------
    def config_dict(self) -> dict:
        c = asdict(self.cfg)
        return {"rig": c["rig"], "run_id": c["run_id"], "rate_hz": c["rate_hz"],
                "history_s": c["history_s"],
                "queue_len": c["queue_len"], "health_silent_s": c["health_silent_s"]}

    def snapshot(self) -> dict:
        now = self.clock()
        health = {s: {**d, "age_s": round(now - self._health_seen[s], 2)}
                  for s, d in self.health.items()}
        return {"config": self.config_dict(),
                "variants": sorted(self.streams),
                "attitude": {v: list(s.history) for v, s in self.streams.items()},
                "reference": list(self.reference.history),
                "stats": dict(self.stats), "claims": dict(self.claims), "health": health,
                "magcal": self.magcal,
                "consensus": self.consensus.report(),
                "counts": dict(self.counts), "evicted": dict(self.evicted)}

    def rates_counters(self) -> dict[str, int]:
        out = {f"received_{k}": v for k, v in self.counts.items()}
        out["variants"] = len(self.streams)
        out["evicted_variants"] = self.evicted["variants"]
        out["evicted_services"] = self.evicted["services"]
        out["shown_attitude"] = sum(s.shown for s in self.streams.values())
        out["shown_reference"] = self.reference.shown
        return out


def encode_event(name: str, data: dict) -> bytes:
    """One Server-Sent Event (``data`` is one line of compact JSON)."""
    return b"event: " + name.encode() + b"\ndata: " + \
        json.dumps(data, separators=(",", ":"), allow_nan=False).encode() + b"\n\n"


class ClientQueue:
    """A page's bounded queue of encoded events; full → the oldest is dropped and counted."""

    def __init__(self, maxlen: int) -> None:
        self.maxlen = max(1, maxlen)
        self.dropped = 0
        self.sent = 0
        self._q: deque[bytes] = deque()
        self._cond = threading.Condition()
        self.closed = False

    def put(self, item: bytes) -> None:
        with self._cond:
            if len(self._q) >= self.maxlen:
                self._q.popleft()
                self.dropped += 1
            self._q.append(item)
            self._cond.notify()

    def get_all(self, timeout: float) -> list[bytes]:
        """Everything queued; waits up to ``timeout`` when empty (then returns [])."""
        with self._cond:
            if not self._q and not self.closed:
                self._cond.wait(timeout)
            items = list(self._q)
            self._q.clear()
            return items

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        return len(self._q)


class DashboardApp:
    """The core plus the connected pages, behind one lock. Thread-safe; no bus."""

    def __init__(self, config: DashboardConfig,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = config
        self.core = DashboardCore(config, clock)
        self.lock = threading.Lock()
        self.clients: set[ClientQueue] = set()
        self.stop_event = threading.Event()
        self.counters = {"clients_total": 0, "client_errors": 0, "dropped_display_events": 0}
        self.http_counters: dict[str, int] = {}  # the HTTP server's (make_http_server)
        self.extra_status: Callable[[], dict] = dict  # the service adds bus counters

    def _publish(self, event: Event | None) -> None:
        if event is None:
            return
        data = encode_event(*event)
        for q in self.clients:
            q.put(data)

    def _publish_outbox(self) -> None:
        out, self.core.outbox = self.core.outbox, []
        for event in out:
            self._publish(event)

    def handle(self, message) -> None:
        """Any of the displayed message kinds: error-stream columns, statistics, filter states,
        health, magcal."""
        with self.lock:
            if isinstance(message, Columns) and message.sample is AttitudeError:
                for event in self.core.on_errors(message):
                    self._publish(event)
            elif isinstance(message, Columns) and message.sample is AttitudeEstimate:
                for event in self.core.on_estimates(message):
                    self._publish(event)
            elif isinstance(message, EvaluationStats):
                self._publish(self.core.on_stats(message))
            elif isinstance(message, FilterStateSample):
                self._publish(self.core.on_filter_state(message))
            elif isinstance(message, ServiceHealth):
                self._publish(self.core.on_health(message))
            elif isinstance(message, MagCalibrationState):
                self._publish(self.core.on_magcal(message))
            else:
                raise TypeError(f"dashboard does not show {type(message).__name__}")
            self._publish_outbox()

    def tick(self) -> None:
        """Between bus messages: what the core sends by time (the agreement table)."""
        with self.lock:
            for event in self.core.tick():
                self._publish(event)

    def connect(self) -> tuple[bytes, ClientQueue]:
        q = ClientQueue(self.cfg.queue_len)
        with self.lock:
            snap = encode_event("snapshot", self.core.snapshot())
            self.clients.add(q)
            self.counters["clients_total"] += 1
        return snap, q

    def disconnect(self, q: ClientQueue) -> None:
        with self.lock:
            self.clients.discard(q)
            self.counters["dropped_display_events"] += q.dropped
        q.close()

    def status(self, q: ClientQueue | None = None) -> dict:
        with self.lock:
            counts = dict(self.core.counts)
            n = len(self.clients)
            dropped_now = sum(c.dropped for c in self.clients)
        out = {"clients": n, "received": counts, "server_time": round(time.time(), 3),
               "dropped_all": self.counters["dropped_display_events"] + dropped_now}
        if q is not None:
            out["dropped"] = q.dropped
        out["http"] = dict(self.http_counters)
        out.update(self.extra_status())
        return out

    def stop(self) -> None:
        self.stop_event.set()
        with self.lock:
            clients = list(self.clients)
        for q in clients:
            q.close()


# ---- HTTP ---------------------------------------------------------------------------------
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


def host_name(header: str) -> str:
    """The name of a Host header (``[::1]:8080`` → ``::1``, ``LocalHost.:80`` → ``localhost``)."""
    h = header.strip().lower()
    if h.startswith("["):
        return h[1:h.find("]")] if "]" in h else h
    return h.rsplit(":", 1)[0].rstrip(".") if h.count(":") == 1 else h.rstrip(".")


def allowed_host_names(bind: str, extra: tuple[str, ...] = ()) -> frozenset[str]:
    """Host names the server answers to: loopback, the address it is bound to (unless that is
    every address), and ``extra``. A page that reached it under any other name came through
    DNS rebinding (or a proxy nobody configured): refused."""
    names = {*LOOPBACK_NAMES, *(host_name(x) for x in extra)}
    if bind not in ("", "0.0.0.0", "::"):
        names.add(host_name(bind))
    return frozenset(names)


def _is_allowed(name: str, allowed: frozenset[str]) -> bool:
    return "*" in allowed or name in allowed or name.endswith(".localhost") \
        or name.startswith("127.") and name.replace(".", "").isdigit()


def _static_files() -> dict[str, Path]:
    return {p.name: p for p in STATIC_DIR.iterdir() if p.is_file()} if STATIC_DIR.is_dir() \
        else {}


class _Handler(BaseHTTPRequestHandler):
    server_version = "triax-dashboard"
    app: DashboardApp  # set on the subclass made by make_http_server
    files: dict[str, Path]
    allowed: frozenset[str] = frozenset(LOOPBACK_NAMES)
    timeout = 10.0  # socket timeout of every read and write: an idle or stuck peer is closed

    def log_message(self, fmt: str, *args) -> None:
        log.debug("%s " + fmt, self.address_string(), *args)

    def parse_request(self) -> bool:
        ok = super().parse_request()
        self.server.request_read(self.connection)  # the request line and headers are in
        return ok

    def _host_ok(self) -> bool:
        host = self.headers.get("Host")
        if host is None or _is_allowed(host_name(host), self.allowed):
            return True
        self.server.count("rejected_hosts")
        self._send(403, b"host not allowed: open the dashboard as http://127.0.0.1:<port>/, or "
                   b"start it with --allow-host NAME\n", "text/plain; charset=utf-8")
        return False

    def _send(self, code: int, body: bytes, ctype: str) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-cache")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def do_HEAD(self) -> None:  # noqa: N802 — http.server's naming
        self.do_GET()

    def do_GET(self) -> None:  # noqa: N802
        path = urlsplit(self.path).path
        try:
            if not self._host_ok():
                return
            if path in ("/", "/index.html"):
                self._file("index.html")
            elif path.startswith("/static/"):
                self._file(path[len("/static/"):])
            elif path == "/events":
                self._events()
            elif path == "/api/snapshot":
                with self.app.lock:
                    snap = self.app.core.snapshot()
                snap["status"] = self.app.status()
                self._send(200, json.dumps(snap, allow_nan=False).encode(),
                           "application/json")
            elif path == "/favicon.ico":
                self._send(204, b"", "image/x-icon")
            else:
                self._send(404, b"not found\n", "text/plain; charset=utf-8")
        except (BrokenPipeError, ConnectionResetError, ConnectionAbortedError):
            pass  # the page went away mid-response

    def _file(self, name: str) -> None:
        p = self.files.get(name)  # only the files that are there: no paths, no '..'
        if p is None:
            self._send(404, b"not found\n", "text/plain; charset=utf-8")
            return
        ctype = mimetypes.guess_type(name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype.endswith("javascript"):
            ctype += "; charset=utf-8"
        self._send(200, p.read_bytes(), ctype)

    def _events(self) -> None:
        app = self.app
        snap, q = app.connect()
        try:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream; charset=utf-8")
            self.send_header("Cache-Control", "no-cache")
            self.send_header("X-Accel-Buffering", "no")
            self.end_headers()
            self.wfile.write(b"retry: 1000\n\n" + snap)
            self.wfile.flush()
            last_status = 0.0
            while not app.stop_event.is_set():
                items = q.get_all(timeout=0.5)
                now = time.monotonic()
                if now - last_status >= 1.0:
                    items.append(encode_event("status", app.status(q)))
                    last_status = now
                self.wfile.write(b"".join(items) if items else b": ping\n\n")
                self.wfile.flush()
                q.sent += len(items)
        except (BrokenPipeError, ConnectionResetError, ConnectionAbortedError, TimeoutError):
            pass  # the page closed: that is all
        except OSError as exc:
            app.counters["client_errors"] += 1
            log.debug("event stream ended: %s", exc)
        finally:
            app.disconnect(q)


#: What a connection beyond the limits gets at once, before it is closed.
BUSY = (b"HTTP/1.1 503 Service Unavailable\r\nRetry-After: 1\r\nConnection: close\r\n"
        b"Content-Type: text/plain\r\nContent-Length: 31\r\n\r\ntoo many connections; retry 1 s\n")


class DashboardHTTPServer(ThreadingHTTPServer):
    """One thread per connection, at most ``max_connections`` of them and ``max_per_client``
    of one address (so that one client holding hundreds of connections open cannot lock the
    others out); a connection beyond either limit is answered 503 at once and closed. A
    connection that has not sent its request line and headers ``request_timeout_s`` after it
    opened is closed (a byte now and then does not keep it: that is the deadline the handler's
    socket timeout cannot give). The listen backlog holds a burst of connections instead of
    dropping them (socketserver's default of 5 left clients waiting for SYN retries)."""

    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 512

    def __init__(self, address, handler, *, max_connections: int = 256,
                 max_per_client: int = 16, request_timeout_s: float = 10.0) -> None:
        self.max_connections = max_connections
        self.max_per_client = max_per_client
        self.request_timeout_s = request_timeout_s
        self._lock = threading.Lock()
        self._open: set = set()
        self._per_client: dict[str, int] = {}
        self._client_of: dict = {}  # connection → its address
        self._reading: dict = {}  # connection → deadline for its request
        self.counters = {"rejected_connections": 0, "timed_out_requests": 0,
                         "rejected_hosts": 0}
        super().__init__(address, handler)

    def count(self, name: str) -> None:
        with self._lock:
            self.counters[name] += 1

    def process_request(self, request, client_address) -> None:
        addr = client_address[0] if isinstance(client_address, tuple) else str(client_address)
        with self._lock:
            full = len(self._open) >= self.max_connections \
                or self._per_client.get(addr, 0) >= self.max_per_client
            if full:
                self.counters["rejected_connections"] += 1
            else:
                self._open.add(request)
                self._per_client[addr] = self._per_client.get(addr, 0) + 1
                self._client_of[request] = addr
                self._reading[request] = time.monotonic() + self.request_timeout_s
        if full:
            _refuse(request)
            return
        super().process_request(request, client_address)

    def request_read(self, request) -> None:
        with self._lock:
            self._reading.pop(request, None)

    def shutdown_request(self, request) -> None:
        with self._lock:
            self._open.discard(request)
            self._reading.pop(request, None)
            addr = self._client_of.pop(request, None)
            if addr is not None:
                n = self._per_client.get(addr, 1) - 1
                if n > 0:
                    self._per_client[addr] = n
                else:
                    self._per_client.pop(addr, None)
        super().shutdown_request(request)

    def service_actions(self) -> None:  # serve_forever calls this every poll (0.5 s)
        now = time.monotonic()
        with self._lock:
            late = [r for r, deadline in self._reading.items() if deadline < now]
            for r in late:
                del self._reading[r]
            self.counters["timed_out_requests"] += len(late)
        for r in late:
            with contextlib.suppress(OSError):
                r.shutdown(socket.SHUT_RDWR)  # its handler's read returns; the thread ends

    def handle_error(self, request, client_address) -> None:
        log.debug("request from %s failed", client_address, exc_info=True)


def _refuse(request) -> None:
    """503 without waiting for the request (the peer may never send one), then close."""
    with contextlib.suppress(OSError):
        request.setblocking(False)
        request.send(BUSY)
        request.shutdown(socket.SHUT_WR)
    with contextlib.suppress(OSError):
        request.close()


def make_http_server(app: DashboardApp, host: str, port: int) -> DashboardHTTPServer:
    """Bind (port 0: any free port; ``server.server_address`` tells which)."""
    cfg = app.cfg
    handler = type("DashboardHandler", (_Handler,), {
        "app": app, "files": _static_files(), "timeout": cfg.idle_timeout_s,
        "allowed": allowed_host_names(host, cfg.allowed_hosts)})
    server = DashboardHTTPServer((host, port), handler, max_connections=cfg.max_connections,
                                 max_per_client=cfg.max_per_client,
                                 request_timeout_s=cfg.request_timeout_s)
    app.http_counters = server.counters
    return server


# ---- the service --------------------------------------------------------------------------
class DashboardService(Service):
    """Bus subscriptions → :class:`DashboardApp` → HTTP (:class:`triax.flow.Service`: a
    bounded queue that drops and counts what does not fit — display only). ``bus``: a
    :class:`triax.bus.Bus`."""

    name = SERVICE
    batch_samples = MAX_BATCH

    def __init__(self, config: DashboardConfig, bus) -> None:
        super().__init__(bus, config.rig, queue_samples=config.queue_samples, block=False,
                         health_period_s=config.health_period_s, logger=log)
        self.cfg = config
        self.app = DashboardApp(config)
        self.app.extra_status = self._bus_status
        self.httpd = make_http_server(self.app, config.host, config.port)
        self._threads: list[threading.Thread] = []
        self.handle_errors = 0

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}/"

    def setup(self) -> None:
        rig = self.cfg.rig
        self.subscribe(AttitudeError, keys.error(rig, "*"))
        self.subscribe(AttitudeEstimate, keys.attitude(rig, "*"))
        self.subscribe(EvaluationStats, keys.evaluation(rig, "*"))
        self.subscribe(FilterStateSample, keys.filter_state(rig, "*"))
        self.subscribe(ServiceHealth, keys.health(rig, "*"))
        self.subscribe(MagCalibrationState, keys.magcal(rig))

    def process(self, items: list) -> None:
        for _, message in items:
            try:
                self.app.handle(message)
            except Exception as exc:  # noqa: BLE001 — nothing from the bus stops it
                self.handle_errors += 1
                self.health.error(f"{type(message).__name__}: {exc!r}", "handle")

    def periodic(self) -> None:
        self.app.tick()  # (guarded by the skeleton: counted in process_errors, never fatal)

    def _bus_status(self) -> dict:
        out = {k: sum(getattr(s, k) for s in self.subs)
               for k in ("invalid", "foreign", "handler_errors")}
        out["handler_errors"] += self.handle_errors
        return out

    def fields(self) -> HealthFields:
        with self.app.lock:
            counters = self.app.core.rates_counters()
            clients = len(self.app.clients)
            dropped = self.app.counters["dropped_display_events"] + \
                sum(c.dropped for c in self.app.clients)
        counters.update(received=sum(v for k, v in counters.items()
                                     if k.startswith("received_")),
                        clients=clients, dropped_display_events=dropped,
                        client_errors=self.app.counters["client_errors"])
        counters["handler_errors"] = sum(s.handler_errors for s in self.subs) + \
            self.handle_errors
        totals = {k[len("received_"):]: v for k, v in counters.items()
                  if k.startswith("received_")}
        return HealthFields(self.state, counters, {SAMPLES: counters["received"], **totals})

    def publish_health(self) -> ServiceHealth | None:
        return self.health.report()

    def start(self) -> None:
        """Serve and take the bus on threads of their own (:meth:`stop` ends both); returns
        once subscribed."""
        t = threading.Thread(target=self.httpd.serve_forever, name="dashboard-http",
                             daemon=True)
        t.start()
        w = threading.Thread(target=self.run, name="dashboard-bus", daemon=True)
        w.start()
        self._threads += [t, w]
        deadline = time.monotonic() + 5.0
        while self.state == "starting" and time.monotonic() < deadline:
            time.sleep(0.01)

    def stop(self) -> None:
        super().stop()
        self.app.stop()
        self.httpd.shutdown()
        self.httpd.server_close()
        for t in self._threads:
            t.join(timeout=2.0)
