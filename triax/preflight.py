"""What ``triax up`` checks before it starts anything: that its ports are all different and no
other run holds them, and
that every service's command line and inputs are valid (scenario names, devices, a writable
``--out``, parameters …). Each verb says what it needs through a ``check(args)`` function it
registers with its parser (``set_defaults(check=…)``); the verb runs the same check itself when
started alone."""

from __future__ import annotations

import contextlib
import io
import json
import urllib.request

from triax.compose import PORT_FLAGS, PORTS, Port, Service
from triax.runner import port_free_error
from triax.status import runs_on

LOCALHOST = "127.0.0.1"


def _runs_text(runs: dict[str, str]) -> str:
    return ", ".join(f"run {run} (rig {rig})" if run else f"services outside any run (rig {rig})"
                     for run, rig in sorted(runs.items()))


def _dashboard_run(port: int) -> str | None:
    """Which run the dashboard on ``port`` shows, if a triax dashboard answers there."""
    try:
        with urllib.request.urlopen(f"http://{LOCALHOST}:{port}/api/snapshot",
                                    timeout=2.0) as r:
            config = json.loads(r.read(1 << 20))["config"]
        run, rig = str(config.get("run_id", "")), str(config.get("rig", "?"))
    except Exception:  # noqa: BLE001 — not a triax dashboard
        return None
    return _runs_text({run: rig})


def _holder(port: Port, number: int) -> str:
    """Who holds ``number`` (one of the run's ports), as well as we can tell."""
    where = f"{LOCALHOST}:{number} ({port.flag})"
    if port.service == "router":
        runs = runs_on(f"tcp/{LOCALHOST}:{number}")
        if runs:
            return f"another run holds {where}: {_runs_text(runs)}"
        if runs is not None:
            return f"a Zenoh session that reports no run holds {where}"
    elif port.service == "dashboard":
        run = _dashboard_run(number)
        if run:
            return f"another run's dashboard holds {where}: {run}"
    return f"{where} is in use by another program"


def check_ports(services: dict[str, Service], args) -> str | None:
    """Two of the run's ports that are one, or the first port of the run that is taken, with
    who holds it; or None."""
    used = [(p, getattr(args, p.dest)) for p in PORTS if p.service in services]
    seen: dict[int, Port] = {}
    for port, number in used:
        if number in seen:
            return (f"{seen[number].flag} and {port.flag} are both {number}: each needs a "
                    f"port of its own ({PORT_FLAGS})")
        seen[number] = port
    for port, number in used:
        if port_free_error(LOCALHOST, number, port.flag):
            return f"{_holder(port, number)}; stop it or choose other ports with {PORT_FLAGS}"
    return None


def check_command(svc: Service, parser) -> str | None:
    """A service's command line parsed by triax's own parser and its verb's ``check``."""
    if not svc.command or svc.command[0] != "triax":
        return None  # not ours to check
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            args = parser.parse_args(svc.command[1:])
        except SystemExit as exc:
            lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
            return lines[-1] if exc.code and lines else "its command line exits at once"
    check = getattr(args, "check", None)
    problem = check(args) if check is not None else None
    return f"triax {args.verb}: {problem}" if problem else None


def check_run(services: dict[str, Service], args) -> str | None:
    """Everything ``triax up`` checks before it starts: the first problem found, or None."""
    from triax.cli import build_parser

    problem = check_ports(services, args)
    if problem:
        return problem
    parser = build_parser()
    for name, svc in services.items():
        problem = check_command(svc, parser)
        if problem:
            return f"service {name}: {problem}"
    return None
