"""Running the whole system: ``triax up`` (deploy/compose.yaml as local processes),
``triax status`` (the services' health) and ``triax router`` (a Zenoh router).

``triax up`` reads the same compose file Docker would: each service's ``command``,
``environment``, ``depends_on`` and ``restart``. ``${NAME:-default}`` is substituted from the
environment, with local defaults (every host is 127.0.0.1). Services start in dependency order;
a dependency with ``condition: service_healthy`` is waited for until its health message says
it is running. Every log line is prefixed with the service's name. A service that exits is
restarted with exponential backoff (``restart: on-failure`` only after a failure); Ctrl-C or
SIGTERM stops the sources first, lets the pipeline drain, then stops the rest in reverse
dependency order, so the recorder closes its file last.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_COMPOSE = Path(__file__).resolve().parents[1] / "deploy" / "compose.yaml"
SOURCES = ("ingest", "sim")  # stopped first so that everything downstream drains
READY_STATES = ("running", "waiting", "idle")  # subscribed and able to take data
ESTIMATOR_PREFIX = "estimate-"

_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


# ---------------------------------------------------------------------------------------------
# The compose file


@dataclass
class Service:
    name: str
    command: list[str]
    environment: dict[str, str] = field(default_factory=dict)
    depends_on: dict[str, str] = field(default_factory=dict)  # name → condition
    restart: str = "unless-stopped"
    healthcheck: bool = False


def substitute(value, env: dict[str, str]):
    """Compose-style ``${NAME}`` / ``${NAME:-default}`` substitution, recursively."""
    if isinstance(value, str):
        return _VAR.sub(lambda m: env.get(m.group(1)) or (m.group(2) or ""), value)
    if isinstance(value, list):
        return [substitute(v, env) for v in value]
    if isinstance(value, dict):
        return {k: substitute(v, env) for k, v in value.items()}
    return value


def load_compose(path: Path, env: dict[str, str]) -> dict[str, Service]:
    import yaml

    try:
        doc = yaml.safe_load(Path(path).read_text())
    except FileNotFoundError:
        raise SystemExit(f"triax up: compose file {path} not found (give --file)") from None
    services = {}
    for name, spec in (doc or {}).get("services", {}).items():
        spec = substitute(spec, env)
        command = spec.get("command")
        if isinstance(command, str):
            command = command.split()
        if not command:
            raise SystemExit(f"triax up: service {name} has no command in {path}")
        deps = spec.get("depends_on") or {}
        if isinstance(deps, list):
            deps = {d: "service_started" for d in deps}
        else:
            deps = {d: (c or {}).get("condition", "service_started") for d, c in deps.items()}
        services[name] = Service(
            name=name,
            command=[str(c) for c in command],
            environment={k: str(v) for k, v in (spec.get("environment") or {}).items()},
            depends_on=deps,
            restart=str(spec.get("restart", "no")),
            healthcheck="healthcheck" in spec,
        )
    return services


def start_order(services: dict[str, Service]) -> list[str]:
    """Topological order (dependencies first), stable in file order; cycles are an error."""
    order: list[str] = []
    state: dict[str, int] = {}

    def visit(name: str, path: tuple[str, ...]) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            raise SystemExit(f"triax up: dependency cycle {' → '.join((*path, name))}")
        state[name] = 1
        for dep in services[name].depends_on:
            if dep in services:
                visit(dep, (*path, name))
        state[name] = 2
        order.append(name)

    for name in services:
        visit(name, ())
    return order


def local_env(args: argparse.Namespace) -> dict[str, str]:
    """The settings ``triax up`` gives the compose file: everything on this host."""
    env = dict(os.environ)
    env.update(
        TRIAX_ROUTER_HOST="127.0.0.1",
        TRIAX_ROUTER_BIND="127.0.0.1",
        TRIAX_ROUTER_PORT=str(args.router_port),
        TRIAX_SIM_BIND="127.0.0.1",
        TRIAX_SIM_PORT=str(args.sim_port),
        TRIAX_DASHBOARD_BIND="127.0.0.1",
        TRIAX_DASHBOARD_PORT=str(args.dashboard_port),
        TRIAX_OUT=str(Path(args.out).resolve()),
        TRIAX_RIG=args.rig,
        TRIAX_SIM_SCENARIO=args.sim,
        TRIAX_INGEST_PORT=args.port or f"socket://127.0.0.1:{args.sim_port}",
    )
    if args.duration_s is not None:
        # the simulated run outlasts --for, so the end is the shutdown, not the sim's last sample
        env["TRIAX_SIM_DURATION"] = str(int(args.duration_s + 120))
    return env


def select(services: dict[str, Service], args: argparse.Namespace) -> dict[str, Service]:
    """Apply --port (no simulator) and --variants (the estimator set) to the compose services."""
    chosen = dict(services)
    if args.port:
        chosen.pop("sim", None)
    if args.variants:
        wanted = [v for v in args.variants.split(",") if v]
        template = next((s for n, s in chosen.items() if n.startswith(ESTIMATOR_PREFIX)), None)
        for name in [n for n in chosen if n.startswith(ESTIMATOR_PREFIX)]:
            if name[len(ESTIMATOR_PREFIX):] not in wanted:
                chosen.pop(name)
        for variant in wanted:
            name = ESTIMATOR_PREFIX + variant
            if name not in chosen:
                if template is None:
                    raise SystemExit("triax up: the compose file has no estimator to copy")
                chosen[name] = _estimator_like(template, variant)
    for svc in chosen.values():
        svc.depends_on = {d: c for d, c in svc.depends_on.items() if d in chosen}
    if "ingest" in chosen:  # the source waits for every estimator, whichever the selection
        for name in chosen:
            if name.startswith(ESTIMATOR_PREFIX):
                chosen["ingest"].depends_on.setdefault(name, "service_healthy")
    return chosen


def _estimator_like(template: Service, variant: str) -> Service:
    """A copy of an estimator service running another variant."""
    command = list(template.command)
    command[command.index("--variant") + 1] = variant
    return Service(ESTIMATOR_PREFIX + variant, command, dict(template.environment),
                   dict(template.depends_on), template.restart, template.healthcheck)


# ---------------------------------------------------------------------------------------------
# Health, as seen on the bus


class HealthWatch:
    """Collects ServiceHealth messages of one rig (``triax/<rig>/health/*``)."""

    def __init__(self, bus, rig: str):
        from triax.bus import keys
        from triax.schemas.health import ServiceHealth

        self.latest: dict[str, tuple[float, object]] = {}
        self._lock = threading.Lock()
        self._bus = bus  # the session lives as long as the watch
        self._sub = bus.subscribe(ServiceHealth, keys.health(rig, "*"), self._on)

    def _on(self, msg) -> None:
        with self._lock:
            self.latest[msg.service] = (time.monotonic(), msg)

    def ready(self, service: str, max_age_s: float = 3.0) -> bool:
        with self._lock:
            seen = self.latest.get(service)
        return (seen is not None and time.monotonic() - seen[0] <= max_age_s
                and seen[1].state in READY_STATES)

    def snapshot(self) -> dict[str, tuple[float, object]]:
        with self._lock:
            return dict(self.latest)

    def close(self) -> None:
        self._sub.close()


def _bus_for(connect: str):
    from triax.bus import BusSettings, open_bus

    return open_bus(BusSettings(connect=(connect,), mode="client"))


# ---------------------------------------------------------------------------------------------
# The supervisor


@dataclass
class Proc:
    service: Service
    popen: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    next_start: float = 0.0
    launched: bool = False  # started once; from then on supervised
    finished: bool = False  # exited for good (e.g. the sim after its run)


class Supervisor:
    BACKOFF_MAX_S = 30.0
    STABLE_S = 60.0

    def __init__(self, services: dict[str, Service], env: dict[str, str], log=print):
        self.services = services
        self.env = env
        self.order = start_order(services)
        self.procs = {n: Proc(services[n]) for n in self.order}
        self.log = log
        self.stopping = False
        self._out_lock = threading.Lock()

    # -- processes ---------------------------------------------------------------------------

    def _argv(self, svc: Service) -> list[str]:
        cmd = list(svc.command)
        if cmd and cmd[0] == "triax":  # the same interpreter and package as this process
            cmd = [sys.executable, "-m", "triax.cli", *cmd[1:]]
        return cmd

    def spawn(self, name: str) -> None:
        proc = self.procs[name]
        env = dict(self.env)
        env.update(proc.service.environment)
        env.update(  # compose points services at the router by host name: here it is local
            TRIAX_ZENOH_CONNECT=f"tcp/127.0.0.1:{self.env['TRIAX_ROUTER_PORT']}",
            PYTHONUNBUFFERED="1",
        )
        if name == "router":
            env.pop("TRIAX_ZENOH_CONNECT", None)
            env.pop("TRIAX_ZENOH_MODE", None)
        proc.popen = subprocess.Popen(
            self._argv(proc.service), env=env, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
        )
        proc.started_at = time.monotonic()
        proc.launched = True
        threading.Thread(target=self._pump, args=(name, proc.popen), daemon=True).start()
        self._say(name, f"started (pid {proc.popen.pid})")

    def _pump(self, name: str, popen: subprocess.Popen) -> None:
        for raw in popen.stdout:
            self._say(name, raw.decode(errors="replace").rstrip("\n"))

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
            proc.popen = None
            policy = proc.service.restart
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

    def start(self, timeout_s: float, health_factory) -> HealthWatch | None:
        """Spawn every service in order, each after its ``service_healthy`` dependencies
        report running; the health watch is opened when first needed (after the router)."""
        health = None
        for name in self.order:
            for dep, cond in self.services[name].depends_on.items():
                if cond != "service_healthy":
                    continue
                if health is None:
                    health = health_factory()
                self._wait_ready(dep, health, timeout_s)
            self.spawn(name)
        return health

    def _wait_ready(self, name: str, health: HealthWatch, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        said = False
        while not health.ready(name):
            self.check_exits()
            if time.monotonic() > deadline:
                raise TimeoutError(f"{name} did not report healthy within {timeout_s:.0f} s")
            if not said:
                self._say(name, "waiting until healthy …")
                said = True
            time.sleep(0.1)
        if said:
            self._say(name, "healthy")

    def stop(self, drain_s: float = 2.0, grace_s: float = 10.0) -> None:
        self.stopping = True
        sources = [n for n in reversed(self.order) if n in SOURCES]
        rest = [n for n in reversed(self.order) if n not in SOURCES]
        for name in sources:
            self._stop_one(name, grace_s)
        if sources:
            time.sleep(drain_s)
        for name in rest:
            self._stop_one(name, grace_s)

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


# ---------------------------------------------------------------------------------------------
# Verbs


def _duration(text: str) -> float:
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*(s|m|h)?\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"not a duration: {text!r} (e.g. 30s, 5m, 1h)")
    return float(m.group(1)) * {"s": 1, "m": 60, "h": 3600, None: 1}[m.group(2)]


def _wait_port(port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout_s:.0f} s")


def cmd_up(args: argparse.Namespace) -> int:
    args.duration_s = args.for_
    env = local_env(args)
    services = select(load_compose(Path(args.file), env), args)
    if args.dry_run:
        for name in start_order(services):
            svc = services[name]
            deps = ", ".join(f"{d} ({c.removeprefix('service_')})"
                             for d, c in svc.depends_on.items())
            print(f"{name}: {' '.join(svc.command)}" + (f"   [after {deps}]" if deps else ""))
        return 0
    Path(args.out).mkdir(parents=True, exist_ok=True)
    sup = Supervisor(services, env)
    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    health = None
    code = 0
    try:
        def factory():
            _wait_port(args.router_port, args.timeout)
            return HealthWatch(_bus_for(f"tcp/127.0.0.1:{args.router_port}"), args.rig)

        health = sup.start(args.timeout, factory)
        if "dashboard" in services:
            print(f"triax up: dashboard on http://127.0.0.1:{args.dashboard_port}/", flush=True)
        print(f"triax up: {len(services)} services running; recordings in "
              f"{Path(args.out).resolve()}" + (f"; stopping after {args.for_:g} s"
                                                if args.for_ else "; Ctrl-C stops"), flush=True)
        deadline = time.monotonic() + args.for_ if args.for_ else None
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            sup.check_exits()
            stop.wait(0.2)
    except TimeoutError as exc:
        print(f"triax up: {exc}; stopping", file=sys.stderr, flush=True)
        code = 1
    finally:
        sup.stop()
        if health is not None:
            health.close()
        for s, h in old.items():
            signal.signal(s, h)
    return code


def cmd_status(args: argparse.Namespace) -> int:
    from triax.bus import BusSettings, open_bus

    settings = BusSettings.from_args(args)
    if not settings.explicit:
        settings = BusSettings(connect=("tcp/127.0.0.1:7447",), mode="client")
    with open_bus(settings) as bus:
        watch = HealthWatch(bus, args.rig)
        if args.check:
            deadline = time.monotonic() + args.timeout
            while time.monotonic() < deadline:
                if watch.ready(args.check):
                    return 0
                time.sleep(0.1)
            return 1
        if args.once:
            time.sleep(args.timeout)
            print(format_status(watch.snapshot()))
            return 0
        try:
            while True:
                time.sleep(1.0)
                text = format_status(watch.snapshot())
                if sys.stdout.isatty():
                    sys.stdout.write("\x1b[H\x1b[2J")
                print(text, flush=True)
        except KeyboardInterrupt:
            return 0
        finally:
            watch.close()


def format_status(snapshot: dict) -> str:
    if not snapshot:
        return "no health messages yet (is the pipeline running? see triax up)"
    rows = [f"{'service':24s} {'state':12s} {'rate Hz':>9s} {'latency ms':>11s} "
            f"{'errors':>7s} {'last seen':>10s}  last error"]
    now = time.monotonic()
    for name in sorted(snapshot):
        seen, msg = snapshot[name]
        rate = max(msg.rates_hz.values(), default=0.0)
        latency = msg.counters.get("latency_p50_us")
        lat = f"{latency / 1000:11.2f}" if latency is not None else f"{'—':>11s}"
        errors = sum(v for k, v in msg.counters.items()
                     if any(w in k for w in ("error", "invalid", "dropped", "failed", "lost")))
        rows.append(f"{name:24s} {msg.state:12s} {rate:9.1f} {lat} {errors:7d} "
                    f"{now - seen:9.1f}s  {msg.last_error or ''}")
    return "\n".join(rows)


def cmd_router(args: argparse.Namespace) -> int:
    import json

    import zenoh

    from triax.bus import Bus, BusSettings, error_text, keys
    from triax.schemas.health import ServiceHealth

    settings = BusSettings.from_args(args)
    listen = settings.listen or (() if settings.config_file else ("tcp/127.0.0.1:7447",))
    cfg = BusSettings(listen=listen, config_file=settings.config_file).zenoh_config()
    cfg.insert_json5("mode", json.dumps("router"))
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        print(f"triax router: cannot start: {error_text(exc)}", file=sys.stderr)
        return 1
    bus = Bus(session, settings)
    pub = bus.publisher(ServiceHealth, keys.health(args.rig, "router"), data=False)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    t0 = time.monotonic()
    seq = 0
    print(f"triax router: listening on {', '.join(listen) or settings.config_file}", flush=True)
    while not stop.is_set():
        pub.put(ServiceHealth.stamped(rig=args.rig, seq=seq, service="router",
                                      state="running", started_s=t0))
        seq += 1
        stop.wait(1.0)
    session.close()
    return 0


def register(sub) -> None:
    from triax.bus import add_bus_arguments

    up = sub.add_parser(
        "up", help="run the whole pipeline (deploy/compose.yaml) as local processes",
        description="Run deploy/compose.yaml's services as local processes — no Docker: a "
        "Zenoh router, the simulated rig (or your IMU with --port), ingest, one estimator per "
        "variant, the evaluator, the MCAP recorder and the dashboard. Starts them in dependency "
        "order, prefixes each log line with the service name, restarts a crashed service with "
        "backoff, and on Ctrl-C/SIGTERM stops them in order (the recorder closes its file).",
    )
    up.add_argument("--file", default=str(DEFAULT_COMPOSE), help="compose file")
    up.add_argument("--sim", default="TN2-XYZ", metavar="SCENARIO",
                    help="simulated rig scenario (default TN2-XYZ; see triax sim --help)")
    up.add_argument("--port", metavar="DEV", help="read a real IMU on this serial device or "
                    "pyserial URL instead of the simulator")
    up.add_argument("--variants", help="comma list of estimator variants (default: those in "
                    "the compose file); peers such as vqf need triax[peers]")
    up.add_argument("--out", default="recordings", help="folder for the MCAP recordings")
    up.add_argument("--for", dest="for_", type=_duration, metavar="DURATION",
                    help="run this long (30s, 5m, 1h), then stop and exit 0")
    up.add_argument("--rig", default="rig1", help="rig id")
    up.add_argument("--router-port", type=int, default=7447)
    up.add_argument("--sim-port", type=int, default=5760)
    up.add_argument("--dashboard-port", type=int, default=8080)
    up.add_argument("--timeout", type=float, default=180.0,
                    help="seconds a service may take to report healthy")
    up.add_argument("--dry-run", action="store_true",
                    help="print the services and their order, start nothing")
    up.set_defaults(func=cmd_up)

    status = sub.add_parser(
        "status", help="live table of the running services, from their health messages",
        description="Subscribe to triax/<rig>/health/* and show each service's state, rate, "
        "latency, error count and when it was last heard from.",
    )
    status.add_argument("--rig", default="rig1")
    status.add_argument("--once", action="store_true",
                        help="listen for --timeout seconds, print one table, exit")
    status.add_argument("--check", metavar="SERVICE",
                        help="exit 0 if SERVICE reports running within --timeout s, else 1 "
                        "(container health checks)")
    status.add_argument("--timeout", type=float, default=3.0)
    add_bus_arguments(status)
    status.set_defaults(func=cmd_status)

    router = sub.add_parser(
        "router", help="a Zenoh router for multi-host set-ups (and triax up)",
        description="Run a Zenoh router. Services on other hosts connect to it with "
        "TRIAX_ZENOH_CONNECT=tcp/HOST:7447; with --zenoh-config deploy/zenoh/router-tls.json5 "
        "it requires mutual TLS and applies access control.",
    )
    router.add_argument("--rig", default="rig1", help="rig whose health key it reports on")
    add_bus_arguments(router)
    router.set_defaults(func=cmd_router)
