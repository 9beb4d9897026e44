"""``triax bench replay``: a recording at max speed through the estimators and the recorder.

:func:`bench_replay` imports a BROAD trial (or takes a recording) and replays it at max speed
through the compose file's estimators and the recorder (``triax replay``, with its end-of-stream
handshake), then checks that every sample was estimated by every variant and recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from triax.bench.common import interrupt_on_stop_signals
from triax.bench.pipeline import PipelineRun, _args, _running
from triax.compose import DEFAULT_COMPOSE, ESTIMATOR_PREFIX, load_compose, local_env, select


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
        from triax.schemas import StreamEnd

        self._schema = StreamEnd
        self.ends: dict[str, object] = {}
        self._lock = threading.Lock()
        self._sub = bus.subscribe_raw(key_expr, self._on)

    def _on(self, key: str, payload: bytes) -> None:
        if payload[:1] == b"{":  # JSON on a data key: a stream end (batches are CDR)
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
                imu.update(batch.seq.tolist())
            elif batch.variant in seen:
                seen[batch.variant].update(batch.input_seq.tolist())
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
                t += batch.t_device_ns.tolist()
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


def cmd_bench_replay(args: argparse.Namespace) -> int:
    interrupt_on_stop_signals()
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
