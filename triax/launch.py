"""The verbs that run the whole system: ``triax up`` (deploy/compose.yaml as local processes)
and ``triax router`` (a Zenoh router); ``triax status`` is in :mod:`triax.status`.

``triax up`` gives its run an id (``TRIAX_RUN_ID`` for every service: each stamps its messages
with it and takes only its run's, :mod:`triax.sources`), checks everything before it starts
anything (:mod:`triax.preflight`: no other run on its ports, every service's command line and
inputs), then supervises the services (:mod:`triax.supervisor`) until ``--for`` has passed,
Ctrl-C or SIGTERM — or until a service fails with a usage error.
"""

from __future__ import annotations

import argparse
import re
import secrets
import socket
import sys
import threading
import time
from pathlib import Path

from triax.compose import (
    DEFAULT_COMPOSE,
    PORTS,
    load_compose,
    local_env,
    select,
    start_order,
)
from triax.runner import on_stop_signals, port_free_error
from triax.supervisor import USAGE_ERROR, Supervisor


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


def new_run_id(rig: str) -> str:
    """``<rig>-<start time>-<4 hex digits>``: unique on a host, readable in a table."""
    return f"{rig[:36]}-{time.strftime('%Y%m%dT%H%M%S')}-{secrets.token_hex(2)}"


def _print_plan(services) -> None:
    for name in start_order(services):
        svc = services[name]
        deps = ", ".join(f"{d} ({c.removeprefix('service_')})"
                         for d, c in svc.depends_on.items())
        print(f"{name}: {' '.join(svc.command)}" + (f"   [after {deps}]" if deps else ""))


def cmd_up(args: argparse.Namespace) -> int:
    from triax.preflight import check_run
    from triax.schemas.keys import is_name

    args.duration_s = args.for_
    args.run_id = args.run_id or new_run_id(args.rig)
    if args.declination is None:  # the simulated site's, or none known for a real IMU
        from triax.services.ingest.sim import SITE_DECLINATION_DEG

        args.declination = 0.0 if args.port else SITE_DECLINATION_DEG
    if not (is_name(args.run_id) and len(args.run_id) <= 64):
        print(f"triax up: --run-id {args.run_id!r}: at most 64 letters, digits, '_', '-', '.'",
              file=sys.stderr)
        return USAGE_ERROR
    env = local_env(args)
    services = select(load_compose(Path(args.file), env), args)
    if args.dry_run:
        _print_plan(services)
        return 0
    problem = check_run(services, args)
    if problem:
        print(f"triax up: {problem}", file=sys.stderr, flush=True)
        return USAGE_ERROR
    Path(args.out).mkdir(parents=True, exist_ok=True)
    return _supervise(Supervisor(services, env), services, args)


def _supervise(sup: Supervisor, services, args: argparse.Namespace) -> int:
    from triax.bus import BusSettings, open_bus
    from triax.status import HealthWatch

    stop = threading.Event()
    on_stop_signals(stop.set)
    buses = []
    health = None
    code = 0

    def watch():
        _wait_port(args.bus_port, args.timeout)
        buses.append(open_bus(BusSettings(connect=(f"tcp/127.0.0.1:{args.bus_port}",),
                                          mode="client", run_id=args.run_id)))
        return HealthWatch(buses[0], args.rig, args.run_id)

    try:
        health = sup.start(args.timeout, watch)
        if not sup.fatal:
            if "dashboard" in services:
                print(f"triax up: dashboard on http://127.0.0.1:{args.dashboard_port}/",
                      flush=True)
            if "foxglove" in services:
                print(f"triax up: Foxglove/Lichtblick on ws://127.0.0.1:{args.foxglove_port} "
                      "(layout: docs/foxglove-layout.json)", flush=True)
            print(f"triax up: run {args.run_id}: {len(services)} services running; recordings "
                  f"in {Path(args.out).resolve()}" + (f"; stopping after {args.for_:g} s"
                                                      if args.for_ else "; Ctrl-C stops"),
                  flush=True)
        deadline = time.monotonic() + args.for_ if args.for_ else None
        while not stop.is_set() and not sup.fatal and (deadline is None
                                                       or time.monotonic() < deadline):
            sup.check_exits()
            stop.wait(0.2)
        if sup.fatal:
            print(f"triax up: {sup.fatal}; stopping the run", file=sys.stderr, flush=True)
            code = USAGE_ERROR
    except TimeoutError as exc:
        print(f"triax up: {exc}; stopping", file=sys.stderr, flush=True)
        code = 1
    finally:
        sup.stop()
        if health is not None:
            health.close()
        for bus in buses:
            bus.close()
    return code


def check_router(args: argparse.Namespace) -> str | None:
    """A --listen tcp/HOST:PORT that is taken, or None."""
    for ep in args.listen or ():
        m = re.fullmatch(r"tcp/(.+):(\d+)", ep)
        if m:
            problem = port_free_error(m.group(1).strip("[]"), int(m.group(2)), "--listen")
            if problem:
                return problem
    return None


def cmd_router(args: argparse.Namespace) -> int:
    from triax.bus import BusSettings, RouterError, open_router
    from triax.health import HealthFields, HealthReporter

    settings = BusSettings.from_args(args)
    try:
        bus = open_router(settings)
    except RouterError as exc:
        # its port or configuration is wrong: a restart would fail the same way
        print(f"triax router: cannot start: {exc}", file=sys.stderr)
        return USAGE_ERROR
    stop = threading.Event()
    on_stop_signals(stop.set)
    state = ["running"]
    health = HealthReporter(bus, args.rig, "router", lambda: HealthFields(state[0]))
    where = ", ".join(bus.settings.listen) or settings.config_file
    print(f"triax router: listening on {where}", flush=True)
    health.report()
    health.run_every_period(stop).join()
    state[0] = "stopped"
    health.report(final=True)
    bus.close()
    return 0


def register(sub) -> None:
    from triax.bus import add_bus_arguments
    from triax.status import register as register_status

    up = sub.add_parser(
        "up", help="run the whole pipeline (deploy/compose.yaml) as local processes",
        description="Run deploy/compose.yaml's services as local processes — no Docker: a "
        "Zenoh router, the simulated rig (or your IMU with --port), ingest, one estimator "
        "per variant, the evaluator, the MCAP recorder, the dashboard and the Foxglove "
        "bridge. First checks every service's command line and inputs and that no other run "
        "holds its ports (exit 2 with a one-line error otherwise), then starts them in "
        "dependency order, prefixes each log line with the service name, restarts a crashed "
        "service with backoff (a usage error, exit 2, stops the run instead), and on "
        "Ctrl-C/SIGTERM stops them in order (the recorder closes its file); if triax up itself "
        "is killed, each service stops by itself within a second. The run has an id "
        "(printed; --run-id to choose it): its services take only messages of their own run.",
    )
    up.add_argument("--file", default=str(DEFAULT_COMPOSE), help="compose file")
    up.add_argument("--sim", default="TN2-XYZ", metavar="SCENARIO",
                    help="simulated rig scenario (default TN2-XYZ; see triax sim --help)")
    up.add_argument("--port", metavar="DEV", help="read a real IMU on this serial device or "
                    "pyserial URL instead of the simulator")
    from triax.board import add_up_argument

    add_up_argument(up)
    up.add_argument("--variants", help="comma list of estimator variants (default: those in "
                    "the compose file); peers such as vqf need triax[peers]")
    up.add_argument("--out", default="recordings", help="folder for the MCAP recordings (and "
                    "the magnetometer calibrations the run fits)")
    up.add_argument("--mag-cal", default="auto", metavar="auto|off|FILE",
                    help="ingest's magnetometer calibration: 'auto' (default) fits hard and "
                    "soft iron while the sensor turns, 'off', or a file (triax calibrate mag)")
    up.add_argument("--declination", type=float, default=None, metavar="DEG",
                    help="the site's magnetic declination, degrees east, for the evaluator "
                    "(default: the simulated site's 3°; 0 with --port)")
    up.add_argument("--for", dest="for_", type=_duration, metavar="DURATION",
                    help="run this long (30s, 5m, 1h), then stop and exit 0")
    up.add_argument("--rig", default="rig1", help="rig id")
    up.add_argument("--run-id", metavar="RUN",
                    help="the run's id (default <rig>-<start time>-<random>)")
    ports = up.add_argument_group(
        "ports", "on 127.0.0.1; two runs on one host need different ones (triax up refuses "
        "to start on a port another run holds)")
    for port in PORTS:
        names = [port.flag, "--router-port"] if port.service == "router" else [port.flag]
        ports.add_argument(*names, dest=port.dest, type=int, default=port.default,
                           metavar="PORT", help=f"{port.what} (default {port.default}; "
                           f"${port.env} in the compose file)")
    up.add_argument("--timeout", type=float, default=180.0,
                    help="seconds a service may take to report healthy")
    up.add_argument("--dry-run", action="store_true",
                    help="print the services and their order, start nothing")
    up.set_defaults(func=cmd_up)

    register_status(sub)

    router = sub.add_parser(
        "router", help="a Zenoh router for multi-host set-ups (and triax up)",
        description="Run a Zenoh router. Services on other hosts connect to it with "
        "TRIAX_ZENOH_CONNECT=tcp/HOST:7447; with --zenoh-config deploy/zenoh/router-tls.json5 "
        "it requires mutual TLS and applies access control. Exits 2 when it cannot listen.",
    )
    router.add_argument("--rig", default="rig1", help="rig whose health key it reports on")
    add_bus_arguments(router)
    router.set_defaults(func=cmd_router, check=check_router)
