"""How every long-running verb runs its service: logging set-up, the stop signals, and ``run()``
until SIGINT or SIGTERM asks the service to ``stop()`` (it then finishes what it accepted), then
the bus closes. Also the checks a verb makes of its inputs before it starts (``triax up`` makes
them for every service before starting any)."""

from __future__ import annotations

import logging
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable


def setup_logging(level_name: str) -> None:
    logging.basicConfig(level=getattr(logging, level_name.upper(), logging.INFO),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)


def on_stop_signals(callback: Callable[[], None]) -> None:
    """SIGINT and SIGTERM call ``callback()``. Installed explicitly for both: a process started
    in the background by a non-interactive shell (``triax sim … &`` in a script) inherits
    SIGINT *ignored*, and Python then never turns it into KeyboardInterrupt."""

    def handler(signum, frame):
        callback()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    stop_with_supervisor()


#: set by ``triax up`` in each service's environment: the supervisor's pid
SUPERVISOR_PID_ENV = "TRIAX_SUPERVISOR_PID"


_watching = False


def stop_with_supervisor(poll_s: float = 0.5) -> None:
    """Under ``triax up`` (its pid in :data:`SUPERVISOR_PID_ENV`), a service whose supervisor
    is gone (killed, crashed) gets SIGTERM, instead of living on as an orphan that holds the
    run's ports; the services run in sessions of their own, so nothing else would tell them.
    ``triax`` calls it before any verb starts (a cold estimator compiles for tens of seconds
    before its service runs; SIGTERM then ends it by default), and again when the stop signals
    are installed; a second call changes nothing."""
    global _watching
    try:
        supervisor = int(os.environ.get(SUPERVISOR_PID_ENV, ""))
    except ValueError:
        return
    if _watching:
        return
    if os.getppid() != supervisor:
        if not _alive(supervisor):  # gone before we looked: the run is over
            os.kill(os.getpid(), signal.SIGTERM)
        return  # a process the supervisor's child started: its parent watches
    _watching = True

    def watch() -> None:
        while os.getppid() == supervisor:
            time.sleep(poll_s)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="supervisor-watch", daemon=True).start()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        pass
    return True


def serve(service, bus, banner: str) -> None:
    """``service.run()`` with SIGINT/SIGTERM mapped to ``service.stop()``; ``bus`` is closed
    afterwards whatever happens. ``banner`` goes to stderr once the handlers are in place."""
    on_stop_signals(service.stop)
    print(banner, file=sys.stderr, flush=True)
    try:
        service.run()
    finally:
        bus.close()


def port_free_error(host: str, port: int, flag: str) -> str | None:
    """Why a server cannot listen on ``host:port`` (named by its ``flag``), or None."""
    if port == 0:
        return None
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the servers do
        try:
            s.bind((host, port))
        except OSError as exc:
            return f"cannot listen on {host}:{port} ({flag}): {exc.strerror or exc}"
    return None
