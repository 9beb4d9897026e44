"""Dashboard core (decimation, error join, snapshot), per-page queues, and the HTTP/SSE server
with real sockets: pages that vanish mid-stream, unknown paths, the CLI verb."""

from __future__ import annotations

import json
import math
import socket
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from support import wait_for
from triax.schemas import (
    AngleRms,
    AttitudeError,
    AttitudeEstimate,
    EvaluationStats,
    ImuSample,
    ReferenceAttitude,
    ServiceHealth,
    codec,
)
from triax.services.evaluate.dashboard.server import (
    ClientQueue,
    DashboardApp,
    DashboardConfig,
    DashboardCore,
    encode_event,
    make_http_server,
)

from triax.cli import build_parser
from triax.conventions import euler_to_quat


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def ref_msg(seq: int, t_s: float, euler_deg=(0.0, 0.0, 0.0)) -> ReferenceAttitude:
    e = np.radians(euler_deg)
    return ReferenceAttitude(rig="r", seq=seq, t_device_ns=int(round(t_s * 1e9)),
                             t_host_ns=time.time_ns(), quat_wxyz=tuple(euler_to_quat(e)),
                             euler_rad=tuple(e))


def est_msg(variant: str, seq: int, t_s: float, euler_deg=(0.0, 0.0, 0.0)) -> AttitudeEstimate:
    e = np.radians(euler_deg)
    t = int(round(t_s * 1e9))
    return AttitudeEstimate(rig="r", seq=seq, t_device_ns=t, t_host_ns=time.time_ns(),
                            variant=variant, quat_wxyz=tuple(euler_to_quat(e)),
                            euler_rad=tuple(e), input_seq=seq, input_t_device_ns=t,
                            input_t_host_ns=time.time_ns())


def err_msg(variant: str, seq: int, t_s: float, euler_deg=(0.0, 0.0, 0.0),
            ref_deg=(0.0, 0.0, 0.0), err_deg=(0.0, 0.0, 0.0)) -> codec.Columns:
    """One pair of the evaluator's error stream (what the dashboard shows)."""
    t = int(round(t_s * 1e9))
    return codec.columns(
        AttitudeError, "r", variant=variant, seq=[seq], t_device_ns=[t],
        t_host_ns=[time.time_ns()], input_seq=[seq],
        quat_wxyz=[euler_to_quat(np.radians(euler_deg))],
        ref_quat_wxyz=[euler_to_quat(np.radians(ref_deg))], euler_deg=[euler_deg],
        ref_euler_deg=[ref_deg], error_deg=[err_deg], total_deg=[0.0], heading_deg=[0.0],
        inclination_deg=[0.0])


def rms(x: float) -> AngleRms:
    return AngleRms(roll_deg=x, pitch_deg=x, yaw_deg=x, total_deg=x, heading_deg=x,
                    inclination_deg=x)


def stats_msg(variant: str, x: float) -> EvaluationStats:
    return EvaluationStats(rig="r", seq=1, t_device_ns=0, t_host_ns=0, variant=variant,
                           run=rms(x), window=rms(2 * x), window_s=10.0, n_run=5, n_window=3)


def health_msg(service: str, state: str = "running") -> ServiceHealth:
    return ServiceHealth(rig="r", seq=0, t_device_ns=0, t_host_ns=0, service=service,
                         state=state, rates_hz={"imu": 2000.0}, counters={"gaps": 1})


# ---- core ---------------------------------------------------------------------------------
def test_a_2khz_stream_is_decimated_to_the_display_rate():
    clock = FakeClock()
    core = DashboardCore(DashboardConfig(rate_hz=25.0, history_s=30.0), clock)
    shown = {"ref": 0, "att": 0}
    for i in range(4000):  # 2 s at 2 kHz of one variant's error stream
        clock.t = 100.0 + i / 2000.0
        for name, _ in core.on_errors(err_msg("madgwick", i, i / 2000.0)):
            shown[name] += 1
    assert 48 <= shown["ref"] <= 51 and 48 <= shown["att"] <= 51
    assert core.streams["madgwick"].received == 4000
    assert core.counts == {"attitude": 4000, "reference": 4000, "stats": 0, "claim": 0,
                           "health": 0, "magcal": 0}


def test_the_error_shown_is_the_evaluators():
    """The dashboard pairs nothing: the error of a shown estimate is the one the evaluator
    scored (its error stream), with the reference of that very sample."""
    clock = FakeClock()
    core = DashboardCore(DashboardConfig(rate_hz=10.0), clock)
    (ref, att) = core.on_errors(err_msg("v", 0, 1.01, (12.0, -4.0, -179.0),
                                        ref_deg=(10.0, -5.0, 179.0), err_deg=(2.0, 1.0, 2.0)))
    assert ref[0] == "ref" and att[0] == "att"
    assert att[1]["err"] == pytest.approx([2.0, 1.0, 2.0], abs=1e-3)
    assert att[1]["e"] == pytest.approx([12.0, -4.0, -179.0], abs=1e-3)
    assert ref[1]["e"] == pytest.approx([10.0, -5.0, 179.0], abs=1e-3)
    assert att[1]["t"] == pytest.approx(1.01) and ref[1]["t"] == pytest.approx(1.01)


def test_non_finite_values_become_null():
    core = DashboardCore(DashboardConfig(), FakeClock())
    batch = err_msg("v", 0, 0.0).replace(quat_wxyz=[[math.nan, 0.0, 0.0, 0.0]],
                                         euler_deg=[[math.nan, 0.0, 0.0]])
    (_, _), (_, ev) = core.on_errors(batch)
    assert ev["q"][0] is None and ev["e"][0] is None
    encode_event("att", ev)  # valid JSON (no NaN)


def test_snapshot_keeps_history_stats_and_health():
    clock = FakeClock()
    core = DashboardCore(DashboardConfig(rate_hz=10.0, history_s=2.0), clock)
    for i in range(100):  # 5 s of 20 Hz input, shown at 10 Hz
        clock.t = 100.0 + i * 0.05
        core.on_errors(err_msg("a", i, i * 0.05))
    core.on_stats(stats_msg("a", 1.5))
    core.on_health(health_msg("ingest"))
    clock.t += 2.5
    snap = core.snapshot()
    assert snap["variants"] == ["a"]
    ts = [p["t"] for p in snap["attitude"]["a"]]
    assert ts[-1] - ts[0] <= 2.0 + 1e-9 and len(ts) >= 15  # ~2 s kept at 10 Hz
    assert snap["stats"]["a"]["run"]["roll_deg"] == 1.5
    assert snap["stats"]["a"]["window"]["yaw_deg"] == 3.0
    assert snap["health"]["ingest"]["age_s"] == pytest.approx(2.5)
    assert snap["config"]["rate_hz"] == 10.0
    json.dumps(snap, allow_nan=False)


def test_device_clock_going_back_starts_a_new_history():
    clock = FakeClock()
    core = DashboardCore(DashboardConfig(rate_hz=10.0), clock)
    for i, t in enumerate([50.0, 50.2, 50.4, 1.0, 1.2]):
        clock.t += 0.2
        core.on_errors(err_msg("a", i, t))
    assert [p["t"] for p in core.snapshot()["attitude"]["a"]] == [1.0, 1.2]
    assert [p["t"] for p in core.snapshot()["reference"]] == [1.0, 1.2]
    assert core.snapshot()["attitude"]["a"][-1]["err"] == [0.0, 0.0, 0.0]


def test_client_queue_drops_the_oldest_and_counts():
    q = ClientQueue(3)
    for i in range(5):
        q.put(b"%d" % i)
    assert q.get_all(0.0) == [b"2", b"3", b"4"] and q.dropped == 2
    t0 = time.monotonic()
    assert q.get_all(0.1) == [] and time.monotonic() - t0 >= 0.09
    threading.Timer(0.05, q.put, args=(b"x",)).start()
    assert q.get_all(2.0) == [b"x"]


def test_app_rejects_other_messages():
    app = DashboardApp(DashboardConfig())
    with pytest.raises(TypeError):
        app.handle(ImuSample(rig="r", seq=0, t_device_ns=0, t_host_ns=0, gyr_rad_s=(0, 0, 0),
                             acc_m_s2=(0, 0, 0), mag_gauss=(0, 0, 0)))


# ---- HTTP / SSE with real sockets ---------------------------------------------------------
@pytest.fixture
def served():
    app = DashboardApp(DashboardConfig(rate_hz=1000.0, queue_len=50))
    httpd = make_http_server(app, "127.0.0.1", 0)
    t = threading.Thread(target=httpd.serve_forever, daemon=True)
    t.start()
    yield app, httpd.server_address[1]
    app.stop()
    httpd.shutdown()
    httpd.server_close()


def _read_events(sock: socket.socket, want: int, timeout: float = 5.0) -> list[tuple[str, dict]]:
    sock.settimeout(timeout)
    buf = b""
    events: list[tuple[str, dict]] = []
    end = time.monotonic() + timeout
    while len(events) < want and time.monotonic() < end:
        buf += sock.recv(65536)
        while b"\n\n" in buf:
            block, buf = buf.split(b"\n\n", 1)
            lines = dict(line.split(b": ", 1) for line in block.split(b"\n")
                         if b": " in line and not line.startswith(b":"))
            if b"event" in lines:
                events.append((lines[b"event"].decode(), json.loads(lines[b"data"])))
    return events


def _open_stream(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port))
    s.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept: text/event-stream\r\n\r\n")
    return s


def test_page_and_static_files_are_served(served):
    _, port = served
    base = f"http://127.0.0.1:{port}"
    with urllib.request.urlopen(base + "/", timeout=5) as r:
        html = r.read().decode()
        assert r.headers["Content-Type"].startswith("text/html")
    assert "waiting for data" in html and "/static/dashboard.js" in html
    for name, ctype in (("dashboard.js", "javascript"), ("dashboard.css", "text/css")):
        with urllib.request.urlopen(f"{base}/static/{name}", timeout=5) as r:
            assert ctype in r.headers["Content-Type"] and len(r.read()) > 1000
    for bad in ("/static/../server.py", "/static/%2e%2e/server.py", "/nope", "/static/"):
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(base + bad, timeout=5)
        assert exc.value.code == 404


def test_stream_sends_snapshot_then_live_events(served):
    app, port = served
    app.handle(stats_msg("a", 1.0))
    s = _open_stream(port)
    try:
        first = _read_events(s, 1)
        assert first[0][0] == "snapshot" and first[0][1]["stats"]["a"]["n_run"] == 5
        time.sleep(0.1)
        app.handle(err_msg("a", 0, 1.0, (1.0, 2.0, 3.0)))
        app.handle(health_msg("ingest", "stalled"))
        evs = [e for e in _read_events(s, 4) if e[0] != "status"]
        assert [e[0] for e in evs][:3] == ["ref", "att", "health"]
        assert evs[1][1]["e"] == pytest.approx([1.0, 2.0, 3.0], abs=1e-3)
        assert evs[2][1]["state"] == "stalled"
    finally:
        s.close()


def test_pages_that_vanish_do_not_hurt_the_server(served):
    app, port = served
    for i in range(20):  # connect, read a little or nothing, vanish (some with a reset)
        s = _open_stream(port)
        if i % 2:
            _read_events(s, 1)
        if i % 3 == 0:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        s.close()
    for i in range(200):  # events keep flowing to whoever is (not) there
        app.handle(err_msg("a", i, i * 0.01))
    end = time.monotonic() + 5
    while app.clients and time.monotonic() < end:
        time.sleep(0.05)
    assert not app.clients
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/snapshot", timeout=5) as r:
        snap = json.loads(r.read())
    assert snap["status"]["clients"] == 0 and snap["counts"]["attitude"] == 200


def test_a_slow_page_loses_old_display_events_only():
    clock = FakeClock()
    app = DashboardApp(DashboardConfig(rate_hz=25.0, queue_len=50), clock)
    httpd = make_http_server(app, "127.0.0.1", 0)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(httpd.server_address)
    s.sendall(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    try:
        _read_events(s, 1)
        msgs = [err_msg("a", i, i * 0.001) for i in range(2000)]
        for _ in range(15):  # ~30 000 shown events (~6 MB) to a page that reads nothing
            for m in msgs:
                clock.t += 1.0  # every message is due for display
                app.handle(m)
        with app.lock:
            dropped = sum(q.dropped for q in app.clients)
            queued = max(len(q) for q in app.clients)
        assert queued <= 50
        assert dropped > 0
        assert app.core.counts["attitude"] == 30000  # everything from the bus was taken in
    finally:
        s.close()
        app.stop()
        httpd.shutdown()
        httpd.server_close()


def test_cli_verb_and_flags():
    args = build_parser().parse_args(["dashboard", "--port", "9000", "--host", "0.0.0.0",
                                      "--rig", "rigX", "--connect", "tcp/127.0.0.1:7000"])
    assert (args.port, args.host, args.rig, args.connect) == (9000, "0.0.0.0", "rigX",
                                                              ["tcp/127.0.0.1:7000"])
    defaults = build_parser().parse_args(["dashboard"])
    assert (defaults.host, defaults.port, defaults.rig) == ("127.0.0.1", 8080, "rig1")


# ---- hostile HTTP: foreign Host names, idle and slow connections --------------------------
def _request(port: int, host: str | None, path: str = "/") -> tuple[int, bytes]:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        s.sendall(f"GET {path} HTTP/1.1\r\n".encode()
                  + (f"Host: {host}\r\n".encode() if host is not None else b"") + b"\r\n")
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    return int(data.split(b" ", 2)[1]), data


@pytest.mark.parametrize("host,ok", [
    ("127.0.0.1:8080", True), ("localhost:8080", True), ("LocalHost.", True), ("[::1]:80", True),
    ("127.1.2.3", True), ("app.localhost:8080", True), (None, True),
    ("evil.example:8080", False), ("x", False), ("127.0.0.1.evil.example", False),
    ("localhost.evil.example", False), ("[::2]:80", False)])
def test_only_loopback_host_names_are_answered(served, host, ok):
    """Against DNS rebinding: a page of another site, its name pointed at 127.0.0.1, sends its
    own name in Host — refused, for the page, the events and the API alike."""
    app, port = served
    for path in ("/", "/api/snapshot", "/events", "/static/dashboard.js"):
        if ok and path == "/events":
            continue  # a stream that stays open; its Host check is the same code path
        code, body = _request(port, host, path)
        assert (code != 403) == ok, (host, path, code)
        if not ok:
            assert b"host not allowed" in body
    if not ok:
        assert app.http_counters["rejected_hosts"] >= 4


def test_allowed_hosts_come_from_the_bind_address_and_the_flag():
    from triax.services.evaluate.dashboard.server import allowed_host_names

    assert "192.168.1.5" in allowed_host_names("192.168.1.5")
    assert "192.168.1.5" not in allowed_host_names("0.0.0.0")
    assert {"rig.lan", "*"} <= allowed_host_names("0.0.0.0", ("Rig.LAN:8080", "*"))
    args = build_parser().parse_args(["dashboard", "--allow-host", "rig.lan",
                                      "--allow-host", "10.0.0.2"])
    assert args.allow_host == ["rig.lan", "10.0.0.2"]


@pytest.fixture
def strict():
    """A server with short timeouts and few connections."""
    app = DashboardApp(DashboardConfig(idle_timeout_s=0.5, request_timeout_s=3.0,
                                       max_connections=4))
    httpd = make_http_server(app, "127.0.0.1", 0)
    threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.1},
                     daemon=True).start()
    yield app, httpd
    app.stop()
    httpd.shutdown()
    httpd.server_close()


def _closed_after(s: socket.socket, limit: float) -> float | None:
    """Seconds until the server closes ``s`` (None: still open after ``limit``)."""
    t0 = time.monotonic()
    s.settimeout(limit)
    try:
        while s.recv(4096):
            pass
    except TimeoutError:
        return None
    except ConnectionResetError:
        pass
    return time.monotonic() - t0


def test_an_idle_connection_is_closed(strict):
    app, httpd = strict
    s = socket.create_connection(httpd.server_address)
    try:
        took = _closed_after(s, 5.0)
        assert took is not None and took < 2.5  # the idle timeout, not the request deadline
    finally:
        s.close()


def test_a_slow_request_is_closed_at_its_deadline(strict):
    """One byte every 0.3 s keeps the socket timeout (0.5 s) from firing; the request deadline
    (3 s) still closes it."""
    app, httpd = strict
    s = socket.create_connection(httpd.server_address)
    t0 = time.monotonic()
    try:
        for ch in b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 40:
            try:
                s.sendall(bytes([ch]))
            except OSError:
                break
            time.sleep(0.3)
            if time.monotonic() - t0 > 10:
                break
        took = time.monotonic() - t0
        assert 2.5 < took < 6.0, took
        assert app.http_counters["timed_out_requests"] == 1
    finally:
        s.close()


def test_connections_beyond_the_limit_are_refused_and_the_server_recovers(strict):
    app, httpd = strict
    idle = [socket.create_connection(httpd.server_address) for _ in range(4)]
    try:
        time.sleep(0.2)
        extra = socket.create_connection(httpd.server_address)
        assert _closed_after(extra, 2.0) is not None  # closed at once, nothing sent
        extra.close()
        assert app.http_counters["rejected_connections"] >= 1
    finally:
        for s in idle:
            s.close()
    time.sleep(1.0)
    code, _ = _request(httpd.server_address[1], "127.0.0.1", "/api/snapshot")
    assert code == 200


def test_500_held_connections_do_not_lock_a_second_client_out(served):
    """Issue 20: 500 connections held open by one client locked the page out for seconds (64
    allowed, backlog 5). Now one address holds at most max_per_client, the next ones get 503 at
    once, and the page loads for a client from another address."""
    app, port = served
    held = []
    try:
        for _ in range(500):
            s = socket.socket()
            s.setblocking(False)
            s.connect_ex(("127.0.0.1", port))
            held.append(s)
        wait_for(lambda: app.http_counters["rejected_connections"]
                 >= 500 - DashboardConfig().max_per_client, 20)
        busy = socket.create_connection(("127.0.0.1", port), timeout=5)
        answer = busy.recv(4096)  # 503 without a request: the server does not wait for one
        busy.close()
        assert answer.startswith(b"HTTP/1.1 503"), answer
        other = socket.create_connection(("127.0.0.1", port), timeout=5,
                                         source_address=("127.0.0.2", 0))
        with other:
            other.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
            data = b""
            while chunk := other.recv(65536):
                data += chunk
        assert data.startswith(b"HTTP/1.0 200") or data.startswith(b"HTTP/1.1 200"), data[:200]
        assert b"<html" in data.lower()
    finally:
        for s in held:
            s.close()


def test_a_healthy_evaluator_shows_no_problem():
    """Every reference is retired after --max-lag, used or not: on a healthy run that total
    grows with the stream and must not look like an alarm (it was `refs_expired 8049`)."""
    from triax.services.evaluate.live import EvaluatorConfig, EvaluatorCore

    ev = EvaluatorCore(EvaluatorConfig(rig="r", max_lag_s=1.0))
    for i in range(500):  # 5 s at 100 Hz, every estimate matched
        ev.add_reference(ref_msg(i, i * 0.01))
        for v in ("madgwick", "ekf_dcm"):
            ev.add_estimate(est_msg(v, i, i * 0.01))
    counters = {**ev.counters, **ev.pending_counts(), "errors": 0}  # as the service reports
    assert counters["references"] == 500 and counters["matched"] == 1000
    assert counters["refs_retired"] > 300  # retired, each one used
    core = DashboardCore(DashboardConfig(rig="r"))
    _, data = core.on_health(ServiceHealth(rig="r", seq=0, t_device_ns=0, t_host_ns=0,
                                           service="evaluator", state="running",
                                           counters=counters))
    assert data["problems"] == {}
    # a real problem does show
    _, data = core.on_health(ServiceHealth(rig="r", seq=1, t_device_ns=0, t_host_ns=0,
                                           service="evaluator", state="running",
                                           counters={**counters, "estimates_expired": 3}))
    assert data["problems"] == {"estimates_expired": 3}


def test_names_from_the_bus_are_bounded():
    clock = FakeClock()
    app = DashboardApp(DashboardConfig(rig="r", max_variants=4, max_services=3), clock)
    for i in range(50):
        clock.t += 0.1
        app.handle(err_msg(f"v{i}", 1, 0.01))
        app.handle(ServiceHealth(rig="r", seq=0, t_device_ns=0, t_host_ns=0, service=f"s{i}",
                                 state="running"))
    snap = app.core.snapshot()
    assert snap["variants"] == ["v46", "v47", "v48", "v49"]  # the newest: the oldest went
    assert sorted(snap["health"]) == ["s47", "s48", "s49"]
    assert snap["evicted"] == {"variants": 46, "services": 47}
    assert app.core.rates_counters()["evicted_variants"] == 46
    # a variant that keeps talking stays; the silent one goes
    clock.t += 1
    app.handle(err_msg("v46", 2, 0.02))
    app.handle(err_msg("new", 1, 0.01))
    assert sorted(app.core.snapshot()["variants"]) == ["new", "v46", "v48", "v49"]


def test_the_magnetometer_calibration_is_shown():
    from triax.schemas import MagCalibrationState

    core = DashboardCore(DashboardConfig(rig="r"))
    name, data = core.on_magcal(MagCalibrationState(
        rig="r", seq=0, t_device_ns=0, t_host_ns=0, mode="auto", state="applied",
        coverage=0.29, min_coverage=0.2, fits=2, offset_gauss=(0.025, 0.0251, 0.0086),
        matrix=((1, 0, 0), (0, 1, 0), (0, 0, 1)), field_gauss=0.4412,
        rms_residual_gauss=0.00127))
    assert name == "magcal" and data["coverage_pct"] == 29.0
    assert data["residual_mgauss"] == 1.27 and data["offset_mgauss"] == [25.0, 25.1, 8.6]
    assert core.snapshot()["magcal"] == data


def test_the_error_streams_totals_are_not_problems():
    """Every service counts the streams it takes (``in_<stream>``), the recorder what it wrote
    (``written_<kind>``), the evaluator what it published: for the ``error`` streams (the scored
    pairs) those names matched the problem pattern, and a healthy run showed ~5000 "problems"
    on the dashboard, the recorder and the evaluator. Real failures still show."""
    from triax.services.evaluate.dashboard.server import problems

    from triax.health import IN_PREFIX

    healthy = {f"{IN_PREFIX}error.madgwick": 5132, f"{IN_PREFIX}error": 5132,
               "eos_error.eskf": 1, "written_error": 30954, "published_error": 30846,
               "errors_out": 30846, "write_errors": 0, "errors": 0}
    assert problems(healthy) == {}
    bad = {**healthy, "write_errors": 2, "errors": 1, "in_errors_dropped": 4}
    assert problems(bad) == {"write_errors": 2, "errors": 1, "in_errors_dropped": 4}


def fs_msg(variant: str, tilt_rad, heading_rad, phase: str = "running"):
    from triax.schemas import FilterStateSample

    return FilterStateSample(rig="r", seq=3, t_device_ns=0, t_host_ns=0, variant=variant,
                             input_seq=7, phase=phase, gyro_bias_rad_s=(0.0, 0.0, 0.0),
                             acc_innovation=0.0, mag_innovation=0.0, mag_disturbed=False,
                             acc_disturbed=False, flags=0, time_jumps=0,
                             tilt_std_rad=tilt_rad, heading_std_rad=heading_rad)


def test_the_claimed_sigma_is_shown_in_degrees_and_forgotten_with_its_variant():
    """A Kalman variant's FilterState carries the σ its covariance claims (rad): the page gets
    it in degrees beside the RMS; an unknown claim (no magnetometer) stays None; a variant
    evicted to keep the page bounded takes its claim with it."""
    clock = FakeClock()
    app = DashboardApp(DashboardConfig(rig="r", max_variants=2), clock)
    core = app.core
    name, data = core.on_filter_state(fs_msg("eskf", math.radians(0.5), None))
    assert name == "claim"
    assert data == {"v": "eskf", "phase": "running", "tilt_deg": 0.5, "heading_deg": None,
                    "seq": 3}
    app.handle(fs_msg("ekf_dcm", 0.01, math.radians(4.68)))
    assert core.snapshot()["claims"]["ekf_dcm"]["heading_deg"] == 4.68
    assert core.counts["claim"] == 2
    clock.t += 1
    app.handle(err_msg("v3", 1, 0.01))  # a third variant: the longest silent (eskf) goes
    assert sorted(core.snapshot()["claims"]) == ["ekf_dcm"]
