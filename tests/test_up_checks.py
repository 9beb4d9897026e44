"""`triax up` checks every service's command line and inputs before it starts anything, and a
service that fails with a usage error at run time stops the run (issue 10 item 10); `triax
status` answers and exits, and shows a service that went away as gone (item 11)."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from support import collect_lines, free_port, free_ports, run_up, triax_cmd, wait_for

RIG = "uc1"


def _ports() -> list[str]:
    # --router-port: the old name of --bus-port, still accepted (and known to older versions)
    bus, sim, dash, fox = free_ports(4)
    return ["--router-port", str(bus), "--sim-port", str(sim), "--dashboard-port", str(dash),
            "--foxglove-port", str(fox)]


def _up(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return run_up(triax_cmd("up", "--rig", RIG, "--for", "20s", *_ports(), *args), timeout)


@pytest.mark.parametrize(("args", "expected"), [
    (["--sim", "TN2-FOO"], "service sim: triax sim: error: argument --scenario: invalid "
                           "choice: 'TN2-FOO'"),
    (["--port", "/dev/triax-no-such-imu"], "service ingest: triax ingest: --port "
                                           "/dev/triax-no-such-imu: no such device"),
    (["--variants", "madgwick,no_such_filter"], "service estimate-no_such_filter: triax "
                                                "estimate: unknown"),
    (["--out", "/proc/version/rec"], "service recorder: triax record: cannot write to "
                                     "/proc/version/rec"),
], ids=["scenario", "device", "variant", "out"])
def test_bad_arguments_are_refused_before_anything_starts(tmp_path, args, expected):
    if "--out" not in args:
        args = [*args, "--out", str(tmp_path / "rec")]
    t0 = time.monotonic()
    res = _up(*args)
    took = time.monotonic() - t0
    assert res.returncode == 2, res.stdout[-2000:] + res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"triax up: {expected}"), res.stderr
    assert "started" not in res.stdout, res.stdout  # nothing was started
    assert took < 60, took


def test_two_of_the_runs_ports_alike_are_refused_before_anything_starts(tmp_path):
    """Two services cannot listen on one port: the second would fail to bind once the run had
    started (the sim exits 2 and the run stops). Said at once, naming both flags."""
    bus, sim, dash = (str(p) for p in free_ports(3))
    res = run_up(triax_cmd("up", "--rig", RIG, "--for", "20s", "--bus-port", bus, "--sim-port",
                           sim, "--dashboard-port", dash, "--foxglove-port", sim, "--out",
                           str(tmp_path / "rec")), 120)
    assert res.returncode == 2, res.stdout[-2000:] + res.stderr[-2000:]
    assert res.stderr.strip() == (
        f"triax up: --sim-port and --foxglove-port are both {sim}: each needs a port of its "
        "own (--bus-port, --dashboard-port, --sim-port, --foxglove-port)"), res.stderr
    assert "started" not in res.stdout, res.stdout


def test_a_usage_error_at_run_time_stops_the_run_and_says_why(tmp_path):
    """A service that passes the checks but exits 2 when it runs is not restarted."""
    import yaml

    compose = tmp_path / "compose.yaml"
    fail = "import sys; print('bad --flag: no such thing', file=sys.stderr); sys.exit(2)"
    compose.write_text(yaml.safe_dump({"services": {
        "router": {"command": ["triax", "router", "--rig", "${TRIAX_RIG}", "--listen",
                               "tcp/127.0.0.1:${TRIAX_ROUTER_PORT}"],
                   "restart": "unless-stopped"},
        "broken": {"command": [sys.executable, "-c", fail], "restart": "unless-stopped",
                   "depends_on": {"router": {"condition": "service_healthy"}}},
    }}))
    res = _up("--file", str(compose), "--out", str(tmp_path / "rec"), timeout=120)
    assert res.returncode == 2, res.stdout[-2000:] + res.stderr[-2000:]
    assert res.stdout.count("broken | started") == 1, res.stdout  # not restarted
    assert res.stderr.strip().splitlines()[-1] == (
        "triax up: broken exited with a usage error (2): bad --flag: no such thing; "
        "stopping the run"), res.stderr
    assert "router | stopped (0)" in res.stdout


def test_status_prints_one_table_and_exits_and_a_stopped_router_goes_gone():
    port = free_port()
    router = subprocess.Popen(triax_cmd("router", "--rig", RIG, "--listen",
                                        f"tcp/127.0.0.1:{port}"), stdout=subprocess.DEVNULL)
    bus = ["--rig", RIG, "--connect", f"tcp/127.0.0.1:{port}", "--zenoh-mode", "client"]
    watch = None
    try:
        from triax.launch import _wait_port

        _wait_port(port, 30)
        t0 = time.monotonic()
        res = subprocess.run(triax_cmd("status", *bus), capture_output=True, text=True,
                             timeout=60)  # never returned before
        assert res.returncode == 0, res.stderr
        assert time.monotonic() - t0 < 30
        header, row = res.stdout.strip().splitlines()
        assert header.split()[:4] == ["service", "state", "samples/s", "p50"]
        assert row.split()[:2] == ["router", "running"]

        watch = subprocess.Popen(triax_cmd("status", "--watch", *bus), stdout=subprocess.PIPE,
                                 text=True)
        lines, _ = collect_lines(watch.stdout)
        assert wait_for(lambda: any(ln.startswith("router ") and "running" in ln
                                    for ln in lines), 30), lines
        router.terminate()
        router.wait(timeout=10)
        n = len(lines)
        assert wait_for(lambda: any(ln.split()[:2] == ["router", "gone"]
                                    for ln in lines[n:]), 10), lines[n:]
    finally:
        for p in (router, watch):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(timeout=10)
    assert watch.returncode == 0  # --watch ends cleanly on SIGTERM


def test_a_taken_port_names_its_holder():
    """The dashboard port of another run names that run; any other program is just 'in use'."""
    import argparse
    import socket

    from triax.services.evaluate.dashboard.server import DashboardConfig, DashboardService

    from triax.bus import BusSettings, open_bus
    from triax.compose import Service
    from triax.preflight import check_ports

    bus = open_bus(BusSettings(listen=(f"tcp/127.0.0.1:{free_port()}",), run_id="other-run"))
    dash = DashboardService(DashboardConfig(rig="rx", port=0, run_id="other-run"), bus)
    dash.start()
    squatter = socket.create_server(("127.0.0.1", 0))
    services = {n: Service(n, ["x"]) for n in ("router", "dashboard", "sim")}
    args = argparse.Namespace(bus_port=free_port(), sim_port=squatter.getsockname()[1],
                              dashboard_port=dash.httpd.server_address[1], foxglove_port=1)
    try:
        said = check_ports(services, args)
        assert said == (f"another run's dashboard holds 127.0.0.1:{args.dashboard_port} "
                        "(--dashboard-port): run other-run (rig rx); stop it or choose other "
                        "ports with --bus-port, --dashboard-port, --sim-port, --foxglove-port")
        args.dashboard_port = free_port()
        assert check_ports(services, args).startswith(
            f"127.0.0.1:{args.sim_port} (--sim-port) is in use by another program;")
        services.pop("sim")
        assert check_ports(services, args) is None  # foxglove: no such service, not checked
    finally:
        squatter.close()
        dash.stop()
        bus.close()
