"""``triax dashboard``: the live page (3D model, time plots, RMS and health tables)."""

from __future__ import annotations

import argparse
import sys
import threading

from triax.runner import on_stop_signals, setup_logging

DESCRIPTION = """\
Serve the live dashboard: a 3D model of the IMU oriented by a chosen variant with the reference
as a ghost, roll/pitch/yaw and their errors over the last seconds, the RMS table per variant
(run and window, from triax/<rig>/eval/*) and the services' health (triax/<rig>/health/*).

The page gets its data over Server-Sent Events (GET /events). What the page shows is decimated
to --rate updates per second per variant; a page that falls behind loses the oldest display
events (counted on the page). The bus data itself is never dropped.
"""


def check_dashboard(args) -> str | None:
    """What is wrong with ``triax dashboard``'s inputs before it starts, or None."""
    from triax.runner import port_free_error

    if args.rate <= 0 or args.history <= 0 or args.queue < 1:
        return "--rate, --history and --queue must be positive"
    return port_free_error(args.host, args.port, "--port")


def cmd_dashboard(args) -> int:
    from triax.services.evaluate.dashboard.server import DashboardConfig, DashboardService

    from triax.bus import BusSettings, open_bus

    setup_logging(args.log_level)
    if args.rate <= 0 or args.history <= 0 or args.queue < 1:
        print("triax dashboard: --rate, --history and --queue must be positive", file=sys.stderr)
        return 2
    settings = BusSettings.from_args(args)
    cfg = DashboardConfig(rig=args.rig, host=args.host, port=args.port, rate_hz=args.rate,
                          history_s=args.history, queue_len=args.queue,
                          run_id=settings.run_id, allowed_hosts=tuple(args.allow_host))
    bus = open_bus(settings)
    try:
        service = DashboardService(cfg, bus)
    except OSError as exc:
        bus.close()
        print(f"triax dashboard: cannot serve on {args.host}:{args.port}: {exc}",
              file=sys.stderr)
        return 2
    stop = threading.Event()
    on_stop_signals(stop.set)
    service.start()
    print(f"triax dashboard: {service.url} (triax/{args.rig}/…)", file=sys.stderr, flush=True)
    try:
        stop.wait()
    finally:
        service.stop()
        bus.close()
    return 0


def register(subparsers) -> None:
    from triax.bus import add_bus_arguments

    p = subparsers.add_parser("dashboard", help="live browser dashboard (3D model, plots, RMS)",
                              description=DESCRIPTION,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="port to serve on (default 8080)")
    p.add_argument("--rig", default="rig1", help="rig id (the <rig> in the keys)")
    p.add_argument("--rate", type=float, default=25.0,
                   help="attitude updates per second per variant sent to the page (default 25)")
    p.add_argument("--history", type=float, default=30.0,
                   help="seconds shown in the time plots (default 30)")
    p.add_argument("--queue", type=int, default=2000,
                   help="events queued per page before the oldest are dropped (default 2000)")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="also answer requests for this host name (the page is refused under "
                   "any name but loopback's and the --host address, against DNS rebinding; "
                   "repeatable; '*' = any)")
    p.add_argument("--log-level", default="info", help="logging level (default info)")
    add_bus_arguments(p)
    p.set_defaults(func=cmd_dashboard, check=check_dashboard)
