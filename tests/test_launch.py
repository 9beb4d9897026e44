"""deploy/compose.yaml and `triax up`: the file parses, names the services up runs, and a
whole run on the simulated rig leaves a recording with one estimate per IMU sample."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from support import free_port, up_port_args
from triax.schemas import ServiceHealth
from triax.services.estimate import VARIANTS

from triax import compose, launch
from triax.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "deploy" / "compose.yaml"


def _up_args(*extra: str):
    parser = build_parser()
    return parser.parse_args(["up", *extra])


def test_compose_names_the_services_triax_up_runs():
    raw = yaml.safe_load(COMPOSE.read_text())
    names = set(raw["services"])
    args = _up_args()
    args.duration_s = None
    planned = compose.select(compose.load_compose(COMPOSE, compose.local_env(args)), args)
    assert set(planned) == names
    expected = {"router", "sim", "ingest", "evaluator", "recorder", "dashboard", "foxglove"}
    expected |= {f"estimate-{v}" for v in VARIANTS}
    assert names == expected
    out = subprocess.run([sys.executable, "-m", "triax.cli", "up", "--dry-run"],
                         capture_output=True, text=True, check=True).stdout
    assert [line.split(":")[0] for line in out.splitlines()] == compose.start_order(planned)


def test_docker_compose_accepts_the_compose_file():
    """Debian's docker-compose (1.29) validates the file as Docker would (.ci/run installs it):
    e.g. it refuses a top-level `name:`, which the newer Compose specification allows."""
    tool = shutil.which("docker-compose")
    if tool is None:
        pytest.skip("docker-compose is not installed (apt-get install docker-compose)")
    res = subprocess.run([tool, "-f", str(COMPOSE), "config", "-q"], capture_output=True,
                         text=True, timeout=120, cwd=ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    rendered = subprocess.run([tool, "-f", str(COMPOSE), "config", "--services"],
                              capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert set(rendered.stdout.split()) == set(yaml.safe_load(COMPOSE.read_text())["services"])


def test_every_compose_command_is_a_triax_verb_with_valid_flags():
    args = _up_args()
    args.duration_s = 30
    services = compose.load_compose(COMPOSE, compose.local_env(args))
    parser = build_parser()
    for svc in services.values():
        assert svc.command[0] == "triax"
        parsed = parser.parse_args(svc.command[1:])  # argparse exits on an unknown flag
        assert parsed.verb == svc.command[1]


def test_compose_dependencies_start_consumers_before_the_source():
    services = compose.load_compose(COMPOSE, compose.local_env(_up_args_with_duration()))
    order = compose.start_order(services)
    for name in services:
        if name.startswith("estimate-") or name in ("evaluator", "recorder"):
            assert order.index(name) < order.index("ingest")
            assert services["ingest"].depends_on[name] == "service_healthy"
    assert order[0] == "router"


def test_a_run_stops_in_data_flow_order_the_recorder_and_the_router_last():
    """The sources first (ingest before the sim it reads), then each producer before what
    consumes it — the estimators, the evaluator — and the recorder and the router last."""
    from triax.supervisor import Supervisor

    services = compose.load_compose(COMPOSE, compose.local_env(_up_args_with_duration()))
    sources, rest = Supervisor(services, {"TRIAX_ROUTER_PORT": "7447"}).stop_order()
    assert sources == ["ingest", "sim"]
    assert rest[-2:] == ["recorder", "router"]
    assert sorted(sources + rest) == sorted(services)
    evaluator = rest.index("evaluator")
    assert all(rest.index(n) < evaluator for n in services if n.startswith("estimate-"))


def _up_args_with_duration():
    args = _up_args()
    args.duration_s = None
    return args


def test_substitution_follows_compose_rules():
    env = {"A": "1", "EMPTY": ""}
    assert compose.substitute("${A}", env) == "1"
    assert compose.substitute("${B:-x}", env) == "x"
    assert compose.substitute("${EMPTY:-d}", env) == "d"
    assert compose.substitute(["p${A}q", {"k": "${B}"}], env) == ["p1q", {"k": ""}]


def test_start_order_puts_dependencies_first_and_refuses_cycles():
    S = compose.Service
    services = {"c": S("c", ["x"], depends_on={"b": "service_started"}),
                "a": S("a", ["x"]),
                "b": S("b", ["x"], depends_on={"a": "service_healthy"})}
    assert compose.start_order(services) == ["a", "b", "c"]
    services["a"].depends_on = {"c": "service_started"}
    with pytest.raises(SystemExit, match="cycle"):
        compose.start_order(services)


def test_variants_selection_adds_and_removes_estimators():
    args = _up_args("--variants", "madgwick,vqf", "--port", "/dev/ttyUSB9")
    args.duration_s = None
    chosen = compose.select(compose.load_compose(COMPOSE, compose.local_env(args)), args)
    estimators = sorted(n for n in chosen if n.startswith("estimate-"))
    assert estimators == ["estimate-madgwick", "estimate-vqf"]
    assert "sim" not in chosen
    assert chosen["estimate-vqf"].command[chosen["estimate-vqf"].command.index("--variant") + 1] \
        == "vqf"
    assert "/dev/ttyUSB9" in chosen["ingest"].command
    assert set(chosen["ingest"].depends_on) >= {"estimate-madgwick", "estimate-vqf"}


def test_duration_parsing():
    assert launch._duration("30s") == 30
    assert launch._duration("2m") == 120
    assert launch._duration("1.5h") == 5400
    with pytest.raises(Exception, match="duration"):
        launch._duration("soon")


# ---------------------------------------------------------------------------------------------
# Whole runs


def _inspect(out_dir: Path) -> dict:
    files = sorted(out_dir.glob("*.mcap"))
    assert files, f"no recording in {out_dir}"
    assert len(files) == 1
    res = subprocess.run([sys.executable, "-m", "triax.cli", "inspect", str(files[0]), "--json"],
                         capture_output=True, text=True, check=True)
    return json.loads(res.stdout)


def _ports() -> list[str]:
    return up_port_args()


@pytest.mark.slow
def test_up_for_a_fixed_time_records_every_estimate(tmp_path):
    out = tmp_path / "rec"
    proc = subprocess.run(
        [sys.executable, "-m", "triax.cli", "up", "--sim", "TN2-XYZ", "--for", "20s",
         "--out", str(out), *_ports()],
        capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    topics = _inspect(out)["topics"]
    imu = topics["triax/rig1/imu"]
    assert imu["count"] > 1500 and imu["gaps"] == 0
    for variant in VARIANTS:
        est = topics[f"triax/rig1/attitude/{variant}"]
        assert est["count"] == imu["count"], variant
        assert est["gaps"] == 0, variant
    assert topics["triax/rig1/reference"]["count"] == imu["count"]
    assert all(f"triax/rig1/eval/{v}" in topics for v in VARIANTS)
    # the recorder stopped after them: their last health, 'stopped', is in the recording
    last = _last_health(out)
    for service in (*(f"estimate-{v}" for v in VARIANTS), "evaluator", "dashboard", "ingest"):
        assert last[service].state == "stopped", (service, last[service])
    # each stop waited for the consumers' acknowledgements of the ends the final health lists
    assert last["ingest"].counters["ended_imu_samples"] == imu["count"]
    for variant in VARIANTS:
        assert last[f"estimate-{variant}"].counters[f"ended_attitude.{variant}_samples"] == \
            imu["count"]
    assert "not all of its stream ends were acknowledged" not in proc.stdout
    assert "no final health report came" not in proc.stdout


def _last_health(out_dir: Path) -> dict[str, ServiceHealth]:
    from triax.recording import read_log

    (path,) = sorted(out_dir.glob("*.mcap"))
    records, _ = read_log(path)
    return {m.service: m for r in records if r.schema_name == ServiceHealth.SCHEMA_NAME
            for m in r.messages()}


# ---------------------------------------------------------------------------------------------
# Bad settings get clear errors


def test_missing_compose_file_and_service_without_command_are_clear_errors(tmp_path):
    with pytest.raises(SystemExit, match="not found"):
        compose.load_compose(tmp_path / "nope.yaml", {})
    bad = tmp_path / "bad.yaml"
    bad.write_text("services:\n  lonely:\n    image: x\n")
    with pytest.raises(SystemExit, match="lonely has no command"):
        compose.load_compose(bad, {})


def test_zenoh_config_file_is_expanded_and_overridden(tmp_path, monkeypatch):
    from triax.bus import BusSettings

    cfg_file = tmp_path / "c.json5"
    cfg_file.write_text('{ mode: "client", connect: { endpoints: ["tcp/${ROUTER_X}:7447"] } }')
    monkeypatch.setenv("ROUTER_X", "10.1.2.3")
    cfg = BusSettings(config_file=str(cfg_file)).zenoh_config()
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/10.1.2.3:7447"]
    assert json.loads(cfg.get_json("mode")) == "client"
    cfg = BusSettings(config_file=str(cfg_file), connect=("tcp/127.0.0.1:1",),
                      mode="peer").zenoh_config()
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(cfg.get_json("mode")) == "peer"
    with pytest.raises(FileNotFoundError, match="not found"):
        BusSettings(config_file=str(tmp_path / "missing.json5")).zenoh_config()
    with pytest.raises(ValueError, match="mode"):
        BusSettings(mode="satellite")


def test_status_check_fails_when_the_service_is_silent():
    port = free_port()
    router = subprocess.Popen([sys.executable, "-m", "triax.cli", "router", "--listen",
                               f"tcp/127.0.0.1:{port}"], stdout=subprocess.DEVNULL)
    base = [sys.executable, "-m", "triax.cli", "status", "--connect",
            f"tcp/127.0.0.1:{port}", "--zenoh-mode", "client", "--timeout", "5"]
    try:
        launch._wait_port(port, 30)
        assert subprocess.run([*base, "--check", "router"], timeout=60).returncode == 0
        assert subprocess.run([*base, "--check", "nobody"], timeout=60).returncode == 1
    finally:
        router.terminate()
        router.wait(timeout=10)
    # no router at all: a clear message, not a traceback
    res = subprocess.run([*base, "--check", "router"], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 1
    assert "cannot reach the bus" in res.stderr and "Traceback" not in res.stderr


def _children_of(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-eo", "pid=,ppid="], capture_output=True, text=True).stdout
    return [int(c) for c, p in (line.split() for line in out.splitlines()) if int(p) == pid]


def _alive(pids: list[int]) -> list[int]:
    running = _command_lines(pids)
    return [p for p in pids if p in running]


@pytest.mark.slow
@pytest.mark.parametrize("cache", ["warm", "cold"])
def test_services_stop_when_triax_up_is_killed(tmp_path, cache):
    """kill -9 of `triax up` itself: its services (in sessions of their own) stop by themselves
    within a few seconds instead of living on as orphans holding the run's ports — also an
    estimator killed while it compiles its filter (an empty numba cache), before it serves."""
    env = dict(os.environ)
    if cache == "cold":
        env["NUMBA_CACHE_DIR"] = str(tmp_path / "numba")
    up = subprocess.Popen(
        [sys.executable, "-m", "triax.cli", "up", "--sim", "TN2-XYZ", "--rig",
         f"orph{cache}{os.getpid()}", "--out", str(tmp_path / "rec"), *_ports()],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    # warm: killed once every service runs; cold: as soon as an estimator compiles (triax up
    # waits for its estimators to be healthy before it starts the rest)
    until = "services running" if cache == "warm" else "step 1 of 4"
    try:
        for line in up.stdout:
            if until in line:
                break
        services = _children_of(up.pid)
        assert len(services) >= (10 if cache == "warm" else 2), services
        names = _command_lines(services)
    finally:
        up.kill()
        up.wait()
    # warm: each service finishes what it accepted; cold: a compiling estimator is ended at
    # once (it would otherwise compile on for up to a minute, serving nobody)
    deadline = time.monotonic() + (20.0 if cache == "warm" else 5.0)
    while _alive(services) and time.monotonic() < deadline:
        time.sleep(0.5)
    left = _alive(services)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"orphans: {[names.get(p, p) for p in left]}"


def test_a_service_whose_supervisor_is_already_gone_stops_at_once(tmp_path):
    """A service started for a `triax up` that died before the service first looked (its
    supervisor's pid gone) ends at its first step; one whose supervisor lives but is not its
    parent (a process a service started) runs on: its parent watches."""
    gone = subprocess.Popen(["true"])
    gone.wait()
    sim = [sys.executable, "-m", "triax.cli", "sim", "--duration", "600", "--pty"]
    env = {**os.environ, "TRIAX_SUPERVISOR_PID": str(gone.pid)}
    proc = subprocess.Popen([*sim, str(tmp_path / "a")], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        assert proc.wait(timeout=30) == -signal.SIGTERM
    finally:
        proc.kill()
    env["TRIAX_SUPERVISOR_PID"] = "1"  # alive, and not this process's parent
    proc = subprocess.Popen([*sim, str(tmp_path / "b")], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while not (tmp_path / "b").exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        assert (tmp_path / "b").exists() and proc.poll() is None
    finally:
        proc.kill()
        proc.wait()


def _command_lines(pids: list[int]) -> dict[int, str]:
    """The command line of each of ``pids`` still in the process table."""
    out = subprocess.run(["ps", "-o", "pid=,args=", "-p", ",".join(map(str, pids))],
                         capture_output=True, text=True).stdout
    return {int(pid): args[:120] for pid, _, args in
            (line.strip().partition(" ") for line in out.splitlines())}


def _seen(service, state, counters, session="ab12"):
    from triax.status import Seen

    return Seen(time.monotonic(), ServiceHealth(
        rig="r", seq=0, t_device_ns=0, t_host_ns=1, session_id=session, service=service,
        state=state, counters=counters))


class _Watch:
    """A HealthWatch's snapshot, changed by the test as the services would report."""

    def __init__(self, seen):
        self.seen = seen

    def snapshot(self):
        return dict(self.seen)


def test_stopping_waits_until_the_running_consumers_acknowledge_a_stopped_services_ends():
    """After a service stops, its final health lists its stream ends (``ended_imu``); the
    supervisor goes on once every consumer still running has acknowledged them — not after a
    fixed time, and not for a consumer that is no longer running."""
    import threading

    from triax.compose import Service
    from triax.health import source_tag
    from triax.supervisor import Supervisor

    services = {n: Service(n, [sys.executable, "-c", "import time; time.sleep(60)"])
                for n in ("ingest", "recorder", "dashboard")}
    logged: list[str] = []
    sup = Supervisor(services, {"TRIAX_ROUTER_PORT": "7447"}, log=logged.append)
    for n in ("recorder", "dashboard"):
        sup.spawn(n)
    sup.procs["ingest"].launched = True
    try:
        ended = {"ended_imu": 1500, "ended_imu_samples": 1490}
        acked = {"in_imu": 1490, "eos_imu": 1500, "eos_imu_taken": 1490,
                 "eos_imu_source": source_tag("ab12")}
        watch = _Watch({("run", "ingest"): _seen("ingest", "stopped", ended),
                        ("run", "recorder"): _seen("recorder", "running", {"in_imu": 1200}),
                        ("run", "dashboard"): _seen("dashboard", "running", acked),
                        ("run", "gone"): _seen("gone", "running", {"in_imu": 3})})
        threading.Timer(0.5, lambda: watch.seen.__setitem__(
            ("run", "recorder"), _seen("recorder", "running", acked))).start()
        t0 = time.monotonic()
        assert sup.await_acks("ingest", watch, timeout_s=10.0)
        assert 0.45 <= time.monotonic() - t0 < 5.0  # at the recorder's acknowledgement
        # an end of another session is not this one's: it is waited for, then said
        watch.seen[("run", "recorder")] = _seen("recorder", "running",
                                                {**acked, "eos_imu_source": source_tag("cd34")})
        t0 = time.monotonic()
        assert not sup.await_acks("ingest", watch, timeout_s=0.5)
        assert time.monotonic() - t0 >= 0.5
        assert "not all of its stream ends were acknowledged" in logged[-1]
        assert "recorder (imu —)" in logged[-1]
        # a consumer that is not running any more is not waited for
        sup._stop_one("recorder", 5.0)
        assert sup.await_acks("ingest", watch, timeout_s=5.0)
        # no final report from the stopped service (it crashed): not waited for long
        watch.seen[("run", "ingest")] = _seen("ingest", "running", {})
        t0 = time.monotonic()
        assert not sup.await_acks("ingest", watch, timeout_s=10.0)
        assert time.monotonic() - t0 < 5.0 and "no final health report" in logged[-1]
        # one never heard on the bus (the sim is a serial device): nothing to wait for
        t0 = time.monotonic()
        del watch.seen[("run", "ingest")]
        assert sup.await_acks("ingest", watch, timeout_s=10.0)
        assert time.monotonic() - t0 < 0.5
    finally:
        for n in ("recorder", "dashboard"):
            sup._stop_one(n, 5.0)
