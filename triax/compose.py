"""The compose file as ``triax up`` reads it: services, substitution, order, selection, and the
ports a run listens on.

``triax up`` reads the same compose file Docker would: each service's ``command``,
``environment``, ``depends_on`` and ``restart``. ``${NAME:-default}`` is substituted from the
environment, with local defaults (every host is 127.0.0.1) and ``triax up``'s flags.
"""

from __future__ import annotations

import argparse
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_COMPOSE = Path(__file__).resolve().parents[1] / "deploy" / "compose.yaml"
ESTIMATOR_PREFIX = "estimate-"
RUN_ID_ENV = "TRIAX_RUN_ID"
VARIANTS_ENV = "TRIAX_VARIANTS"

_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::?-([^}]*))?\}")


@dataclass(frozen=True)
class Port:
    """A port a run listens on: its ``triax up`` flag, the compose variable, the default and
    the service that binds it."""

    flag: str
    env: str
    default: int
    service: str
    what: str

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


#: Every port of a run, in one place: flags, compose variables, the isolation check.
PORTS = (
    Port("--bus-port", "TRIAX_ROUTER_PORT", 7447, "router", "the bus (the Zenoh router)"),
    Port("--dashboard-port", "TRIAX_DASHBOARD_PORT", 8080, "dashboard", "the dashboard"),
    Port("--sim-port", "TRIAX_SIM_PORT", 5760, "sim", "the simulated rig's TCP stream"),
    Port("--foxglove-port", "TRIAX_FOXGLOVE_PORT", 8765, "foxglove",
         "the Foxglove WebSocket (triax foxglove)"),
)
PORT_FLAGS = ", ".join(p.flag for p in PORTS)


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
    except yaml.YAMLError as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise SystemExit(f"triax up: compose file {path} is not valid YAML: {first}") from None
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


def compose_variants(path: Path = DEFAULT_COMPOSE) -> list[str]:
    """The variants of the compose file's estimators (``estimate-<variant>``), in file order."""
    import yaml

    try:
        names = (yaml.safe_load(Path(path).read_text()) or {}).get("services", {})
    except (OSError, yaml.YAMLError):
        return []
    return [n[len(ESTIMATOR_PREFIX):] for n in names if n.startswith(ESTIMATOR_PREFIX)]


def run_variants(services: dict[str, Service]) -> list[str]:
    """The variants a run's estimators compute (``estimate-<variant>``)."""
    return [n[len(ESTIMATOR_PREFIX):] for n in services if n.startswith(ESTIMATOR_PREFIX)]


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
        TRIAX_SIM_BIND="127.0.0.1",
        TRIAX_DASHBOARD_BIND="127.0.0.1",
        TRIAX_FOXGLOVE_BIND="127.0.0.1",
        TRIAX_OUT=str(Path(args.out).resolve()),
        TRIAX_MAGCAL_DIR=str(Path(args.out).resolve()),  # a restarted ingest resumes its fit
        TRIAX_RIG=args.rig,
        TRIAX_SIM_SCENARIO=args.sim,
        TRIAX_INGEST_PORT=args.port or f"socket://127.0.0.1:{args.sim_port}",
        TRIAX_INGEST_FORMAT=getattr(args, "format", None) or "binary",
    )
    mag_cal = getattr(args, "mag_cal", None) or "auto"
    env["TRIAX_MAG_CAL"] = mag_cal if mag_cal in ("auto", "off") else str(Path(mag_cal).resolve())
    if getattr(args, "declination", None) is not None:
        env["TRIAX_DECLINATION_DEG"] = f"{args.declination:g}"
    env.update({p.env: str(getattr(args, p.dest)) for p in PORTS})
    if getattr(args, "run_id", None):
        env[RUN_ID_ENV] = args.run_id
    if args.duration_s is not None:
        # the simulated run outlasts --for, so the end is the shutdown, not the sim's last sample
        env["TRIAX_SIM_DURATION"] = str(int(args.duration_s + 120))
    return env


def select(services: dict[str, Service], args: argparse.Namespace) -> dict[str, Service]:
    """Apply --port (no simulator), --board qemu (the emulated board as the simulator),
    --variants (the estimator set) and the ingest options given (``args.ingest_args``, after
    the compose file's own) to the compose services."""
    chosen = dict(services)
    if args.port and getattr(args, "board", None):
        raise SystemExit("triax up: --board and --port exclude each other (the board is the "
                         "rig; --port reads a real one)")
    extra = [a for a in getattr(args, "ingest_args", None) or ()]
    if extra and "ingest" in chosen:
        chosen["ingest"].command = [*chosen["ingest"].command, *_without_format(extra)]
    if args.port:
        chosen.pop("sim", None)
    elif getattr(args, "board", None) == "qemu" and "sim" in chosen:
        from triax.board import as_board_service

        chosen["sim"] = as_board_service(chosen["sim"])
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


def _without_format(words: list[str]) -> list[str]:
    """The ingest options but --format, which the compose file has (${TRIAX_INGEST_FORMAT})."""
    out, skip = [], False
    for w in words:
        if skip:
            skip = False
        elif w == "--format":
            skip = True
        else:
            out.append(w)
    return out


def _estimator_like(template: Service, variant: str) -> Service:
    """A copy of an estimator service running another variant."""
    command = list(template.command)
    command[command.index("--variant") + 1] = variant
    return Service(ESTIMATOR_PREFIX + variant, command, dict(template.environment),
                   dict(template.depends_on), template.restart, template.healthcheck)
