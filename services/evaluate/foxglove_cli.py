"""``triax foxglove``: the live bus for Foxglove and Lichtblick over WebSocket."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from triax.runner import port_free_error, serve, setup_logging

DESCRIPTION = """\
Serve the rig's bus live to Foxglove or Lichtblick: open the app, "Open connection" →
Foxglove WebSocket → ws://127.0.0.1:8765, and import docs/foxglove-layout.json (or the one
--layout writes). The channels, encodings and schemas are those of the MCAP recordings
(docs/recording.md): every bus key as JSON, foxglove.FrameTransform per variant and for the
reference (/tf/<rig>/…, world → ned on /tf/static), Euler angles and errors in degrees
(/euler_deg/…, /euler_err_deg/…) and the RMS table (/rms/<rig>). Built on the official
foxglove-sdk (WebSocket subprotocol foxglove.sdk.v1, the v1 protocol under its new name).
Messages of one source per key only (in a run: its own); the rest are counted in health.
"""


def check_foxglove(args) -> str | None:
    """What is wrong with ``triax foxglove``'s inputs before it starts, or None."""
    if args.layout:
        return None
    return port_free_error(args.host, args.port, "--port")


def cmd_foxglove(args) -> int:
    from triax.bus import BusSettings, open_bus

    from .foxglove_bridge import BridgeConfig, FoxgloveBridge
    from .foxglove_layout import layout

    if args.layout:
        variants = [v for v in args.variants.split(",") if v]
        Path(args.layout).write_text(layout(args.rig, variants))
        print(args.layout)
        return 0
    setup_logging(args.log_level)
    problem = check_foxglove(args)
    if problem:
        print(f"triax foxglove: {problem}", file=sys.stderr)
        return 2
    bus = open_bus(BusSettings.from_args(args))
    try:
        bridge = FoxgloveBridge(BridgeConfig(rig=args.rig, host=args.host, port=args.port,
                                             full_rate=args.full_rate), bus)
    except RuntimeError as exc:
        bus.close()
        print(f"triax foxglove: cannot serve on {args.host}:{args.port}: {exc}",
              file=sys.stderr)
        return 2
    serve(bridge, bus, f"triax foxglove: {bridge.url} (triax/{args.rig}/…)")
    return 0


def register(subparsers) -> None:
    from triax.bus import add_bus_arguments

    from .foxglove_bridge import DEFAULT_PORT
    from .foxglove_layout import layout_variants

    p = subparsers.add_parser(
        "foxglove", help="live bus → Foxglove/Lichtblick over WebSocket (3-D, plots, RMS)",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1; 0.0.0.0 for other hosts)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"WebSocket port (default {DEFAULT_PORT})")
    p.add_argument("--rig", default="rig1", help="rig id (the <rig> in the keys)")
    p.add_argument("--full-rate", action="store_true",
                   help="also forward the full-rate data streams (imu, encoder, reference, "
                   "attitude); by default only the thinned error stream, statistics, health "
                   "and magcal (what a viewer drawing at 25–60 Hz needs)")
    p.add_argument("--layout", metavar="FILE.json",
                   help="write the Foxglove layout for --rig and --variants to FILE and exit")
    p.add_argument("--variants", default=",".join(layout_variants()), metavar="NAMES",
                   help="variants in the --layout (comma-separated; default the estimators of "
                   "deploy/compose.yaml and 'board', a source's own attitude filter)")
    p.add_argument("--log-level", default="info", help="logging level (default info)")
    add_bus_arguments(p)
    p.set_defaults(func=cmd_foxglove, check=check_foxglove)
