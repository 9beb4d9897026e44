"""``triax <verb>``: parses arguments and hands over to the services.

Each service package contributes its verbs through a ``register(subparsers)`` function in its
``cli`` module. :data:`VERBS` names that module and the verb's one-line summary, so that
``triax --help`` and a mistyped verb are answered without importing any of them, and ``triax
<verb>`` imports its own module only (not numba, Zenoh and every other service's dependencies:
each of the thirteen processes of ``triax up`` is one verb). ``tests/test_cli_light.py`` checks
the table against what the modules register.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from triax import __version__

#: Every verb in the order of ``triax --help``: the module that registers it, its summary.
VERBS: dict[str, tuple[str, str]] = {
    "ingest": ("triax.services.ingest.cli", "serial/pty/socket/UDP input → Zenoh messages"),
    "sim": ("triax.services.ingest.cli", "virtual turntable rig writing frames to a pty/TCP"),
    "calibrate": ("triax.services.ingest.cli", "sensor calibration tools"),
    "replay": ("triax.services.ingest.replay_cli",
               "republish recordings' imu/encoder/reference"),
    "import": ("triax.services.ingest.replay_cli",
               "dataset or recording (BROAD, ROS 2 bag, EuRoC, CSV) → MCAP"),
    "estimate": ("triax.services.estimate.cli",
                 "one filter variant on the live IMU stream → attitude estimates on the bus"),
    "bench": ("triax.services.estimate.cli", "benchmarks that print tables"),
    "evaluate": ("triax.services.evaluate.cli",
                 "score filters against ground truth: BROAD, RepoIMU, ROS 2 bags, EuRoC, CSV"),
    "tune": ("triax.services.evaluate.cli",
             "search one parameter set for a variant over recorded trials, cross-validated"),
    "evaluator": ("triax.services.evaluate.cli",
                  "live: score every attitude variant on the bus against the reference"),
    "record": ("triax.services.evaluate.recorder_cli", "record triax/** into MCAP files"),
    "inspect": ("triax.services.evaluate.recorder_cli",
                "topics, counts, rates, gaps and damage of MCAP files"),
    "report": ("triax.services.evaluate.recorder_cli",
               "figures and RMS table from MCAP recordings"),
    "dashboard": ("triax.services.evaluate.dashboard.cli",
                  "live browser dashboard (3D model, plots, RMS)"),
    "foxglove": ("triax.services.evaluate.foxglove_cli",
                 "live bus → Foxglove/Lichtblick over WebSocket (3-D, plots, RMS)"),
    "up": ("triax.launch", "run the whole pipeline (deploy/compose.yaml) as local processes"),
    "status": ("triax.launch", "the running services' health: one table, or --watch"),
    "certs": ("triax.launch", "a CA and one TLS certificate per service, and the router's rules"),
    "router": ("triax.launch", "a Zenoh router for multi-host set-ups (and triax up)"),
    "board": ("triax.board",
              "the reference firmware's emulated board on QEMU (its stream on TCP)"),
}
#: The modules that add verbs, in the order they appear in ``triax --help``.
VERB_MODULES = tuple(dict.fromkeys(module for module, _ in VERBS.values()))

DESCRIPTION = ("IMU attitude estimators side by side on one sensor stream, scored against "
               "ground truth — live over Zenoh, and on recordings.")


def build_parser(modules=None) -> argparse.ArgumentParser:
    """The parser of every verb (``modules`` None), or of the verbs of ``modules`` only, every
    other verb standing in by its summary (enough for ``--help`` and for "invalid choice")."""
    parser = argparse.ArgumentParser(prog="triax", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"triax {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    wanted = VERB_MODULES if modules is None else tuple(modules)
    done: set[str] = set()
    for verb, (module, summary) in VERBS.items():
        if module not in wanted:
            sub.add_parser(verb, help=summary, add_help=False)
        elif module not in done:
            done.add(module)
            _register(module, sub)
    return parser


def _register(name: str, sub) -> None:
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name != name:
            raise
        return
    module.register(sub)


def _verb(argv: list[str]) -> str | None:
    """The verb of a command line (its first word that is not an option), if there is one."""
    return next((word for word in argv if not word.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    verb = _verb(argv)
    parser = build_parser((VERBS[verb][0],) if verb in VERBS else ())
    args = parser.parse_args(argv)
    from triax.runner import stop_with_supervisor

    stop_with_supervisor()  # a service of triax up: from its first step, not once it serves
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
