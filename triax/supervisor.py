"""The supervisor of ``triax up``: runs the compose services as local processes.

Services start in dependency order; a dependency with ``condition: service_healthy`` is waited
for until its health message (of this run) says it is running. Every log line is prefixed with
the service's name. A service that exits is restarted with exponential backoff (``restart:
on-failure`` only after a failure) — except after a usage error (exit 2: its command line or
its inputs are wrong, and a restart would fail the same way), which stops the run
(:attr:`Supervisor.fatal` says why). Stopping goes in data-flow order — the sources first, then
the estimators, the evaluator … — the recorder and the router last, and after each service it
waits until the services still running have acknowledged the ends of the streams it published
(its final health lists them): so the recording holds every service's last messages.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from triax.compose import Service, start_order
from triax.runner import SUPERVISOR_PID_ENV

SOURCES = ("ingest", "sim")  # stopped first so that everything downstream drains
#: stopped last, in this order: the recorder takes everyone's last messages, the router carries
#: them to it
LAST = ("recorder", "router")
#: without a health watch: how long the pipeline is given to drain after the sources stopped
BLIND_DRAIN_S = 2.0
#: how long a stopped service's final health report is waited for (it is sent before it exits)
FINAL_WAIT_S = 2.0
USAGE_ERROR = 2  # argparse's exit code, and every triax verb's for bad arguments or inputs


@dataclass
class RunBus:
    """How a run's services reach its bus: the endpoint they connect to (compose names the
    router by host name; ``triax up`` says where it is), a Zenoh configuration for every
    client (TLS: ``TRIAX_CERT_NAME`` is then the service's name, its certificate), the
    router's own configuration and listen endpoint, and the run's passwords (one per service,
    :class:`~triax.credentials.RunCredentials`)."""

    connect: str
    client_config: str | None = None
    router_config: str | None = None
    router_listen: str | None = None
    credentials: object = None

    def env_for(self, name: str) -> dict[str, str | None]:
        """The bus settings of service ``name`` (None: unset)."""
        creds = self.credentials
        if name == "router":
            config = str(creds.router_config) if creds is not None else self.router_config
            return {"TRIAX_ZENOH_CONNECT": None, "TRIAX_ZENOH_MODE": None,
                    "TRIAX_ZENOH_AUTH": None, "TRIAX_ZENOH_CONFIG": config,
                    "TRIAX_ROUTER_LISTEN": self.router_listen}
        env: dict[str, str | None] = {"TRIAX_ZENOH_CONNECT": self.connect}
        if self.client_config:
            env.update(TRIAX_ZENOH_CONFIG=self.client_config, TRIAX_CERT_NAME=name)
        if creds is not None:  # its own password only, in a file only this user can read
            env["TRIAX_ZENOH_AUTH"] = str(creds.auth_file(name))
        return env


@dataclass
class Proc:
    service: Service
    popen: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    next_start: float = 0.0
    launched: bool = False  # started once; from then on supervised
    finished: bool = False  # exited for good (e.g. the sim after its run)
    tail: deque = field(default_factory=lambda: deque(maxlen=5))  # its last output lines
    pump: threading.Thread | None = None  # copies its output to ours


class Supervisor:
    BACKOFF_MAX_S = 30.0
    STABLE_S = 60.0

    def __init__(self, services: dict[str, Service], env: dict[str, str], log=print,
                 bus: RunBus | None = None):
        self.services = services
        self.env = env
        self.bus = bus or RunBus(f"tcp/127.0.0.1:{env['TRIAX_ROUTER_PORT']}")
        self.order = start_order(services)
        self.procs = {n: Proc(services[n]) for n in self.order}
        self.log = log
        self.stopping = False
        self.fatal: str | None = None  #: why the run must stop (a service's usage error)
        self._out_lock = threading.Lock()

    # -- processes ---------------------------------------------------------------------------

    def _argv(self, svc: Service) -> list[str]:
        cmd = list(svc.command)
        if cmd and cmd[0] == "triax":  # the same interpreter and package as this process;
            # -P: never import from the current folder (a stray http.py there is not ours)
            cmd = [sys.executable, "-P", "-m", "triax.cli", *cmd[1:]]
        return cmd

    def spawn(self, name: str) -> None:
        proc = self.procs[name]
        env = dict(self.env)
        env.update(proc.service.environment)
        env["PYTHONUNBUFFERED"] = "1"
        env[SUPERVISOR_PID_ENV] = str(os.getpid())  # a service stops when this process is gone
        env.pop("PYTHONSTARTUP", None)
        for k, v in self.bus.env_for(name).items():
            if v is None:
                env.pop(k, None)
            else:
                env[k] = v
        proc.popen = subprocess.Popen(
            self._argv(proc.service), env=env, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
        )
        proc.started_at = time.monotonic()
        proc.launched = True
        proc.pump = threading.Thread(target=self._pump, args=(name, proc.popen, proc.tail),
                                     daemon=True)
        proc.pump.start()
        self._say(name, f"started (pid {proc.popen.pid})")

    def _pump(self, name: str, popen: subprocess.Popen, tail: deque) -> None:
        for raw in popen.stdout:
            line = raw.decode(errors="replace").rstrip("\n")
            tail.append(line)
            self._say(name, line)

    def _say(self, name: str, line: str) -> None:
        width = max(len(n) for n in self.procs)
        with self._out_lock:
            self.log(f"{name:>{width}} | {line}")

    def check_exits(self) -> None:
        """Restart services that exited, with backoff; called periodically."""
        now = time.monotonic()
        for name, proc in self.procs.items():
            if not proc.launched or proc.finished or self.stopping:
                continue
            if proc.popen is None:
                if now >= proc.next_start:
                    self.spawn(name)
                continue
            code = proc.popen.poll()
            if code is None:
                continue
            proc.popen.wait()
            proc.popen = None
            policy = proc.service.restart
            if code == USAGE_ERROR:
                proc.finished = True
                if proc.pump is not None:
                    proc.pump.join(timeout=2.0)  # its last words, still in the pipe
                said = next((ln for ln in reversed(proc.tail) if ln.strip()), "")
                self.fatal = f"{name} exited with a usage error ({code}): {said}".rstrip(": ")
                self._say(name, f"exited ({code}): a usage error; not restarted")
                continue
            if policy == "no" or (policy == "on-failure" and code == 0):
                proc.finished = True
                self._say(name, f"exited ({code}); not restarted (restart: {policy})")
                continue
            if now - proc.started_at > self.STABLE_S:
                proc.restarts = 0
            delay = min(self.BACKOFF_MAX_S, 2.0 ** proc.restarts)
            proc.restarts += 1
            proc.next_start = now + delay
            self._say(name, f"exited ({code}); restarting in {delay:.0f} s")

    # -- start and stop ----------------------------------------------------------------------

    def start(self, timeout_s: float, health_factory):
        """Spawn every service in order, each after its ``service_healthy`` dependencies
        report running; the health watch is opened when first needed (after the router).
        Returns the watch (or None); stops early when a service has a usage error."""
        health = None
        for name in self.order:
            for dep, cond in self.services[name].depends_on.items():
                if cond != "service_healthy":
                    continue
                if health is None:
                    health = health_factory()
                if not self._wait_ready(dep, health, timeout_s):
                    return health
            self.check_exits()
            if self.fatal:
                return health
            self.spawn(name)
        return health

    def _wait_ready(self, name: str, health, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        said = False
        while not health.ready(name):
            self.check_exits()
            if self.fatal:
                return False
            if time.monotonic() > deadline:
                raise TimeoutError(f"{name} did not report healthy within {timeout_s:.0f} s")
            if not said:
                self._say(name, "waiting until healthy …")
                said = True
            time.sleep(0.1)
        if said:
            self._say(name, "healthy")
        return True

    def stop_order(self) -> tuple[list[str], list[str]]:
        """``(sources, rest)``: the sources (ingest before the sim it reads), then the rest in
        data-flow order — a producer before what consumes it (start order: the evaluator
        depends on the estimators) — and :data:`LAST` last, so that every service's last
        messages (an estimator's stream end, the evaluator's final errors, each one's
        ``stopped`` health) are recorded."""
        sources = [n for n in reversed(self.order) if n in SOURCES]
        rest = [n for n in self.order if n not in SOURCES and n not in LAST]
        return sources, rest + [n for n in LAST if n in self.order]

    def stop(self, health=None, drain_s: float = 10.0, grace_s: float = 10.0) -> None:
        """Stop every service in :meth:`stop_order`. With ``health`` (this run's
        :class:`~triax.status.HealthWatch`), after each one but :data:`LAST`, wait until every
        service still running that takes a stream it ended has acknowledged that end
        (:meth:`await_acks`): what it published is processed before the next one stops. These
        waits share ``drain_s`` (a consumer that lost an end — a display drops under load —
        cannot hold the stop up for longer). Without, :data:`BLIND_DRAIN_S` after the
        sources."""
        self.stopping = True
        sources, rest = self.stop_order()
        deadline = time.monotonic() + drain_s
        for name in sources + rest:
            self._stop_one(name, grace_s)
            left = deadline - time.monotonic()
            if name in LAST:
                continue
            if health is not None and left > 0:
                self.await_acks(name, health, left)
            elif health is None and sources and name == sources[-1]:
                time.sleep(BLIND_DRAIN_S)

    def await_acks(self, name: str, health, timeout_s: float) -> bool:
        """After ``name`` stopped: wait until its final health has come (it lists the stream
        ends it published, ``ended_<stream>``) and every running service that reports taking
        one of those streams (``in_<stream>``) has acknowledged its end. False, said, when
        ``timeout_s`` passed first, or no final report came within :data:`FINAL_WAIT_S` (it
        crashed). True at once for a service never heard on the bus."""
        from triax.status import health_ends, stream_report

        if not self.procs[name].launched or \
                not any(s == name for _, s in health.snapshot()):
            return True  # never ran, or is not on the bus (the sim: a serial device)
        start = time.monotonic()
        while True:
            snap = health.snapshot()
            final = [seen.msg for (_, s), seen in snap.items()
                     if s == name and seen.msg.state in ("stopped", "error")]
            if final:
                ends = health_ends(final[-1])
                running = {k: v for k, v in snap.items() if k[1] != name and self._running(k[1])}
                report = stream_report(running, ends)
                if report.complete:
                    return True
            waited = time.monotonic() - start
            if waited >= timeout_s or (not final and waited >= FINAL_WAIT_S):
                self._say(name, f"after {waited:.1f} s, " + (
                    "not all of its stream ends were acknowledged: " + report.describe()
                    if final else "no final health report came; stopping the next"))
                return False
            time.sleep(0.05)

    def _running(self, name: str) -> bool:
        proc = self.procs.get(name)
        return proc is not None and proc.popen is not None and proc.popen.poll() is None

    def _stop_one(self, name: str, grace_s: float) -> None:
        popen = self.procs[name].popen
        if popen is None or popen.poll() is not None:
            return
        for sig, wait in ((signal.SIGINT, grace_s), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            try:
                os.killpg(popen.pid, sig)
            except ProcessLookupError:
                break
            try:
                popen.wait(timeout=wait)
                break
            except subprocess.TimeoutExpired:
                self._say(name, f"still running after {signal.Signals(sig).name}")
        self._say(name, f"stopped ({popen.returncode})")
