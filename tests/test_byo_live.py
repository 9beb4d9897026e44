"""Bring your own IMU, live, through `triax up`: a CSV board on a real pty and a MAVLink
stream over UDP (sent by pymavlink) each feed the whole pipeline; every accepted sample is
estimated by every variant, the board's own estimate is recorded, and a board unplugged and
plugged back (pty closed and reopened; the UDP sender stopped and restarted) is picked up
again. Also: what `triax up` and `triax status` say about these inputs."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest
from support import UpRun, free_port, triax_cmd, up_port_args, wait_for
from triax.services.ingest.sim_writer import PtySink

from triax.recording import read_log
from triax.status import Seen, format_status

VARIANTS = ("madgwick", "ekf_dcm")


def _recorded(out: Path, rig: str) -> dict[str, list]:
    """The run's recording: bus messages per key (samples of batches), and ingest's last
    health."""
    (path,) = sorted(out.glob("*.mcap"))
    records, _ = read_log(path)
    got: dict[str, list] = {}
    for r in records:
        if r.is_bus and r.topic.startswith(f"triax/{rig}/"):
            got.setdefault(r.topic, []).extend(r.messages())
    return got


def _every_sample_estimated(got: dict, rig: str, n: int) -> list[int]:
    imu = [m.seq for m in got[f"triax/{rig}/imu"]]
    assert len(imu) == n and imu == sorted(set(imu))
    for v in VARIANTS:
        assert sorted(m.input_seq for m in got[f"triax/{rig}/attitude/{v}"]) == imu, v
    return imu


def _ingest_counters(got: dict, rig: str) -> dict:
    return got[f"triax/{rig}/health/ingest"][-1].counters


def _ingest_logged(run: UpRun, text: str, after: int = 0) -> bool:
    return any("ingest" in line and text in line for line in run.lines[after:])


@pytest.mark.slow
def test_up_with_a_csv_board_on_a_pty_unplugged_and_plugged_back(tmp_path):
    rig = f"byocsv{free_port()}"
    link = str(tmp_path / "ttyACM0")
    board = PtySink(link)
    run = UpRun(tmp_path / "rec", rig, "--port", link, "--format", "csv",
                "--columns", "t_ms,ax,ay,az,gx,gy,gz,mx,my,mz", "--gyr-unit", "rad/s",
                "--variants", ",".join(VARIANTS))
    lines = 0

    def boot(sink: PtySink, n: int) -> None:
        """A sketch from reset: a banner, a header that does not match the rows, data at
        ~200 Hz with millis() from 0."""
        nonlocal lines
        sink.wait_reader()
        sink.write(b"\r\nICM-20948 ready\r\ntime,accX,accY,accZ,gyrX,gyrY,gyrZ\r\n")
        for i in range(n):
            sink.write(f"{i * 5},0.01,-0.02,-0.99,{0.2 * (i % 50 < 25):.3f},0,0.01,"
                       f"21.5,-3.0,40.2\r\n".encode())
            lines += 1
            time.sleep(0.005)
        sink.drain()

    watch = None
    try:
        watch = run.watch(run.wait_running())
        boot(board, 400)
        board.close()  # unplugged
        mark = len(run.lines)
        assert wait_for(lambda: _ingest_logged(run, "failed", mark)
                        or _ingest_logged(run, "cannot open", mark), 30), run.text[-2000:]
        board = PtySink(link)  # plugged back: the board resets
        boot(board, 300)
        assert wait_for(lambda: watch.counter("ingest", "published_imu") >= lines, 30)
    finally:
        if watch is not None:
            watch.close()
        code = run.stop()
        board.close()
    assert code == 0, run.text[-3000:]
    got = _recorded(tmp_path / "rec", rig)
    _every_sample_estimated(got, rig, lines)
    assert f"triax/{rig}/attitude/board" not in got  # a CSV board has no attitude of its own
    imu = got[f"triax/{rig}/imu"]
    assert all(m.missing == 0 for m in imu)
    t = [m.t_device_ns for m in imu]
    assert all(b > a for a, b in zip(t, t[1:], strict=False))
    c = _ingest_counters(got, rig)
    assert c["bad_lines"] == c["bad_input"] == 4  # two banners, two headers
    assert c["clock_resets"] == 1 and c["reconnects"] >= 1
    assert f"triax/{rig}/eval/madgwick" not in got  # no reference: nothing scored


def _mavlink_sender(port: int, n: int, t0_us: int, sent: list) -> None:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                      source_component=1)
    try:
        for i in range(n):
            t = t0_us + i * 10_000
            conn.mav.heartbeat_send(2, 12, 0, 0, 4)
            conn.mav.highres_imu_send(t, 0.05, -0.1, -9.79, 0.3 * (i % 100 < 50), 0.0, 0.02,
                                      0.21, -0.03, 0.40, 1013, 0, 0, 30.0, 0x1FF, 0)
            conn.mav.attitude_quaternion_send(t // 1000, 0.9999, 0.01, 0.0, 0.0, 0, 0, 0)
            sent.append(t)
            time.sleep(0.01)
    finally:
        conn.close()


@pytest.mark.slow
def test_up_with_a_mavlink_stream_over_udp_stopped_and_restarted(tmp_path):
    pytest.importorskip("pymavlink")
    rig = f"byomav{free_port()}"
    port = free_port()
    run = UpRun(tmp_path / "rec", rig, "--port", f"udpin:127.0.0.1:{port}", "--format",
                "mavlink", "--variants", ",".join(VARIANTS))
    sent: list[int] = []
    watch = None
    try:
        watch = run.watch(run.wait_running())
        # UDP keeps nothing for a socket not yet bound: send once ingest listens
        assert wait_for(lambda: _ingest_logged(run, "reading udpin"), 60), run.text[-2000:]
        _mavlink_sender(port, 300, 5_000_000, sent)
        # the sender is gone: ingest stalls, and goes on
        assert wait_for(lambda: getattr(watch.health("ingest"), "state", None) == "stalled", 30)
        _mavlink_sender(port, 200, 0, sent)  # restarted: its clock from 0
        assert wait_for(lambda: watch.counter("ingest", "published_imu") >= len(sent), 30)
    finally:
        if watch is not None:
            watch.close()
        code = run.stop()
    assert code == 0, run.text[-3000:]
    got = _recorded(tmp_path / "rec", rig)
    imu = _every_sample_estimated(got, rig, len(sent))
    board = got[f"triax/{rig}/attitude/board"]
    assert [m.input_seq for m in board] == imu  # one board estimate per sample, recorded
    assert {m.variant for m in board} == {"board"}
    c = _ingest_counters(got, rig)
    assert c["clock_resets"] == 1 and c["bad_input"] == 0 and c["imu_samples"] == len(sent)


# ---- the command lines ----------------------------------------------------------------------
def test_up_passes_ingest_options_through_and_the_format_needs_a_port(tmp_path):
    res = subprocess.run(triax_cmd("up", "--dry-run", "--port", "udpin:127.0.0.1:14550",
                                   "--format", "mavlink", "--request-rate", "100",
                                   "--imu-id", "1", "--no-heartbeat"),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    (ingest,) = [line for line in res.stdout.splitlines() if line.startswith("ingest:")]
    assert "--format mavlink" in ingest and "--request-rate 100.0" in ingest
    assert "--imu-id 1" in ingest and "--no-heartbeat" in ingest
    assert "--format binary" not in ingest and "sim:" not in res.stdout
    res = subprocess.run(triax_cmd("up", "--dry-run", "--format", "csv"),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "--port" in res.stderr
    dev = tmp_path / "ttyUSB0"
    dev.write_text("")
    res = subprocess.run(triax_cmd("up", "--port", str(dev), "--format", "csv", "--columns",
                                   "ax,ay,az,gx,gy", "--out", str(tmp_path / "r"),
                                   *up_port_args()),
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "--columns" in res.stderr and "gz" in res.stderr


def test_ingest_refuses_bad_format_options_at_once():
    res = subprocess.run(triax_cmd("ingest", "--port", "udpin:127.0.0.1:1", "--format",
                                   "mavlink", "--raw-scale", "acc=-1"),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "--raw-scale" in res.stderr


def test_status_shows_the_bad_input():
    from triax.schemas import ServiceHealth

    msg = ServiceHealth(rig="r", seq=0, t_device_ns=0, t_host_ns=0, service="ingest",
                        state="running", counters={"bad_input": 7, "bad_lines": 7,
                                                   "errors": 0})
    other = ServiceHealth(rig="r", seq=0, t_device_ns=0, t_host_ns=0, service="evaluator",
                          state="idle", counters={"errors": 0})
    now = time.monotonic()
    text = format_status({("", "ingest"): Seen(now, msg), ("", "evaluator"): Seen(now, other)},
                         now)
    head, *rows = text.splitlines()
    col = head.index("bad in")
    ingest = next(r for r in rows if r.startswith("ingest"))
    evaluator = next(r for r in rows if r.startswith("evaluator"))
    assert ingest[col:col + 6].strip() == "7" and evaluator[col:col + 6].strip() == "—"
