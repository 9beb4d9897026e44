"""``triax <verb>``: parses arguments and hands over to the services.

Each service package contributes its verbs through a ``register(subparsers)`` function in its
``cli`` module; this file only collects them.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from triax import __version__

#: Modules that add verbs, in the order they appear in ``triax --help``.
VERB_MODULES = (
    "triax.services.ingest.cli",  # ingest, sim, calibrate
    "triax.services.ingest.replay_cli",  # replay, import
    "triax.services.estimate.cli",  # estimate, bench
    "triax.services.evaluate.cli",  # evaluate (offline), evaluator (live)
    "triax.services.evaluate.recorder_cli",  # record, inspect, report
    "triax.services.evaluate.dashboard.cli",  # dashboard
    "triax.services.evaluate.foxglove_cli",  # foxglove
    "triax.launch",  # up, status
    "triax.board",  # board (the emulated reference firmware)
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="triax",
        description="IMU attitude estimators side by side on one sensor stream, scored against "
        "ground truth — live over Zenoh, and on recordings.",
    )
    parser.add_argument("--version", action="version", version=f"triax {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    for name in VERB_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `triax … | head`: the reader is gone, and that is fine
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:
        # every verb that opens a Zenoh session: an unreachable router or a refused TLS
        # handshake is a setting to fix, not a crash
        from triax.bus import BusError, error_text

        if isinstance(exc, BusError) or type(exc).__module__.startswith("zenoh"):
            print(f"triax {args.verb}: cannot reach the bus: {error_text(exc)}",
                  file=sys.stderr)
            return 1
        raise


if __name__ == "__main__":
    sys.exit(main())
