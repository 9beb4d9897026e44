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
    VARIANTS_ENV,
    load_compose,
    local_env,
    run_variants,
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


def _wait_port(port: int, timeout_s: float, given_up=lambda: False) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not given_up():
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
    problem = _ingest_args(args)
    if problem:
        print(f"triax up: {problem}", file=sys.stderr)
        return USAGE_ERROR
    env = local_env(args)
    every = select(load_compose(Path(args.file), env), args)
    # the run's variants, wherever their estimators run: estimates of others are refused
    env[VARIANTS_ENV] = ",".join(run_variants(every))
    try:
        services = only(every, args.services)
    except ValueError as exc:
        print(f"triax up: {exc}", file=sys.stderr, flush=True)
        return USAGE_ERROR
    if args.router_listen and "router" in services:
        _set_option(services["router"].command, "--listen", args.router_listen)
    if args.dry_run:
        _print_plan(services)
        return 0
    problem = check_run(services, args)
    if problem:
        print(f"triax up: {problem}", file=sys.stderr, flush=True)
        return USAGE_ERROR
    Path(args.out).mkdir(parents=True, exist_ok=True)
    bus = _run_bus(args, services)
    try:
        return _supervise(Supervisor(services, env, bus=bus), services, args)
    finally:
        if bus.credentials is not None:
            bus.credentials.remove()


def only(services: dict, names: str | None) -> dict:
    """The services named in ``names`` (comma list; None: all), without dependencies on the
    others (they run elsewhere)."""
    if not names:
        return services
    wanted = [n for n in names.split(",") if n]
    unknown = [n for n in wanted if n not in services]
    if unknown:
        raise ValueError(f"--services: no service {', '.join(unknown)} in this run (it has "
                         f"{', '.join(services)})")
    chosen = {n: s for n, s in services.items() if n in wanted}
    for svc in chosen.values():
        svc.depends_on = {d: c for d, c in svc.depends_on.items() if d in chosen}
    return chosen


def _set_option(command: list[str], flag: str, value: str) -> None:
    if flag in command:
        command[command.index(flag) + 1] = value
    else:
        command += [flag, value]


def _run_bus(args: argparse.Namespace, services: dict):
    """Where this run's services find the bus, and who they are on it: per-run passwords when
    this ``up`` runs the router without TLS (unless ``--open-bus``), certificates with
    ``--zenoh-config``, whatever the router elsewhere wants with ``--connect``."""
    from triax.supervisor import RunBus

    bus = RunBus(args.connect or f"tcp/127.0.0.1:{args.bus_port}",
                 client_config=args.zenoh_config and str(Path(args.zenoh_config).resolve()),
                 router_config=args.router_config and str(Path(args.router_config).resolve()),
                 router_listen=args.router_listen or f"tcp/127.0.0.1:{args.bus_port}")
    if "router" in services and not (args.open_bus or args.zenoh_config or args.router_config):
        from triax.credentials import RunCredentials

        bus.credentials = RunCredentials(args.bus_port, args.rig, [*services, "up"])
    return bus


def _ingest_args(args: argparse.Namespace) -> str | None:
    """Sets ``args.ingest_args`` (the ingest options given, for its command line) and
    ``args.format``; what is wrong with them, or None."""
    from triax.services.ingest.cli import ingest_passthrough

    args.ingest_args = ingest_passthrough(args, args.ingest_actions)
    args.format = getattr(args, "format", None) or "binary"
    if args.format != "binary" and not args.port:
        return f"--format {args.format} reads your IMU: give its --port (the simulator " \
            "speaks the rig's binary protocol)"
    return None


def _supervise(sup: Supervisor, services, args: argparse.Namespace) -> int:
    from triax.status import HealthWatch

    stop = threading.Event()
    on_stop_signals(stop.set)
    buses = []
    health = None
    code = 0

    def watch():
        if "router" in services:  # unless it has failed meanwhile (a usage error)
            _wait_port(args.bus_port, args.timeout,
                       lambda: sup.check_exits() or sup.fatal is not None)
            if sup.fatal:
                raise TimeoutError(sup.fatal)
        buses.append(_open_watch_bus(sup.bus, args))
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
        print(f"triax up: {exc}; stopping" + ("" if not sup.fatal else " the run"),
              file=sys.stderr, flush=True)
        code = USAGE_ERROR if sup.fatal else 1
    finally:
        sup.stop(health)
        if health is not None:
            health.close()
        for bus in buses:
            bus.close()
    return code


def _open_watch_bus(run_bus, args: argparse.Namespace):
    """triax up's own session (subject ``up``: reads, puts nothing), retried until
    ``--timeout`` (a router on another host may come up later)."""
    import os

    from triax.bus import BusError, BusSettings, open_bus

    creds = run_bus.credentials
    if run_bus.client_config:
        os.environ["TRIAX_CERT_NAME"] = "up"  # its certificate, named in the client config
    settings = BusSettings(connect=(run_bus.connect,), mode="client", run_id=args.run_id,
                           config_file=run_bus.client_config,
                           auth_file=str(creds.auth_file("up")) if creds else None)
    deadline = time.monotonic() + args.timeout
    while True:
        try:
            return open_bus(settings)
        except BusError as exc:
            if time.monotonic() > deadline:
                raise TimeoutError(f"cannot reach the bus at {run_bus.connect}: {exc}") from None
            time.sleep(1.0)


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


def cmd_certs(args: argparse.Namespace) -> int:
    from triax.compose import compose_variants
    from triax.credentials import CredentialError, make_certificates

    variants = [v for v in (args.variants or ",".join(compose_variants())).split(",") if v]
    services = ["sim", "ingest", *(f"estimate-{v}" for v in variants), "evaluator",
                "recorder", "dashboard", "foxglove", *(args.service or ())]
    try:
        config = make_certificates(Path(args.dir), args.rig, services, args.host or (),
                                   args.days)
    except CredentialError as exc:
        print(f"triax certs: {exc}", file=sys.stderr)
        return 1
    made = sorted(p.stem for p in Path(args.dir).glob("*.pem") if p.stem != "ca")
    print(f"triax certs: a CA and certificates for {', '.join(made)} in "
          f"{Path(args.dir).resolve()}; the router's configuration: {config}")
    return 0


def register(sub) -> None:
    from triax.bus import add_bus_arguments
    from triax.status import register as register_status

    up = sub.add_parser(
        "up", help="run the whole pipeline (deploy/compose.yaml) as local processes",
        description="Run deploy/compose.yaml's services as local processes — no Docker: a "
        "Zenoh router, the simulated rig (or your IMU with --port), ingest, one estimator "
        "per variant, the evaluator, the MCAP recorder, the dashboard and the Foxglove "
        "bridge. First checks every service's command line and inputs, that its ports are "
        "all different and that no other run holds them (exit 2 with a one-line error "
        "otherwise), then starts them in "
        "dependency order, prefixes each log line with the service name, restarts a crashed "
        "service with backoff (a usage error, exit 2, stops the run instead), and on "
        "Ctrl-C/SIGTERM stops them in data-flow order, each once the services still running "
        "have acknowledged the ends of its streams, the recorder and the router last (the "
        "recording holds every service's last messages); if triax up itself "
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
    from triax.services.ingest.cli import add_ingest_options

    ingest = up.add_argument_group(
        "ingest", "passed to triax ingest as given (see triax ingest --help and "
        "docs/inputs.md): your IMU's --format and its options")
    up.set_defaults(ingest_actions=add_ingest_options(ingest, passthrough=True))
    where = up.add_argument_group(
        "several hosts", "one run over several machines: each runs `triax up --services …` "
        "with the same --run-id (docs/deploy.md, 'Across machines')")
    where.add_argument("--services", metavar="A,B,…",
                       help="run only these of the compose file's services (the others run "
                       "elsewhere); e.g. sim,ingest")
    where.add_argument("--connect", metavar="ENDPOINT",
                       help="the bus every service connects to, e.g. tls/10.0.0.1:7447 "
                       "(default tcp/127.0.0.1:--bus-port, the router this up starts)")
    where.add_argument("--zenoh-config", metavar="FILE",
                       help="every service's Zenoh client configuration, e.g. "
                       "deploy/zenoh/client-tls.json5 (with $TRIAX_CERTS: each service uses "
                       "the certificate named as itself, from triax certs)")
    where.add_argument("--router-config", metavar="FILE",
                       help="the router's configuration, e.g. CERTS/router-tls.json5 (triax "
                       "certs)")
    where.add_argument("--router-listen", metavar="ENDPOINT",
                       help="where the router listens, e.g. tls/0.0.0.0:7447 (default "
                       "tcp/127.0.0.1:--bus-port)")
    up.add_argument("--open-bus", action="store_true",
                    help="no authentication on the run's router: any local process may "
                    "connect and publish (by default every service has a password of its own "
                    "for this run and may put only its own keys; docs/deploy.md)")
    up.add_argument("--timeout", type=float, default=180.0,
                    help="seconds a service may take to report healthy")
    up.add_argument("--dry-run", action="store_true",
                    help="print the services and their order, start nothing")
    up.set_defaults(func=cmd_up)

    register_status(sub)

    certs = sub.add_parser(
        "certs", help="a CA and one TLS certificate per service, and the router's rules",
        description="Make test certificates for a multi-host run with mutual TLS: a CA "
        "(kept in DIR: a real deployment keeps its key elsewhere), a router certificate valid "
        "for --host names, one certificate per service whose common name is the service "
        "(ingest, estimate-<variant>, evaluator …, and up/reader for triax status), and "
        "DIR/router-tls.json5: the router's TLS and access control, each service putting "
        "only its own keys (docs/deploy.md). Needs openssl.")
    certs.add_argument("dir", metavar="DIR", help="folder for the keys and certificates")
    certs.add_argument("--rig", default="rig1", help="the rig whose keys the rules name")
    certs.add_argument("--variants", help="the estimators' variants (default: the compose "
                       "file's)")
    certs.add_argument("--host", action="append", metavar="NAME",
                       help="a name or address the router is reached by (repeatable)")
    certs.add_argument("--service", action="append", metavar="NAME",
                       help="another subject with a certificate (health only; repeatable)")
    certs.add_argument("--days", type=int, default=365, help="validity (default 365)")
    certs.set_defaults(func=cmd_certs)

    router = sub.add_parser(
        "router", help="a Zenoh router for multi-host set-ups (and triax up)",
        description="Run a Zenoh router. Services on other hosts connect to it with "
        "TRIAX_ZENOH_CONNECT=tcp/HOST:7447; with --zenoh-config CERTS/router-tls.json5 "
        "(triax certs) it requires mutual TLS and keeps each service to its own keys. Exits 2 "
        "when it cannot listen.",
    )
    router.add_argument("--rig", default="rig1", help="rig whose health key it reports on")
    add_bus_arguments(router)
    router.set_defaults(func=cmd_router, check=check_router)
