"""``triax bench startup``: how long the command line and ``triax up`` take to start (issue 17).

- ``triax --help``, a mistyped verb (a usage error) and ``triax estimate --help``: wall time of a
  fresh process each, the median of ``--runs``;
- ``triax up``, warm (the compiled filters cached): from its start to the first estimate of every
  estimator of the compose file (a subscription on the run's router, opened as soon as it
  listens: the estimators start after it, ingest after them), and to the line that says every
  service runs (ingest reads from then on);
- with ``--cold``, the same with an empty numba cache (``NUMBA_CACHE_DIR`` a new folder), and
  the compile progress lines the estimators printed.

Each ``triax up`` runs on ports of its own and records into a temporary folder.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from triax.compose import PORTS, compose_variants

CLI = [sys.executable, "-m", "triax.cli"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def time_command(argv: list[str], runs: int) -> dict:
    """Median wall time of ``triax <argv>`` in a fresh process, and its exit code."""
    times, code = [], None
    for _ in range(runs):
        t0 = time.perf_counter()
        code = subprocess.run([*CLI, *argv], capture_output=True, timeout=300).returncode
        times.append(time.perf_counter() - t0)
    return {"argv": argv, "median_s": statistics.median(times), "min_s": min(times),
            "runs": runs, "exit": code}


class _FirstEstimates:
    """The time of each variant's first estimate on the run's bus."""

    def __init__(self, rig: str, t0: float):
        self.t0 = t0
        self.rig = rig
        self.first: dict[str, float] = {}
        self.lock = threading.Lock()
        self.bus = None

    def attach(self, port: int) -> None:
        from triax.bus import BusSettings, open_bus
        from triax.schemas import keys

        self.bus = open_bus(BusSettings(connect=(f"tcp/127.0.0.1:{port}",), mode="client"))
        self._keys = keys
        self.bus.subscribe_raw(keys.attitude(self.rig, "*"), self._on)

    def _on(self, key: str, payload) -> None:
        parts = self._keys.parse(str(key))
        if parts is None or parts.name is None:
            return
        with self.lock:
            self.first.setdefault(parts.name, time.monotonic() - self.t0)

    def close(self) -> None:
        if self.bus is not None:
            self.bus.close()


def _wait_listening(port: int, deadline: float, proc: subprocess.Popen) -> bool:
    while time.monotonic() < deadline and proc.poll() is None:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


def time_up(rig: str, timeout_s: float, cold: bool) -> dict:
    """One ``triax up``: seconds to every estimator's first estimate (and more, see the
    module's docstring)."""
    variants = compose_variants()
    ports = {p.flag: _free_port() for p in PORTS}
    with tempfile.TemporaryDirectory(prefix="triax-bench-startup-") as tmp:
        env = dict(os.environ)
        if cold:
            env["NUMBA_CACHE_DIR"] = str(Path(tmp) / "numba-cache")
        argv = [*CLI, "up", "--rig", rig, "--out", str(Path(tmp) / "rec"),
                *(x for flag, port in ports.items() for x in (flag, str(port)))]
        lines: list[tuple[float, str]] = []
        t0 = time.monotonic()
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env, start_new_session=True)
        reader = threading.Thread(target=lambda: lines.extend(
            (time.monotonic() - t0, raw.decode(errors="replace").rstrip())
            for raw in proc.stdout), daemon=True)
        reader.start()
        seen = _FirstEstimates(rig, t0)
        try:
            deadline = t0 + timeout_s
            if _wait_listening(ports["--bus-port"], deadline, proc):
                seen.attach(ports["--bus-port"])
            while (time.monotonic() < deadline and proc.poll() is None
                   and not set(variants) <= set(seen.first)):
                time.sleep(0.05)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            seen.close()
            reader.join(timeout=5)
    running = next((t for t, line in lines if "services running" in line), None)
    missing = sorted(set(variants) - set(seen.first))
    return {
        "cold": cold,
        "variants": variants,
        "first_estimate_s": dict(sorted(seen.first.items(), key=lambda kv: kv[1])),
        "all_estimating_s": None if missing else max(seen.first.values()),
        "missing": missing,
        "services_running_s": running,
        "progress_lines": sum(1 for _, line in lines if "compil" in line),
        "exit": proc.returncode,
    }


def bench_startup(runs: int = 5, up_runs: int = 1, cold: bool = False, rig: str = "bench",
                  timeout_s: float = 600.0) -> dict:
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    result = {"load_before": load, "commands": [], "up": []}
    for argv in (["--help"], ["frobnicate"], ["estimate", "--help"]):
        result["commands"].append(time_command(argv, runs))
    for _ in range(up_runs):
        result["up"].append(time_up(rig, timeout_s, cold=False))
    if cold:
        result["up"].append(time_up(rig, timeout_s, cold=True))
    return result


def format_table(result: dict) -> str:
    from triax.services.estimate.bench import _cpu_model

    load = result.get("load_before")
    lines = [f"start-up on {_cpu_model()}" + (f", load {load:.2f} before" if load else ""),
             f"{'what':44s} {'seconds':>8s}  notes"]
    for c in result["commands"]:
        lines.append(f"{'triax ' + ' '.join(c['argv']):44s} {c['median_s']:8.2f}  median of "
                     f"{c['runs']} (min {c['min_s']:.2f}), exit {c['exit']}")
    for up in result["up"]:
        what = f"triax up, {'cold' if up['cold'] else 'warm'}: every estimator estimating"
        total = up["all_estimating_s"]
        shown = f"{total:8.1f}" if total is not None else f"{'—':>8s}"
        slowest = next(reversed(up["first_estimate_s"]), None)
        notes = (f"services running at {up['services_running_s']:.1f} s; " if
                 up["services_running_s"] is not None else "")
        notes += f"last: {slowest}" if slowest else ""
        if up["missing"]:
            notes += f"; no estimate from {', '.join(up['missing'])}"
        if up["cold"]:
            notes += f"; {up['progress_lines']} compile progress lines"
        lines.append(f"{what:44s} {shown}  {notes}")
    return "\n".join(lines)
