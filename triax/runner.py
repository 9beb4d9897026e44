"""How every long-running verb runs its service: logging set-up, and ``run()`` until SIGINT or
SIGTERM asks the service to ``stop()`` (it then finishes what it accepted), then the bus closes."""

from __future__ import annotations

import logging
import signal
import sys


def setup_logging(level_name: str) -> None:
    logging.basicConfig(level=getattr(logging, level_name.upper(), logging.INFO),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)


def serve(service, bus, banner: str) -> None:
    """``service.run()`` with SIGINT/SIGTERM mapped to ``service.stop()``; ``bus`` is closed
    afterwards whatever happens. ``banner`` goes to stderr once the handlers are in place."""

    def on_signal(signum, frame):
        service.stop()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(banner, file=sys.stderr, flush=True)
    try:
        service.run()
    finally:
        bus.close()
