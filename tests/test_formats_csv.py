"""``--format csv``: the decoder line by line, and the ingest service on a real pty printing
what an Arduino sketch prints (a banner, a header that does not match its rows, data)."""

from __future__ import annotations

import os
import threading
import time
import tty

import numpy as np
import pytest
from support import free_port, wait_for
from triax.schemas import ImuSample, ServiceHealth, keys
from triax.schemas.imu import MISSING_MAG
from triax.services.ingest.formats.clock import DeviceClock, HostClock
from triax.services.ingest.formats.csv_lines import (
    CsvDecoder,
    CsvOptions,
    header_columns,
    parse_columns,
)
from triax.services.ingest.service import IngestConfig, IngestService

from triax.bus import BusSettings, open_bus
from triax.conventions import GRAVITY_M_S2

FULL = ("t_ms", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz")


def dec(columns=FULL, **kw) -> CsvDecoder:
    return CsvDecoder(CsvOptions(columns=columns, **kw))


def test_columns_name_vectors_time_skips_and_signs():
    lay = parse_columns("t_us,_,gx,gy,gz,-ax,ay,-az")
    assert lay.n_fields == 8 and lay.time == (0, "t_us") and not lay.has_mag
    assert (5, "a", 0, -1.0) in lay.vectors and (2, "g", 0, 1.0) in lay.vectors
    for bad, why in (("ax,ay,az,gx,gy", "lack gz"), ("ax,ay,az,gx,gy,gz,mx", "all three"),
                     ("t_ms,t_us,ax,ay,az,gx,gy,gz", "more than one time"),
                     ("ax,ax,ay,az,gx,gy,gz", "twice"), ("ax,ay,az,gx,gy,gz,speed", "unknown")):
        with pytest.raises(ValueError, match=why):
            parse_columns(bad)


def test_units_and_a_sample_in_si():
    d = dec(gyr_unit="deg/s", acc_unit="g", mag_unit="uT")
    (r,) = d.feed(b"1000,0.0,0.0,-1.0,90,0,-180,20,0,40\n")
    assert r.t_device_ns == 1_000_000_000
    assert r.reading.acc_m_s2 == pytest.approx([0, 0, -GRAVITY_M_S2])
    assert r.reading.gyr_rad_s == pytest.approx([np.pi / 2, 0, -np.pi])
    assert r.reading.mag_gauss == pytest.approx([0.2, 0, 0.4])
    d = dec(gyr_unit="rad/s", acc_unit="m/s2", mag_unit="nT")
    (r,) = d.feed(b"0,1,2,3,0.1,0.2,0.3,20000,0,40000\n")
    assert r.reading.acc_m_s2 == pytest.approx([1, 2, 3])
    assert r.reading.gyr_rad_s == pytest.approx([0.1, 0.2, 0.3])
    assert r.reading.mag_gauss == pytest.approx([0.2, 0, 0.4])
    d = dec(("ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz"), mag_unit="gauss")
    (r,) = d.feed(b"0 0 1 0 0 0 0.2 0 0.4\n")  # whitespace-separated
    assert r.reading.mag_gauss == pytest.approx([0.2, 0, 0.4])


def test_header_line_names_the_columns():
    names = ["time_ms", "AccX", "AccY", "AccZ", "GyroX", "GyroY", "GyroZ", "MagX", "MagY",
             "MagZ"]
    assert header_columns(names) == list(FULL)
    assert header_columns(["acc_x", "acc_y", "acc_z", "gyro x", "gyro y", "gyro z", "temp"]) \
        == ["ax", "ay", "az", "gx", "gy", "gz", "temp_c"]
    assert header_columns(["Initializing", "MPU6050"]) is None  # a banner is no header
    assert header_columns(["1", "2", "3", "4", "5", "6"]) is None
    d = CsvDecoder()
    out = d.feed(b"Adafruit MPU6050 test!\nMPU6050 Found!\nax;ay;az;gx;gy;gz\n0;0;1;1;2;3\n")
    assert len(out) == 1 and d.c["bad_lines"] == 3 and d.c["headers"] == 1
    assert np.isnan(out[0].reading.mag_gauss).all()  # no magnetometer columns: 6D


def test_bad_lines_are_counted_and_skipped_never_fatal():
    d = dec()
    good = b"10,0,0,1,0,0,0,20,0,40\n"
    bad = [b"Booting...\n",  # banner
           b"t_ms,ax,ay,az,gx,gy,gz,mx,my,mz\n",  # a header, though --columns are given
           b"10,0,0,1,0,0\n",  # too few fields
           b"10,0,0,1,0,0,0,20,0,40,7\n",  # too many
           b"10,0,0,x,0,0,0,20,0,40\n",  # not a number
           b"10,nan,0,1,0,0,0,20,0,40\n",  # not finite
           b"10,0,0,1,1e9,0,0,20,0,40\n",  # gyro out of any range
           b"10,0,0,\xff\xfe,0,0,0,20,0,40\n",  # not ASCII
           b"1" * 600 + b"\n",  # overlong
           b"-5,0,0,1,0,0,0,20,0,40\n"]  # negative time
    out = []
    for b in bad:
        out += d.feed(good + b)
    assert len(out) == len(bad)
    assert d.counters_dict()["bad_lines"] == len(bad)
    assert [r.seq for r in out] == list(range(len(bad)))
    assert d.feed(b"\n\r\n") == [] and d.counters_dict()["bad_lines"] == len(bad)  # blank


def test_a_partial_line_at_the_port_closing_is_a_bad_line():
    d = dec()
    d.feed(b"10,0,0,1,0,0,0,20,0,40\n10,0,0")
    d.reset_stream()
    assert d.counters_dict()["bad_lines"] == 1


def test_trailing_delimiter_and_negated_columns():
    d = dec(("t_ms", "ax", "-ay", "-az", "gx", "-gy", "-gz"))
    (r,) = d.feed(b"5,0.1,0.2,1.0,1,2,3,\n")
    assert r.reading.acc_m_s2 == pytest.approx(np.array([0.1, -0.2, -1.0]) * GRAVITY_M_S2)
    assert r.reading.gyr_rad_s == pytest.approx(np.deg2rad([1, -2, -3]))


def test_millis_wrap_and_board_reset():
    d = dec()
    times = [4294967286, 4294967296 - 1, 4, 14, 3, 13]  # wrap at 2³² ms, then a reset at 3
    out = d.feed(b"".join(f"{t},0,0,1,0,0,0,20,0,40\n".encode() for t in times))
    t = [r.t_device_ns for r in out]
    assert t[1] - t[0] == 9_000_000 and t[2] - t[1] == 5_000_000 and t[3] - t[2] == 10_000_000
    assert t[4] > t[3] and t[5] - t[4] == 10_000_000  # continues after the reset
    c = d.counters_dict()
    assert (c["clock_wraps"], c["clock_resets"]) == (1, 1)
    # micros(): wraps at 2³² µs
    # a 64-bit counter in a t_ms column is taken as it is, not folded into 32 bits
    d = dec()
    out = d.feed(b"".join(f"{t},0,0,1,0,0,0,20,0,40\n".encode()
                          for t in (5_000_000_000, 5_000_000_010)))
    assert [r.t_device_ns for r in out] == [5_000_000_000_000_000, 5_000_000_010_000_000]
    # a time beyond the bus's range (2⁶² ns, 146 years) is a bad line
    d = dec(("t_s", "ax", "ay", "az", "gx", "gy", "gz"))
    assert d.feed(b"1e10,0,0,1,0,0,0\n") == [] and d.counters_dict()["bad_lines"] == 1
    c2 = DeviceClock(1e3, 1 << 32)
    a, b = c2((1 << 32) - 100), c2(900)
    assert b - a == 1_000_000 and c2.wraps == 1


def test_host_time_stands_in_without_a_time_column():
    now = [1_000_000_000]
    d = CsvDecoder(CsvOptions(columns=FULL[1:]), host_clock=HostClock(lambda: now[0]))
    line = b"0,0,1,0,0,0,20,0,40\n"
    first = d.feed(line)
    now[0] += 40_000_000
    out = d.feed(line * 4)  # four lines in one read: spread over the 40 ms since
    t = [r.t_device_ns for r in first + out]
    assert t == sorted(t) and len(set(t)) == 5
    assert t[-1] == now[0] and t[1] - t[0] == pytest.approx(10_000_000, abs=1)


def test_unit_mixup_is_told(caplog):
    d = dec()
    with caplog.at_level("WARNING", logger="triax.ingest"):
        d.feed(b"10,0,0,9.81,0,0,0,20,0,40\n" * 60)
    assert "--acc-unit m/s2" in caplog.text


# ---- the service on a real pty ------------------------------------------------------------
class Board:
    """A pty printing like a board on USB serial, reachable through ``link``."""

    def __init__(self, link: str):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        path = os.ttyname(slave)
        os.close(slave)
        if os.path.lexists(link):
            os.unlink(link)
        os.symlink(path, link)
        self.link = link

    def print(self, text: str) -> None:
        os.write(self.master, text.encode())

    def unplug(self) -> None:
        os.close(self.master)
        os.unlink(self.link)


def test_a_pty_board_with_a_banner_and_a_mismatched_header(tmp_path):
    rig = f"csv{free_port()}"
    link = str(tmp_path / "ttyACM0")
    board = Board(link)
    bus = open_bus(BusSettings(listen=(f"tcp/127.0.0.1:{free_port()}",)))
    imu, health = [], []
    bus.subscribe(ImuSample, keys.imu(rig), imu.append)
    bus.subscribe(ServiceHealth, keys.health(rig, "ingest"), health.append)
    opts = CsvOptions(columns=("t_ms", "ax", "ay", "az", "gx", "gy", "gz"), gyr_unit="rad/s")
    svc = IngestService(IngestConfig(port=link, rig=rig, input_format="csv",
                                     format_options=opts, health_period_s=0.2,
                                     backoff_min_s=0.05, backoff_max_s=0.2), bus)
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    try:
        assert wait_for(lambda: svc.state == "running")
        time.sleep(0.2)
        # the header names mag columns the rows do not have: it is a bad line, rows are fine
        board.print("\r\nMPU-6050 demo v1.2\r\nt,ax,ay,az,gx,gy,gz,mx,my,mz\r\n")
        for i in range(20):
            board.print(f"{i * 10},0.00,0.00,-1.00,0.010,0.000,0.000\r\n")
        assert wait_for(lambda: len(imu) == 20)
        assert [m.seq for m in imu] == list(range(20))
        assert all(m.missing == MISSING_MAG for m in imu)
        assert imu[1].t_device_ns - imu[0].t_device_ns == 10_000_000
        assert imu[0].acc_m_s2 == pytest.approx((0, 0, -GRAVITY_M_S2))
        assert wait_for(lambda: health and health[-1].counters.get("bad_lines") == 2)
        c = health[-1].counters
        assert c["bad_input"] == 2 and c["errors"] == 0 and c["port_errors"] == 0
        # unplugged and plugged back: the board resets (millis() from 0), ingest goes on
        board.unplug()
        assert wait_for(lambda: svc.counters["port_errors"] + svc.counters["open_failures"])
        board = Board(link)
        assert wait_for(lambda: svc.state == "running" and svc.counters["reconnects"] >= 1)
        time.sleep(0.2)
        for i in range(5):
            board.print(f"{i * 10},0.00,0.00,-1.00,0.010,0.000,0.000\r\n")
        assert wait_for(lambda: len(imu) == 25)
        assert [m.seq for m in imu] == list(range(25))
        t = [m.t_device_ns for m in imu]
        assert all(b > a for a, b in zip(t, t[1:], strict=False))  # no time going back
        assert wait_for(lambda: health[-1].counters.get("clock_resets") == 1)
    finally:
        svc.stop()
        th.join(5)
        board.unplug()
        bus.close()
    assert not th.is_alive()
