"""``triax bench pipeline``, ``triax bench replay`` and ``triax bench ingest``: the live pipeline
measured end to end.

:func:`bench_pipeline` runs the pipeline as ``triax up`` does — the same compose file, selection,
preflight checks and supervisor — on ports, a rig name and a run id of its own, with the
simulated rig streaming ``rate_hz × duration_s`` samples. An observer in this process
subscribes to every data stream before the rig starts; per stream it counts what arrived and
the latency from ingest's host timestamp (``t_host_ns`` of the IMU sample, the estimate's
``input_t_host_ns``) to its arrival here. The recorder's row comes from its MCAP file: log time
(its receive time) − ingest's host time. CPU % and peak RSS per service come from ``/proc``
over the data window. ``sent`` is what each producer says it published (its final health),
``lost`` = sent − received.

:func:`bench_replay` imports a BROAD trial (or takes a recording) and replays it at max speed
through the compose file's estimators and the recorder (``triax replay``, with its end-of-stream
handshake), then checks that every sample was estimated by every variant and recorded.

:func:`bench_ingest` measures ingest alone: the simulator at max speed over TCP or a pty, into
a counting subscriber.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import secrets
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from triax.compose import DEFAULT_COMPOSE, ESTIMATOR_PREFIX, load_compose, local_env, select

#: Rate search (--rate max): lossless, rig at ≥ 99 % of nominal and p99 ingest→estimate below.
MAX_P99_MS = 5.0
MIN_ACHIEVED = 0.99
_CLK = os.sysconf("SC_CLK_TCK")
_PAGE = os.sysconf("SC_PAGE_SIZE")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---- /proc ---------------------------------------------------------------------------------
def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process, s (None once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / _CLK


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * _PAGE / 2**20
    except OSError:
        return None


@dataclass
class ProcStats:
    """CPU over a window and RSS samples of one service process."""

    pid: int
    cpu0: float | None = None
    cpu1: float | None = None
    rss: list[tuple[float, float]] = field(default_factory=list)  #: (monotonic, MB)

    def sample(self, now: float) -> None:
        """RSS now, and the CPU time so far (the last value stays when the process ends)."""
        v = rss_mb(self.pid)
        if v is not None:
            self.rss.append((now, v))
        cpu = cpu_seconds(self.pid)
        if cpu is not None and self.cpu0 is not None:
            self.cpu1 = cpu


# ---- the observer --------------------------------------------------------------------------
class StreamStats:
    """Arrivals of one stream: sequence numbers, ingest host times and arrival times (plain
    lists while running: the observer must stay cheap)."""

    def __init__(self) -> None:
        self.seqs: list[int] = []
        self.t_in: list[int] = []
        self.t_arrival: list[int] = []  # one per sample
        self.received = 0

    def add(self, seqs, t_ingest_ns, t_now_ns: int) -> None:
        self.seqs += seqs
        self.t_in += t_ingest_ns
        self.t_arrival += [t_now_ns] * len(seqs)
        self.received += len(seqs)

    def latencies(self) -> np.ndarray:
        """Arrival − ingest host time per sample, ms."""
        return (np.asarray(self.t_arrival, dtype=np.int64)
                - np.asarray(self.t_in, dtype=np.int64)) * 1e-6

    def unique(self) -> int:
        return len(set(self.seqs))


def _column(v) -> list:
    """A batch's column, or a single message's value as one."""
    return v if isinstance(v, list) else [v]


class Observer:
    """Subscribes to the rig's data streams and keeps :class:`StreamStats`: a measuring tool
    in its own run, so it reads the JSON as it is (no validation: it must stay cheap)."""

    def __init__(self, bus, rig: str) -> None:
        from triax.schemas import keys

        self.streams: dict[str, StreamStats] = {}
        self.first_ns: int | None = None  #: ingest host time of the first IMU sample seen
        self.last_ns: int | None = None
        self._lock = threading.Lock()
        self._keys = keys
        self.subs = [bus.subscribe_raw(f"{keys.PREFIX}/{rig}/**", self._on)]

    def _stream(self, name: str) -> StreamStats:
        s = self.streams.get(name)
        if s is None:
            s = self.streams[name] = StreamStats()
        return s

    def _on(self, key: str, payload: bytes) -> None:
        now = time.time_ns()
        name = self._keys.stream(key)
        if name is None:
            return
        m = json.loads(payload)
        if "seq" not in m:  # a stream end
            return
        with self._lock:
            if name.startswith("attitude."):
                self._stream(name.replace(".", "/", 1)).add(
                    _column(m["input_seq"]), _column(m["input_t_host_ns"]), now)
                return
            t = _column(m["t_host_ns"])
            self._stream(name).add(_column(m["seq"]), t, now)
            if name == "imu":
                if self.first_ns is None:
                    self.first_ns = t[0]
                self.last_ns = t[-1]

    def received(self, name: str) -> int:
        with self._lock:
            s = self.streams.get(name)
            return s.received if s else 0

    def close(self) -> None:
        for s in self.subs:
            s.close()


def percentiles(lat_ms: np.ndarray) -> dict[str, float | None]:
    if lat_ms.size == 0:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None}
    p50, p99 = np.percentile(lat_ms, [50, 99])
    return {"p50_ms": round(float(p50), 3), "p99_ms": round(float(p99), 3),
            "max_ms": round(float(lat_ms.max()), 3)}


def recorder_row(out_dir: Path, rig: str) -> tuple[int, np.ndarray]:
    """Data samples in the recordings (imu, encoder, reference, attitude) and their latency
    from ingest's host time to the recorder's receipt (log time), ms."""
    from triax.recording import LogReader
    from triax.schemas import keys

    n = 0
    lat: list[np.ndarray] = []
    for path in sorted(out_dir.glob("*.mcap")):
        for rec in LogReader(path):
            kind = keys.kind(rec.topic)
            if not rec.is_bus or kind not in ("imu", "encoder", "reference", "attitude"):
                continue
            parts = keys.parse(rec.topic)
            if parts is None or parts.rig != rig:
                continue
            batch = rec.batch()
            if batch is None:
                continue
            t_in = batch.input_t_host_ns if kind == "attitude" else batch.t_host_ns
            n += len(batch)
            lat.append((rec.log_time_ns - np.asarray(t_in, dtype=np.int64)) * 1e-6)
    return n, (np.concatenate(lat) if lat else np.zeros(0))


# ---- one run ---------------------------------------------------------------------------------
@dataclass
class PipelineRun:
    rate_hz: float
    duration_s: float
    variants: list[str] | None = None  #: None: the compose file's estimators
    record: bool = True
    dashboard: bool = True
    scenario: str = "TN2-XYZ"
    batch_ms: float = 5.0  #: ingest's --batch-ms
    compose: Path = DEFAULT_COMPOSE
    start_timeout_s: float = 180.0
    log: Callable[[str], None] = lambda line: None
    rss_period_s: float = 1.0


def _args(run: PipelineRun, out: str, rig: str) -> argparse.Namespace:
    from triax.compose import PORTS
    from triax.launch import new_run_id

    ns = argparse.Namespace(out=out, rig=rig, sim=run.scenario, port=None, duration_s=None,
                            variants=",".join(run.variants) if run.variants else None,
                            run_id=new_run_id(rig), file=str(run.compose))
    for p in PORTS:
        setattr(ns, p.dest, free_port())
    return ns


def _services(run: PipelineRun, args: argparse.Namespace, env: dict[str, str]):
    services = load_compose(Path(args.file), env)
    if not run.record:
        services.pop("recorder", None)
    if not run.dashboard:
        services.pop("dashboard", None)
    return select(services, args)


@contextlib.contextmanager
def _running(services: dict, env: dict[str, str], args: argparse.Namespace, rig: str,
             timeout_s: float, log: Callable[[str], None], observe: bool = False):
    """The services under a supervisor, and a client session of this process on their router
    with a health watch (``state["health"]``) and, with ``observe``, an :class:`Observer`
    (``state["observer"]``) opened before the first service after the router starts; yields
    ``(supervisor, state)`` and stops it all after."""
    from triax.bus import BusSettings, open_bus
    from triax.launch import _wait_port
    from triax.status import HealthWatch
    from triax.supervisor import Supervisor

    sup = Supervisor(services, env, log=log)
    state: dict = {}

    def watch():
        _wait_port(args.bus_port, timeout_s)
        bus = state["bus"] = open_bus(BusSettings(connect=(f"tcp/127.0.0.1:{args.bus_port}",),
                                                  mode="client", run_id=args.run_id))
        if observe:
            state["observer"] = Observer(bus, rig)
        state["health"] = HealthWatch(bus, rig, args.run_id)
        return state["health"]

    try:
        sup.start(timeout_s, watch)
        if sup.fatal:
            raise RuntimeError(sup.fatal)
        yield sup, state
    finally:
        sup.stop()
        if "observer" in state:
            state["observer"].close()
        if "bus" in state:
            state["bus"].close()


def bench_pipeline(run: PipelineRun) -> dict:
    """One measured run; the JSON contract of ``triax bench pipeline``."""
    from triax.preflight import check_run

    rig = f"bench{secrets.token_hex(3)}"
    with tempfile.TemporaryDirectory(prefix="triax-bench-") as out:
        args = _args(run, out, rig)
        env = local_env(args)
        n_samples = max(1, int(round(run.duration_s * run.rate_hz)))
        env.update(TRIAX_RATE_HZ=f"{run.rate_hz:g}", TRIAX_SIM_DURATION=f"{run.duration_s:g}",
                   TRIAX_INGEST_BATCH_MS=f"{run.batch_ms:g}")
        services = _services(run, args, env)
        problem = check_run(services, args)
        if problem:
            raise RuntimeError(problem)
        with _running(services, env, args, rig, run.start_timeout_s, run.log,
                      observe=True) as (sup, state):
            result = _measure(run, sup, state, n_samples)
        obs = state.get("observer")
        health = state.get("health")
        result["sent"] = _sent(health, result["variants"]) if health else {}
        if run.record:
            n_rec, lat = recorder_row(Path(out), rig)
            result["recorder"] = (n_rec, lat)
        return _report(run, result, obs, n_samples)


def _measure(run: PipelineRun, sup, state: dict, n_samples: int) -> dict:
    """From the first sample until every stream is complete (or stalls)."""
    obs: Observer = state["observer"]
    procs = {name: ProcStats(p.popen.pid) for name, p in sup.procs.items()
             if p.popen is not None}
    procs["bench (observer)"] = ProcStats(os.getpid())
    variants = [n[len(ESTIMATOR_PREFIX):] for n in sup.procs if n.startswith(ESTIMATOR_PREFIX)]
    wanted = ["imu", "encoder", "reference", *(f"attitude/{v}" for v in variants)]
    t_first = None
    backlog: dict[str, list[int]] = {}  #: service → [most queued, longest lag ms] in health
    last_progress = time.monotonic()
    last_total = -1
    next_rss = 0.0
    deadline = time.monotonic() + run.duration_s * 3 + 120
    while True:
        sup.check_exits()
        now = time.monotonic()
        if t_first is None and obs.first_ns is not None:
            t_first = now
            for p in procs.values():
                p.cpu0 = cpu_seconds(p.pid)
        if now >= next_rss:
            for p in procs.values():
                p.sample(now)
            _note_backlog(state.get("health"), backlog)
            next_rss = now + run.rss_period_s
        total = sum(obs.received(s) for s in wanted)
        if total != last_total:
            last_total, last_progress = total, now
        if all(obs.received(s) >= n_samples for s in wanted):
            break
        if t_first is not None and now - last_progress > 15.0:
            run.log("bench: no progress for 15 s; ending the run")
            break
        if now > deadline:
            run.log("bench: deadline passed; ending the run")
            break
        if sup.fatal:
            raise RuntimeError(sup.fatal)
        time.sleep(0.05)
    t_end = time.monotonic()
    for p in procs.values():
        p.sample(t_end)
    _note_backlog(state.get("health"), backlog)
    return {"procs": procs, "window_s": t_end - (t_first or t_end), "variants": variants,
            "wanted": wanted, "backlog": backlog}


def _note_backlog(health, backlog: dict[str, list[int]]) -> None:
    """The deepest queue (``queued_peak``) and longest wait (``lag_ms``) each service's health
    has reported so far."""
    if health is None:
        return
    for (_, service), seen in health.snapshot().items():
        c = seen.msg.counters
        if "queued" not in c:
            continue
        b = backlog.setdefault(service, [0, 0])
        b[0] = max(b[0], c.get("queued_peak", c["queued"]))
        b[1] = max(b[1], c.get("lag_ms", 0))


def _sent(health, variants: list[str]) -> dict[str, int]:
    """What each producer says it published (its latest, normally final, health)."""
    snap = health.snapshot()
    by_service = {svc: seen.msg for (_, svc), seen in snap.items()}
    sent: dict[str, int] = {}
    ingest = by_service.get("ingest")
    if ingest is not None:
        for kind in ("imu", "encoder", "reference"):
            sent[kind] = ingest.counters.get(f"published_{kind}", 0)
    for v in variants:
        est = by_service.get(f"{ESTIMATOR_PREFIX}{v}")
        if est is not None:
            sent[f"attitude/{v}"] = est.counters.get("published", 0)
    return sent


def _report(run: PipelineRun, result: dict, obs: Observer | None, n_samples: int) -> dict:
    streams: dict[str, dict] = {}
    for name in result["wanted"]:
        st = obs.streams.get(name) if obs else None
        received = st.unique() if st else 0
        sent = result["sent"].get(name, n_samples)
        streams[name] = {"sent": int(sent), "received": int(received),
                         "lost": int(max(0, sent - received)),
                         **percentiles(st.latencies() if st else np.zeros(0))}
    if "recorder" in result:
        n_rec, lat = result["recorder"]
        sent = sum(v["sent"] for v in streams.values())
        streams["recorder"] = {"sent": int(sent), "received": int(n_rec),
                               "lost": int(max(0, sent - n_rec)), **percentiles(lat)}
    window = max(result["window_s"], 1e-9)
    services = {}
    rss_series = {}
    for name, p in result["procs"].items():
        cpu = None if p.cpu0 is None or p.cpu1 is None else (p.cpu1 - p.cpu0) / window * 100
        services[name] = {"cpu_pct": None if cpu is None else round(cpu, 1),
                          "rss_peak_mb": round(max((v for _, v in p.rss), default=0.0), 1)}
        if name in result.get("backlog", {}):
            services[name]["queued_peak"], services[name]["lag_ms_max"] = \
                result["backlog"][name]
        rss_series[name] = p.rss
    achieved = 0.0
    if obs is not None and obs.first_ns is not None and obs.last_ns is not None:
        imu = obs.streams.get("imu")
        span = (obs.last_ns - obs.first_ns) * 1e-9
        if imu is not None and span > 0:
            achieved = (imu.unique() - 1) / span
    out = {"rate_hz": run.rate_hz, "achieved_rate_hz": round(achieved, 2),
           "duration_s": run.duration_s, "streams": streams, "services": services}
    out["_rss"] = rss_series  # for the flatness table; not part of the JSON contract
    return out


# ---- replay at max speed ------------------------------------------------------------------------
@dataclass
class ReplayRun:
    recording: Path  #: an MCAP file (imported BROAD trials included)
    rate_hz: float  #: the estimators' nominal rate (the recording's)
    variants: list[str] | None = None
    compose: Path = DEFAULT_COMPOSE
    start_timeout_s: float = 180.0
    timeout_s: float = 300.0  #: for every consumer to acknowledge the ends
    log: Callable[[str], None] = lambda line: None


#: The services a replay goes through: the estimators and the recorder (and the router).
_REPLAY_SERVICES = ("router", "recorder")


def bench_replay(run: ReplayRun) -> dict:
    """One replay of ``run.recording`` at max speed through the estimators and the recorder:
    ``{"samples", "seconds", "samples_per_s", "variants": {NAME: {"estimates"}}, "recorded",
    "complete"}`` — seconds from the first message put to the last end acknowledged."""
    from triax.schemas import keys
    from triax.services.ingest.replay import Replayer, replay_plan
    from triax.status import wait_for_ends

    rig = f"bench{secrets.token_hex(3)}"
    with tempfile.TemporaryDirectory(prefix="triax-bench-replay-") as out:
        args = _args(PipelineRun(run.rate_hz, 0.0, run.variants, compose=run.compose), out, rig)
        env = local_env(args)
        env["TRIAX_RATE_HZ"] = f"{run.rate_hz:g}"
        services = {n: s for n, s in select(load_compose(Path(args.file), env), args).items()
                    if n in _REPLAY_SERVICES or n.startswith(ESTIMATOR_PREFIX)}
        for svc in services.values():
            svc.depends_on = {d: c for d, c in svc.depends_on.items() if d in services}
        variants = [n[len(ESTIMATOR_PREFIX):] for n in services if n.startswith(ESTIMATOR_PREFIX)]
        with _running(services, env, args, rig, run.start_timeout_s, run.log) as (_, state):
            bus, watch = state["bus"], state["health"]
            _wait_running(watch, [n for n in services if n != "router"], run.start_timeout_s)
            estimator_ends = _EndsOf(bus, keys.attitude(rig, "*"))
            replayer = Replayer(bus, speed=None, rig=rig, match_wait_s=10.0)
            t0 = time.monotonic()
            n_msgs = replayer.run(replay_plan(run.recording))
            consumers = [n for n in services if n != "router"]
            report = wait_for_ends(watch, replayer.end(), run.timeout_s, consumers=consumers)
            # then the recorder must have every estimate: the estimators' own stream ends
            ends = estimator_ends.wait(len(variants), run.timeout_s)
            recorded_ends = wait_for_ends(watch, ends, run.timeout_s, consumers=["recorder"])
            seconds = time.monotonic() - t0
            estimator_ends.close()
            samples = replayer.published.get(keys.imu(rig), 0)
            replayer.close()
        estimates, recorded = _recorded(Path(out), rig, variants)
    run.log(f"bench replay: {n_msgs} messages put")
    return {"samples": samples, "seconds": round(seconds, 3),
            "samples_per_s": round(samples / seconds, 1) if seconds > 0 else None,
            "variants": {v: {"estimates": estimates.get(v, 0)} for v in variants},
            "recorded": recorded, "complete": report.complete and not report.lost()
            and len(ends) == len(variants) and recorded_ends.complete
            and not recorded_ends.lost()}


def _wait_running(watch, names: list[str], timeout_s: float) -> None:
    """Until each service reports running (subscribed, compiled, ready)."""
    deadline = time.monotonic() + timeout_s
    while not all(watch.ready(n) for n in names):
        if time.monotonic() > deadline:
            raise TimeoutError(f"not running within {timeout_s:.0f} s: "
                               f"{', '.join(n for n in names if not watch.ready(n))}")
        time.sleep(0.1)


class _EndsOf:
    """The stream ends published on ``key_expr`` (only they are decoded), by key."""

    def __init__(self, bus, key_expr: str) -> None:
        from triax.bus import encoding_text
        from triax.schemas import StreamEnd

        self._end = encoding_text(StreamEnd)
        self._schema = StreamEnd
        self.ends: dict[str, object] = {}
        self._lock = threading.Lock()
        self._sub = bus.subscribe_raw(key_expr, self._on, with_encoding=True)

    def _on(self, key: str, payload: bytes, encoding: str | None = None) -> None:
        if encoding == self._end:
            with self._lock:
                self.ends[key] = self._schema.model_validate_json(payload)

    def wait(self, n: int, timeout_s: float) -> dict[str, object]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if len(self.ends) >= n:
                    break
            time.sleep(0.05)
        with self._lock:
            return dict(self.ends)

    def close(self) -> None:
        self._sub.close()


def _recorded(out_dir: Path, rig: str, variants: list[str]) -> tuple[dict[str, int], int]:
    """Per variant, the distinct input samples its estimates in the recording cover; and the
    distinct IMU samples recorded."""
    from triax.recording import LogReader
    from triax.schemas import keys

    seen: dict[str, set[int]] = {v: set() for v in variants}
    imu: set[int] = set()
    for path in sorted(out_dir.glob("*.mcap")):
        for rec in LogReader(path):
            kind = keys.kind(rec.topic)
            parts = keys.parse(rec.topic)
            if not rec.is_bus or parts is None or parts.rig != rig:
                continue
            batch = rec.batch() if kind in ("imu", "attitude") else None
            if batch is None:
                continue
            if kind == "imu":
                imu.update(batch.seq)
            elif batch.variant in seen:
                seen[batch.variant].update(batch.input_seq)
    return {v: len(s) for v, s in seen.items()}, len(imu)


def replay_source(file: str | None, broad: str | None, tmp: Path) -> tuple[Path, float]:
    """The recording to replay and its IMU rate: ``file`` as it is, or the BROAD trial
    ``broad`` (a file name, or the start of one: ``01``) imported into ``tmp``."""
    from triax.datasets import broad_dir_from_env, load_broad
    from triax.services.ingest.importer import broad_messages, write_messages

    if file is not None:
        return Path(file), _recording_rate(Path(file))
    directory = broad_dir_from_env()
    matches = sorted(p for p in directory.glob("*") if p.name.startswith(broad)
                     and p.suffix.lower() in (".hdf5", ".mat"))
    if not matches:
        raise FileNotFoundError(f"no BROAD trial {broad!r} in {directory} (set TRIAX_BROAD_DIR)")
    trial = load_broad(matches[0])
    out = tmp / f"{matches[0].stem}.mcap"
    write_messages(broad_messages(trial, "bench", 0), out)
    return out, float(trial.rate_hz)


def _recording_rate(path: Path) -> float:
    """The IMU rate of a recording: its samples over their device-time span."""
    from triax.recording import LogReader
    from triax.schemas import keys

    t: list[int] = []
    for rec in LogReader(path):
        if rec.is_bus and keys.kind(rec.topic) == "imu":
            batch = rec.batch()
            if batch is not None:
                t += batch.t_device_ns
    if len(t) < 2 or max(t) <= min(t):
        raise ValueError(f"{path}: not enough IMU samples to tell its rate")
    return (len(t) - 1) / ((max(t) - min(t)) * 1e-9)


def format_replay(results: list[dict]) -> str:
    lines = [f"{'run':>4s} {'samples':>8s} {'seconds':>8s} {'samples/s':>10s} {'recorded':>9s} "
             f"{'every variant':>14s}"]
    for i, r in enumerate(results, 1):
        full = all(v["estimates"] == r["samples"] for v in r["variants"].values())
        lines.append(f"{i:4d} {r['samples']:8d} {r['seconds']:8.2f} {r['samples_per_s']:10.0f} "
                     f"{r['recorded']:9d} {'yes' if full and r['complete'] else 'NO':>14s}")
    rates = [r["samples_per_s"] for r in results]
    ok = sum(1 for r in results if r["complete"] and r["recorded"] == r["samples"] and all(
        v["estimates"] == r["samples"] for v in r["variants"].values()))
    lines.append(f"median {float(np.median(rates)):.0f} samples/s, min {min(rates):.0f}; "
                 f"complete (every sample estimated by every variant and recorded): {ok} of "
                 f"{len(results)}")
    return "\n".join(lines)


# ---- ingest alone ----------------------------------------------------------------------------
def bench_ingest(transport: str = "tcp", samples: int = 60_000, rate_hz: float = 1000.0,
                 timeout_s: float = 120.0) -> dict:
    """``triax sim --speed max`` → ``triax ingest`` (over TCP, ``socket://``, or a pty), both as
    processes, into a subscriber here that counts the IMU samples: ``{"transport", "samples",
    "received", "seconds", "samples_per_s"}`` — seconds from the first sample to the last."""
    import re
    import subprocess

    from triax.bus import BusSettings, open_bus
    from triax.schemas import keys

    rig = f"bench{secrets.token_hex(3)}"
    bus_ep = f"tcp/127.0.0.1:{free_port()}"
    seq = re.compile(rb'"seq":\[([0-9,]+)\]')
    got: list[tuple[int, float]] = []  # (samples, arrival)

    def on(key: str, payload: bytes) -> None:
        m = seq.search(payload)
        got.append((m.group(1).count(b",") + 1 if m else 1, time.monotonic()))

    cli = [sys.executable, "-m", "triax.cli"]
    duration = samples / rate_hz
    with tempfile.TemporaryDirectory(prefix="triax-bench-ingest-") as tmp, \
            open_bus(BusSettings(listen=(bus_ep,))) as bus:
        sub = bus.subscribe_raw(keys.imu(rig), on)
        if transport == "tcp":
            port = free_port()
            src = ["--tcp", str(port), "--host", "127.0.0.1"]
            url = f"socket://127.0.0.1:{port}"
        else:
            url = str(Path(tmp) / "rig")
            src = ["--pty", url]
        procs = [subprocess.Popen([*cli, "sim", "--rate", f"{rate_hz:g}", "--duration",
                                   f"{duration:g}", "--speed", "max", *src],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
        try:
            deadline = time.monotonic() + 30
            while transport == "pty" and not Path(url).exists():
                if time.monotonic() > deadline:
                    raise TimeoutError("the simulator's pty did not appear")
                time.sleep(0.05)
            time.sleep(0.5)  # the TCP listener
            procs.append(subprocess.Popen(
                [*cli, "ingest", "--rig", rig, "--port", url, "--connect", bus_ep],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            deadline = time.monotonic() + timeout_s
            last, last_change = 0, time.monotonic()
            while time.monotonic() < deadline:
                n = sum(k for k, _ in got)
                if n >= samples:
                    break
                if n != last:
                    last, last_change = n, time.monotonic()
                elif n and time.monotonic() - last_change > 10:
                    break
                time.sleep(0.05)
        finally:
            for p in reversed(procs):
                p.terminate()
            for p in procs:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
            sub.close()
    received = sum(k for k, _ in got)
    seconds = got[-1][1] - got[0][1] if len(got) > 1 else 0.0
    return {"transport": transport, "samples": samples, "received": received,
            "seconds": round(seconds, 3),
            "samples_per_s": round(received / seconds, 1) if seconds > 0 else None}


# ---- verdicts and tables ----------------------------------------------------------------------
def passes(result: dict, max_p99_ms: float = MAX_P99_MS) -> bool:
    """Lossless, the rig at ≥ 99 % of nominal, p99 ingest→estimate below ``max_p99_ms``."""
    streams = result["streams"]
    if any(s["lost"] or s["received"] < s["sent"] for s in streams.values()):
        return False
    if result["achieved_rate_hz"] < MIN_ACHIEVED * result["rate_hz"]:
        return False
    return all((s["p99_ms"] or 0.0) < max_p99_ms for k, s in streams.items()
               if k.startswith("attitude/"))


def rss_flatness(series: dict[str, list[tuple[float, float]]], skip_s: float = 10.0
                 ) -> dict[str, tuple[float, float, float]]:
    """Per service: RSS (MB) after the first ``skip_s`` (warm-up), at the end, and the change
    in % of the first."""
    out = {}
    for name, pts in series.items():
        if not pts:
            continue
        t0 = pts[0][0]
        steady = [v for t, v in pts if t - t0 >= skip_s] or [pts[-1][1]]
        first, last = steady[0], steady[-1]
        out[name] = (first, last, (last - first) / first * 100 if first else 0.0)
    return out


def format_pipeline(result: dict) -> str:
    lines = [f"triax bench pipeline: {result['rate_hz']:g} Hz nominal for "
             f"{result['duration_s']:g} s — rig reached {result['achieved_rate_hz']:.1f} Hz "
             f"({result['achieved_rate_hz'] / result['rate_hz'] * 100:.1f} %)", "",
             f"{'stream':28s} {'sent':>8s} {'received':>9s} {'lost':>6s} {'p50 ms':>8s} "
             f"{'p99 ms':>8s} {'max ms':>8s}"]

    def ms(v):
        return "—" if v is None else f"{v:.2f}"

    for name, s in result["streams"].items():
        lines.append(f"{name:28s} {s['sent']:8d} {s['received']:9d} {s['lost']:6d} "
                     f"{ms(s['p50_ms']):>8s} {ms(s['p99_ms']):>8s} {ms(s['max_ms']):>8s}")
    lines += ["", f"{'service':28s} {'CPU %':>7s} {'RSS peak MB':>12s} {'RSS start→end MB':>18s} "
              f"{'queued max':>10s} {'lag ms max':>10s}"]
    flat = rss_flatness(result.get("_rss", {}))
    for name, s in result["services"].items():
        f = flat.get(name)
        drift = f"{f[0]:.0f} → {f[1]:.0f} ({f[2]:+.1f} %)" if f else ""
        cpu = "—" if s["cpu_pct"] is None else f"{s['cpu_pct']:.1f}"
        queued = s.get("queued_peak")
        lag = s.get("lag_ms_max")
        lines.append(f"{name:28s} {cpu:>7s} {s['rss_peak_mb']:12.1f} {drift:>18s} "
                     f"{'' if queued is None else queued:>10} {'' if lag is None else lag:>10}")
    total = sum(s["cpu_pct"] or 0.0 for s in result["services"].values())
    lines.append(f"{'(all services)':28s} {total:7.1f}")
    return "\n".join(lines)


def public(result: dict) -> dict:
    """The JSON contract only."""
    return {k: result[k] for k in ("rate_hz", "achieved_rate_hz", "duration_s", "streams",
                                   "services")}


def search_max_rate(make_run: Callable[[float], PipelineRun], start_hz: float = 500.0,
                    resolution: float = 0.05, say: Callable[[str], None] = print,
                    max_p99_ms: float = MAX_P99_MS) -> tuple[dict | None, list[dict]]:
    """The highest rate that :func:`passes`: doubling from ``start_hz`` until a failure, then
    bisection to ``resolution`` (relative). Returns the best passing run and every trial."""
    trials: list[dict] = []

    def trial(rate: float) -> dict:
        r = bench_pipeline(make_run(rate))
        ok = passes(r, max_p99_ms)
        worst = max((s["p99_ms"] or 0.0 for k, s in r["streams"].items()
                     if k.startswith("attitude/")), default=0.0)
        lost = sum(s["lost"] for s in r["streams"].values())
        say(f"  {rate:8.0f} Hz: {'pass' if ok else 'FAIL'} — rig {r['achieved_rate_hz']:.0f} Hz, "
            f"lost {lost}, worst p99 ingest→estimate {worst:.2f} ms")
        r["_pass"] = ok
        trials.append(r)
        return r

    best = None
    lo, hi = None, None
    rate = start_hz
    while hi is None:
        r = trial(rate)
        if r["_pass"]:
            best, lo = r, rate
            rate *= 2
        else:
            hi = rate
            if lo is None:  # the start already fails: search below it
                lo_try = rate / 2
                while lo_try >= 25:
                    r = trial(lo_try)
                    if r["_pass"]:
                        best, lo = r, lo_try
                        break
                    hi, lo_try = lo_try, lo_try / 2
                if lo is None:
                    return None, trials
    while (hi - lo) / lo > resolution:
        mid = round((lo + hi) / 2)
        r = trial(mid)
        if r["_pass"]:
            best, lo = r, mid
        else:
            hi = mid
    return best, trials


# ---- the verbs ---------------------------------------------------------------------------------
def _variants(text: str) -> list[str] | None:
    if text == "all":
        return None
    names = [v for v in text.split(",") if v]
    if not names:
        raise argparse.ArgumentTypeError("give 'all' or a comma list of variants")
    return names


def _rate(text: str) -> float | None:
    if text == "max":
        return None
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError("rate must be positive or 'max'")
    return v


def _interrupt_on_stop_signals() -> None:
    """SIGINT and SIGTERM raise KeyboardInterrupt, so that the services a bench started are
    stopped (the supervisor's ``finally``) instead of orphaned."""
    from triax.runner import on_stop_signals

    def interrupt() -> None:
        raise KeyboardInterrupt

    on_stop_signals(interrupt)


def cmd_bench_pipeline(args: argparse.Namespace) -> int:
    _interrupt_on_stop_signals()
    lines: list[str] = []

    def keep(line: str) -> None:
        lines.append(line)
        if args.verbose:
            print(line, file=sys.stderr, flush=True)

    def make_run(rate: float) -> PipelineRun:
        return PipelineRun(rate_hz=rate, duration_s=args.duration, variants=args.variants,
                           record=not args.no_record, dashboard=not args.no_dashboard,
                           scenario=args.scenario, batch_ms=args.batch_ms, log=keep)

    load = os.getloadavg()
    print(f"triax bench pipeline: load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} "
          f"on {os.cpu_count()} cores", flush=True)
    try:
        if args.rate is None:
            print(f"searching the highest rate that is lossless with the rig at ≥ "
                  f"{MIN_ACHIEVED * 100:.0f} % and p99 ingest→estimate < {args.max_p99_ms:g} ms "
                  f"({args.duration:g} s per trial):", flush=True)
            result, _ = search_max_rate(make_run, start_hz=args.start_rate,
                                        max_p99_ms=args.max_p99_ms)
            if result is None:
                print("triax bench pipeline: no rate passed", file=sys.stderr)
                return 1
            print(f"max lossless rate: {result['rate_hz']:g} Hz\n")
        else:
            result = bench_pipeline(make_run(args.rate))
    except (RuntimeError, TimeoutError) as exc:
        print(f"triax bench pipeline: {exc}", file=sys.stderr)
        for line in lines[-30:]:
            print(f"  {line}", file=sys.stderr)
        return 1
    print(format_pipeline(result))
    if args.json:
        Path(args.json).write_text(json.dumps(public(result), indent=2) + "\n")
    return 0


def cmd_bench_replay(args: argparse.Namespace) -> int:
    _interrupt_on_stop_signals()
    def keep(line: str) -> None:
        if args.verbose:
            print(line, file=sys.stderr, flush=True)

    load = os.getloadavg()
    print(f"triax bench replay: load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on "
          f"{os.cpu_count()} cores", flush=True)
    results = []
    with tempfile.TemporaryDirectory(prefix="triax-bench-src-") as tmp:
        try:
            path, rate = replay_source(args.file, args.broad, Path(tmp))
        except (OSError, ValueError) as exc:
            print(f"triax bench replay: {exc}", file=sys.stderr)
            return 2
        print(f"{path.name}: {rate:.1f} Hz, at max speed through the estimators and the "
              f"recorder, {args.runs} run(s)", flush=True)
        for _ in range(args.runs):
            try:
                r = bench_replay(ReplayRun(path, rate, args.variants, log=keep))
            except (RuntimeError, TimeoutError) as exc:
                print(f"triax bench replay: {exc}", file=sys.stderr)
                return 1
            results.append(r)
            print(format_replay(results).splitlines()[-2], flush=True)
    print(format_replay(results))
    if args.json:
        out = results[0] if len(results) == 1 else {"runs": results}
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    complete = all(r["complete"] and r["recorded"] == r["samples"] and all(
        v["estimates"] == r["samples"] for v in r["variants"].values()) for r in results)
    return 0 if complete else 1


def cmd_bench_ingest(args: argparse.Namespace) -> int:
    load = os.getloadavg()
    print(f"triax bench ingest: load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on "
          f"{os.cpu_count()} cores", flush=True)
    print(f"{'transport':10s} {'samples':>8s} {'received':>9s} {'seconds':>8s} "
          f"{'samples/s':>10s}")
    results = []
    for transport in args.transport:
        r = bench_ingest(transport, args.samples)
        results.append(r)
        rate = "—" if r["samples_per_s"] is None else f"{r['samples_per_s']:.0f}"
        print(f"{transport:10s} {r['samples']:8d} {r['received']:9d} {r['seconds']:8.2f} "
              f"{rate:>10s}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0 if all(r["received"] >= r["samples"] for r in results) else 1


def register(what) -> None:
    """``pipeline`` and ``replay`` under ``triax bench``."""
    p = what.add_parser(
        "pipeline", help="the live pipeline on the simulated rig: loss, latency, CPU, memory",
        description="Run the pipeline as triax up would (router, simulated rig, ingest, the "
        "estimators, evaluator, recorder, dashboard) on ports, a rig name and a run id of its "
        "own, the rig streaming --rate × --duration samples. Prints per stream sent / "
        "received / lost and the latency from ingest's host timestamp to its arrival at a "
        "subscriber (the recorder's row: to its receipt, from its MCAP file), CPU % and peak "
        "RSS per service over the data window, the deepest queue and longest queue wait "
        "each service's health reported, and the rate the rig reached. --rate max "
        "searches the highest rate that is lossless with the rig at ≥ 99 % of nominal and "
        f"p99 ingest→estimate < {MAX_P99_MS:g} ms for every variant.")
    p.add_argument("--rate", type=_rate, default=1000.0, metavar="HZ|max",
                   help="the rig's sample rate (default 1000), or 'max'")
    p.add_argument("--duration", type=float, default=30.0, metavar="S",
                   help="seconds of data (default 30; per trial with --rate max)")
    p.add_argument("--variants", type=_variants, default=None, metavar="all|a,b",
                   help="estimators to run (default all: the compose file's estimators)")
    p.add_argument("--no-record", action="store_true", help="without the recorder")
    p.add_argument("--no-dashboard", action="store_true", help="without the dashboard")
    p.add_argument("--scenario", default="TN2-XYZ", help="the simulated rig's scenario")
    p.add_argument("--batch-ms", type=float, default=5.0, metavar="MS",
                   help="ingest's --batch-ms: what it read goes out at most every MS ms, one "
                   "batch per stream (default 5, as triax up)")
    p.add_argument("--start-rate", type=float, default=500.0,
                   help="--rate max: the first rate tried (default 500)")
    p.add_argument("--max-p99-ms", type=float, default=MAX_P99_MS, metavar="MS",
                   help=f"--rate max: the p99 ingest→estimate a passing rate stays under "
                   f"(default {MAX_P99_MS:g}; 'inf': lossless and the rig at ≥ 99 %% only)")
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="show the services' output while running")
    p.set_defaults(func=cmd_bench_pipeline)

    p = what.add_parser(
        "replay", help="a recording at max speed through the estimators and the recorder",
        description="Replay a recording (--file) or a BROAD trial (--broad, imported first) "
        "at max speed through the compose file's estimators and the recorder, as triax up "
        "runs them, on ports, a rig name and a run id of its own; the replay ends its streams "
        "and waits for every consumer's acknowledgement. Prints per run the samples, the "
        "seconds from the first message to the last acknowledgement, samples/s, and whether "
        "every sample was estimated by every variant and recorded (exit 1 if not).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--file", metavar="F.mcap", help="a recording")
    src.add_argument("--broad", metavar="TRIAL",
                     help="a BROAD trial: its file name or its start (e.g. 01), in "
                     "$TRIAX_BROAD_DIR")
    p.add_argument("--variants", type=_variants, default=None, metavar="all|a,b",
                   help="estimators to run (default all: the compose file's estimators)")
    p.add_argument("--runs", type=int, default=1, help="runs, each on a fresh pipeline")
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="show the services' output while running")
    p.set_defaults(func=cmd_bench_replay)

    p = what.add_parser(
        "ingest", help="ingest alone: the simulated rig at max speed over TCP and a pty",
        description="triax sim --speed max → triax ingest (both as processes) → a subscriber "
        "here that counts the IMU samples; prints samples/s from the first to the last, per "
        "transport (exit 1 if any sample is missing).")
    p.add_argument("--transport", nargs="+", choices=("tcp", "pty"), default=["tcp", "pty"],
                   help="the links to measure (default both: tcp = socket://, pty)")
    p.add_argument("--samples", type=int, default=60_000, help="IMU samples (default 60000)")
    p.add_argument("--json", metavar="OUT", help="also write the results as JSON")
    p.set_defaults(func=cmd_bench_ingest)
