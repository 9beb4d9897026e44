"""``--format mavlink``: every frame here is encoded by pymavlink (never by our code), and the
UDP stream is sent by pymavlink's own ``mavutil`` connection."""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest
from support import free_port, wait_for
from triax.schemas import AttitudeEstimate, ImuSample, ServiceHealth, keys
from triax.services.ingest.formats.mavlink import (
    MavlinkDecoder,
    MavlinkOptions,
    parse_raw_scale,
)
from triax.services.ingest.records import BoardAttitudeRecord
from triax.services.ingest.service import IngestConfig, IngestService

from triax.bus import BusSettings, open_bus
from triax.conventions import GRAVITY_M_S2, euler_to_quat

mavlink = pytest.importorskip("pymavlink.dialects.v20.ardupilotmega")
mavlink1 = pytest.importorskip("pymavlink.dialects.v10.ardupilotmega")


def board(system=1, component=1, v1=False):
    mod = mavlink1 if v1 else mavlink
    return mod.MAVLink(None, srcSystem=system, srcComponent=component)


def highres(tx, t_us, acc=(0.1, 0.2, -9.8), gyr=(0.01, 0.02, 0.03), mag=(0.2, 0.0, 0.4),
            imu_id=0):
    return tx.highres_imu_encode(t_us, *acc, *gyr, *mag, 1013.0, 0, 0, 31.5, 0x1FF,
                                 imu_id).pack(tx)


def quat(tx, t_ms, q=(1.0, 0.0, 0.0, 0.0)):
    return tx.attitude_quaternion_encode(t_ms, *q, 0, 0, 0).pack(tx)


def imu_of(out):
    return [r for r in out if not isinstance(r, BoardAttitudeRecord)]


def test_highres_imu_in_si_and_the_boards_quaternion():
    tx = board()
    d = MavlinkDecoder()
    q = euler_to_quat(np.deg2rad([10.0, -5.0, 120.0]))
    out = d.feed(highres(tx, 1_000_000) + quat(tx, 1000, q) + highres(tx, 1_010_000))
    r0, b, r1 = out
    assert r0.reading.acc_m_s2 == pytest.approx([0.1, 0.2, -9.8], abs=1e-6)
    assert r0.reading.gyr_rad_s == pytest.approx([0.01, 0.02, 0.03], abs=1e-7)
    assert r0.reading.mag_gauss == pytest.approx([0.2, 0.0, 0.4], abs=1e-7)
    assert r0.reading.temp_c == pytest.approx(31.5)
    assert (r0.seq, r0.t_device_ns, r1.seq, r1.t_device_ns) == (0, 1_000_000_000, 1,
                                                                1_010_000_000)
    # the board's estimate belongs to the latest IMU sample; FRD/NED are ours: no rotation
    assert isinstance(b, BoardAttitudeRecord) and (b.seq, b.t_device_ns) == (0, 1_000_000_000)
    assert b.quat_wxyz == pytest.approx(q, abs=1e-6)


def test_scaled_imu_units_and_imu_id():
    tx = board()
    frames = (tx.scaled_imu_encode(1000, 0, 0, -1000, 100, 0, 0, 200, 0, 400, 2500).pack(tx)
              + tx.scaled_imu2_encode(1000, 500, 0, -1000, 0, 0, 0, 0, 0, 0, 0).pack(tx))
    (r,) = MavlinkDecoder().feed(frames)  # SCALED_IMU (imu 0), SCALED_IMU2 skipped
    assert r.reading.acc_m_s2 == pytest.approx([0, 0, -GRAVITY_M_S2])  # mg
    assert r.reading.gyr_rad_s == pytest.approx([0.1, 0, 0])  # mrad/s
    assert r.reading.mag_gauss == pytest.approx([0.2, 0, 0.4])  # mgauss
    assert r.reading.temp_c == pytest.approx(25.0) and r.t_device_ns == 1_000_000_000
    d = MavlinkDecoder(MavlinkOptions(imu_id=1))
    (r,) = d.feed(frames)
    assert r.reading.acc_m_s2[0] == pytest.approx(0.5 * GRAVITY_M_S2)
    assert r.reading.temp_c is None  # 0 means "no temperature"
    assert np.isnan(r.reading.mag_gauss).all()  # a board without a magnetometer sends zeros
    assert d.counters_dict()["other_imu_messages"] == 1


def test_raw_imu_with_raw_scale_and_highres_imu_id():
    tx = board()
    raw = tx.raw_imu_encode(5_000_000, 100, 0, -1000, 10, 0, 0, 300, 0, 0, 0, 0).pack(tx)
    (r,) = MavlinkDecoder().feed(raw)  # ArduPilot's units by default
    assert r.reading.acc_m_s2 == pytest.approx([0.1 * GRAVITY_M_S2, 0, -GRAVITY_M_S2])
    scale = tuple(parse_raw_scale("acc=0.01,gyr=0.002").items())
    (r,) = MavlinkDecoder(MavlinkOptions(raw_scale=scale)).feed(raw)
    assert r.reading.acc_m_s2 == pytest.approx([1.0, 0, -10.0])
    assert r.reading.gyr_rad_s == pytest.approx([0.02, 0, 0])
    assert r.reading.mag_gauss == pytest.approx([0.3, 0, 0])  # mag: the default 1 mgauss
    with pytest.raises(ValueError):
        parse_raw_scale("speed=3")
    two = highres(tx, 1000, imu_id=0) + highres(tx, 1000, acc=(1, 1, 1), imu_id=1)
    (r,) = imu_of(MavlinkDecoder(MavlinkOptions(imu_id=1)).feed(two))
    assert r.reading.acc_m_s2 == pytest.approx([1, 1, 1])


def test_auto_moves_up_to_the_best_imu_message_once():
    tx = board()
    d = MavlinkDecoder()
    out = d.feed(tx.raw_imu_encode(1000, 0, 0, -1000, 0, 0, 0, 1, 0, 0, 0, 0).pack(tx)
                 + highres(tx, 2000) + tx.raw_imu_encode(3000, 0, 0, -1000, 0, 0, 0, 1, 0, 0,
                                                         0, 0).pack(tx) + highres(tx, 3000))
    assert len(out) == 3 and d.imu_kind == "HIGHRES_IMU"
    assert d.counters_dict()["other_imu_messages"] == 1
    t = [r.t_device_ns for r in out]
    assert t == sorted(t)
    fixed = MavlinkDecoder(MavlinkOptions(message="RAW_IMU"))
    assert len(fixed.feed(highres(tx, 1000) + highres(tx, 2000))) == 0


def test_attitude_euler_when_no_quaternion_comes():
    tx = board()
    d = MavlinkDecoder()
    out = d.feed(highres(tx, 1000) + tx.attitude_encode(1, 0.1, -0.2, 1.0, 0, 0, 0).pack(tx))
    assert out[1].quat_wxyz == pytest.approx(euler_to_quat(np.array([0.1, -0.2, 1.0])))
    # once a quaternion came, ATTITUDE is not used; one estimate per IMU sample
    out = d.feed(highres(tx, 2000) + quat(tx, 2) + tx.attitude_encode(2, 0, 0, 0, 0, 0, 0)
                 .pack(tx) + quat(tx, 3))
    assert [type(r).__name__ for r in out] == ["ImuRecord", "BoardAttitudeRecord"]
    c = d.counters_dict()
    assert c["board_unpaired"] == 1 and c["other_messages"] == 1


def test_frames_from_another_system_bad_crc_and_other_types_are_counted_and_skipped():
    tx, stranger = board(1), board(42)
    good = highres(tx, 1000)
    bad = bytearray(highres(tx, 2000))
    bad[20] ^= 0x55  # a payload byte: the CRC fails
    other = tx.sys_status_encode(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0).pack(tx)
    d = MavlinkDecoder()
    out = d.feed(good + bytes(bad) + highres(stranger, 3000) + quat(stranger, 3) + other
                 + b"\x00garbage\xff" + highres(tx, 4000))
    assert [r.t_device_ns for r in out] == [1_000_000, 4_000_000]
    c = d.counters_dict()
    assert (c["crc_errors"], c["foreign_system"], c["other_messages"]) == (1, 2, 1)
    assert c["bad_data"] >= 1 and c["imu_samples"] == 2
    # --system-id takes only that system, whoever comes first
    d = MavlinkDecoder(MavlinkOptions(system_id=42))
    assert [r.t_device_ns for r in d.feed(good + highres(stranger, 3000))] == [3_000_000]


def test_another_component_of_the_locked_system_is_counted():
    autopilot, companion = board(1, 1), board(1, 191)
    d = MavlinkDecoder()
    out = d.feed(highres(autopilot, 1000) + highres(companion, 1500) + quat(companion, 1)
                 + highres(autopilot, 2000))
    assert [r.t_device_ns for r in out] == [1_000_000, 2_000_000]
    assert d.counters_dict()["foreign_component"] == 2


def test_a_refused_stream_request_is_counted_and_resent():
    tx = board(1, 1)
    d = MavlinkDecoder(MavlinkOptions(request_rate_hz=50, system_id=1))
    first = [m.get_type() for m in board(9).parse_buffer(d.outgoing(0.0))]
    assert first.count("COMMAND_LONG") == 2  # --system-id: the target is known at once
    d.feed(tx.command_ack_encode(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                 mavlink.MAV_RESULT_UNSUPPORTED).pack(tx))
    assert d.counters_dict()["requests_refused"] == 1
    again = [m.get_type() for m in board(9).parse_buffer(d.outgoing(5.0))]
    assert again.count("COMMAND_LONG") == 2
    for t in range(10, 100, 5):  # at most 5 tries of both
        d.outgoing(float(t))
    assert d.counters_dict()["requests_sent"] == 10


def test_non_finite_values_are_counted():
    tx = board()
    d = MavlinkDecoder()
    out = d.feed(highres(tx, 1000, gyr=(float("nan"), 0, 0)) + highres(tx, 2000)
                 + quat(tx, 2, (0.0, 0.0, 0.0, 0.0)))
    assert len(out) == 1 and d.counters_dict()["bad_values"] == 2


def test_mavlink1_frames_are_read_too():
    tx = board(v1=True)
    (r,) = MavlinkDecoder().feed(tx.scaled_imu_encode(7, 0, 0, -1000, 0, 0, 0, 0, 0, 0).pack(tx))
    assert r.t_device_ns == 7_000_000


def test_a_restarted_board_starts_a_new_epoch():
    d = MavlinkDecoder()
    first = d.feed(b"".join(highres(board(), 10_000_000 + i * 10_000) for i in range(3)))
    again = d.feed(b"".join(highres(board(), 50_000 + i * 10_000) for i in range(3)))
    t = [r.t_device_ns for r in first + again]
    assert all(b > a for a, b in zip(t, t[1:], strict=False))
    assert [r.seq for r in first + again] == list(range(6))
    assert d.counters_dict()["clock_resets"] == 1


def test_heartbeat_and_stream_request_decode_with_pymavlink_and_stop_once_acknowledged():
    tx = board(3, 1)
    d = MavlinkDecoder(MavlinkOptions(request_rate_hz=200))
    assert d.outgoing(0.0)  # a heartbeat, even before the board is known
    d.feed(tx.heartbeat_encode(2, 12, 0, 0, 4).pack(tx))  # PX4 quadrotor
    rx = board(9)
    msgs = rx.parse_buffer(d.outgoing(1.0))
    kinds = [m.get_type() for m in msgs]
    assert kinds == ["HEARTBEAT", "COMMAND_LONG", "COMMAND_LONG"]
    cmd = msgs[1]
    assert (cmd.target_system, cmd.target_component, cmd.command) == (
        3, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)
    assert {m.param1 for m in msgs[1:]} == {mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
                                            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION}
    assert cmd.param2 == pytest.approx(5000.0)  # µs
    assert d.outgoing(1.5) == b""  # not due yet
    ack = tx.command_ack_encode(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                mavlink.MAV_RESULT_ACCEPTED).pack(tx)
    d.feed(ack + ack)
    assert [m.get_type() for m in rx.parse_buffer(d.outgoing(10.0))] == ["HEARTBEAT"]
    assert d.counters_dict()["requests_accepted"] == 2


def test_serial_link_on_a_pty_both_ways(tmp_path):
    """A board on a (pty) serial port: its pymavlink frames in, our heartbeat and stream
    request out — read back from the board's side and parsed by pymavlink."""
    import os
    import tty

    rig = f"mavpty{free_port()}"
    link = str(tmp_path / "ttyACM0")
    master, slave = os.openpty()
    tty.setraw(slave)
    os.symlink(os.ttyname(slave), link)
    os.close(slave)
    os.set_blocking(master, False)
    bus = open_bus(BusSettings(listen=(f"tcp/127.0.0.1:{free_port()}",)))
    imu = []
    bus.subscribe(ImuSample, keys.imu(rig), imu.append)
    opts = MavlinkOptions(request_rate_hz=100)
    svc = IngestService(IngestConfig(port=link, baud=921600, rig=rig, input_format="mavlink",
                                     format_options=opts, health_period_s=0.2), bus)
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    tx = board(1, 1)
    heard = board(9)
    got = []

    def from_ingest():
        with contextlib.suppress(BlockingIOError):
            got.extend(m.get_type() for m in heard.parse_buffer(os.read(master, 4096)) or [])
        return "COMMAND_LONG" in got

    try:
        assert wait_for(lambda: svc.state == "running")
        time.sleep(0.3)  # pyserial flushes what waits when it opens the port
        os.write(master, tx.heartbeat_encode(2, 12, 0, 0, 4).pack(tx))
        for i in range(20):
            os.write(master, highres(tx, 1000 + i * 5000) + quat(tx, i))
        assert wait_for(lambda: len(imu) == 20)
        assert wait_for(from_ingest, 10), got
        assert "HEARTBEAT" in got
    finally:
        svc.stop()
        th.join(5)
        os.close(master)
        bus.close()
    assert not th.is_alive()


def test_udp_stream_from_pymavlink_through_the_service_with_board_estimates():
    """A pymavlink ``udpout`` sender → ``triax ingest --format mavlink --port udpin:…`` →
    ImuSample and the board's AttitudeEstimate on the bus (variant board, input_seq = the
    sample's seq); the sender stopped and restarted (its clock from 0) is picked up again."""
    from pymavlink import mavutil

    rig = f"mav{free_port()}"
    port = free_port()
    bus = open_bus(BusSettings(listen=(f"tcp/127.0.0.1:{free_port()}",)))
    imu, est, health = [], [], []
    bus.subscribe(ImuSample, keys.imu(rig), imu.append)
    bus.subscribe(AttitudeEstimate, keys.attitude(rig, "board"), est.append)
    bus.subscribe(ServiceHealth, keys.health(rig, "ingest"), health.append)
    svc = IngestService(IngestConfig(port=f"udpin:127.0.0.1:{port}", rig=rig,
                                     input_format="mavlink", health_period_s=0.2), bus)
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()

    def send(n, t0_us):
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                          source_component=1)
        for i in range(n):
            t = t0_us + i * 10_000
            conn.mav.highres_imu_send(t, 0, 0, -9.81, 0.01, 0, 0, 0.2, 0, 0.4, 0, 0, 0, 25,
                                      0x1FF, 0)
            conn.mav.attitude_quaternion_send(t // 1000, 1, 0, 0, 0, 0, 0, 0)
            time.sleep(0.002)
        conn.close()

    try:
        assert wait_for(lambda: svc.state == "running")
        send(50, 1_000_000)
        assert wait_for(lambda: len(imu) == 50 and len(est) == 50)
        assert [e.input_seq for e in est] == [m.seq for m in imu] == list(range(50))
        assert {e.variant for e in est} == {"board"}
        assert all(e.input_t_device_ns == m.t_device_ns for e, m in zip(est, imu, strict=True))
        assert imu[0].missing == 0 and imu[0].mag_gauss == pytest.approx((0.2, 0, 0.4))
        time.sleep(0.5)  # the sender is gone for a while
        send(30, 0)  # restarted: its clock from 0
        assert wait_for(lambda: len(imu) == 80 and len(est) == 80)
        t = [m.t_device_ns for m in imu]
        assert all(b > a for a, b in zip(t, t[1:], strict=False))
        assert wait_for(lambda: health[-1].counters.get("clock_resets") == 1)
        assert health[-1].counters["heartbeats_sent"] >= 1
    finally:
        svc.stop()
        th.join(5)
        bus.close()
    assert not th.is_alive()
