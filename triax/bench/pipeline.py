"""``triax bench pipeline``: the live pipeline measured end to end.

:func:`bench_pipeline` runs the pipeline as ``triax up`` does — the same compose file, selection,
preflight checks and supervisor — on ports, a rig name and a run id of its own, with the
simulated rig streaming ``rate_hz × duration_s`` samples. An observer in this process
subscribes to every data stream before the rig starts; per stream it counts what arrived and
the latency from ingest's host timestamp (``t_host_ns`` of the IMU sample, the estimate's
``input_t_host_ns``) to its arrival here. The recorder's row comes from its MCAP file: log time
(its receive time) − ingest's host time. CPU % and peak RSS per service come from ``/proc``
over the data window. ``sent`` is what each producer says it published (its final health),
``lost`` = sent − received.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import secrets
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from triax.bench.common import (
    MAX_P99_MS,
    MIN_ACHIEVED,
    ProcStats,
    cpu_seconds,
    free_port,
    interrupt_on_stop_signals,
)
from triax.bench.observer import Observer, percentiles, recorder_row
from triax.compose import DEFAULT_COMPOSE, ESTIMATOR_PREFIX, load_compose, local_env, select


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
    for name, p in result["procs"].items():
        cpu = None if p.cpu0 is None or p.cpu1 is None else (p.cpu1 - p.cpu0) / window * 100
        services[name] = {"cpu_pct": None if cpu is None else round(cpu, 1),
                          "rss_peak_mb": round(max((v for _, v in p.rss), default=0.0), 1)}
        if name in result.get("backlog", {}):
            services[name]["queued_peak"], services[name]["lag_ms_max"] = \
                result["backlog"][name]
    achieved = 0.0
    if obs is not None and obs.first_ns is not None and obs.last_ns is not None:
        imu = obs.streams.get("imu")
        span = (obs.last_ns - obs.first_ns) * 1e-9
        if imu is not None and span > 0:
            achieved = (imu.unique() - 1) / span
    out = {"rate_hz": run.rate_hz, "achieved_rate_hz": round(achieved, 2),
           "duration_s": run.duration_s, "streams": streams, "services": services}
    # each service's sampled series (RSS, fds, threads): the flatness table's and bench
    # soak's; not part of the JSON contract
    out["_procs"] = result["procs"]
    return out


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
    flat = rss_flatness({name: p.rss for name, p in result.get("_procs", {}).items()})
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


def report_failure(verb: str, exc: Exception, lines: list[str]) -> int:
    """A run that could not finish: why, and the services' last 30 lines of output; exit 1."""
    print(f"triax bench {verb}: {exc}", file=sys.stderr)
    for line in lines[-30:]:
        print(f"  {line}", file=sys.stderr)
    return 1


def cmd_bench_pipeline(args: argparse.Namespace) -> int:
    interrupt_on_stop_signals()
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
        return report_failure("pipeline", exc, lines)
    print(format_pipeline(result))
    if args.json:
        Path(args.json).write_text(json.dumps(public(result), indent=2) + "\n")
    return 0
