"""``triax bench ingest``: ingest alone — the simulator at max speed over TCP or a pty, into
a counting subscriber."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import secrets
import sys
import tempfile
import time
from pathlib import Path

from triax.bench.common import free_port


# ---- ingest alone ----------------------------------------------------------------------------
def bench_ingest(transport: str = "tcp", samples: int = 60_000, rate_hz: float = 1000.0,
                 timeout_s: float = 120.0) -> dict:
    """``triax sim --speed max`` → ``triax ingest`` (over TCP, ``socket://``, or a pty), both as
    processes, into a subscriber here that counts the IMU samples: ``{"transport", "samples",
    "received", "seconds", "samples_per_s"}`` — seconds from the first sample to the last."""
    import subprocess

    from triax.bus import BusSettings, open_bus
    from triax.schemas import codec, keys

    rig = f"bench{secrets.token_hex(3)}"
    bus_ep = f"tcp/127.0.0.1:{free_port()}"
    got: list[tuple[int, float]] = []  # (samples, arrival)

    def on(key: str, payload: bytes) -> None:
        with contextlib.suppress(ValueError):  # a stream end is not CDR: not counted
            got.append((codec.head(payload).count, time.monotonic()))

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
