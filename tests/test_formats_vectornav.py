"""``--format vectornav`` against the example messages printed in VectorNav's manuals.

Sources (the examples are quoted exactly; each one's checksum is the manual's):
- VN-100 User Manual UM001 (firmware v2.1.0.0, document revision 2.22), section 7.2.3 "Yaw,
  Pitch, Roll, Magnetic, Acceleration, and Angular Rates" (register 27, async header YMR),
  "Example Response"; section 3.8 "Checksum / CRC" (3.8.1 the bypass ``*XX``, 3.8.2 the 8-bit
  XOR, 3.8.3 the 16-bit CRC's C function ``calculateCRC``).
- The same register set as printed in the VersaSync User Manual's appendix (its legacy
  VectorNav 300 IMU), 5.3.4.3 VNQMR (register 15), 5.3.4.7 VNMAR (register 20),
  5.3.4.1 VNYPR (register 8).
- VN-200 User Manual UM004, 5.11.1 "SerialCount" (``$VNYPR,…,T1162704*2F``) and 5.11.7
  "ErrorMode" (``$VNERR,03*72``).
"""

from __future__ import annotations

import numpy as np
import pytest
from triax.services.ingest.formats.vectornav import VectorNavDecoder, checksum8, crc16
from triax.services.ingest.records import BoardAttitudeRecord

from triax.conventions import euler_to_quat, quat_angle, quat_conj, quat_multiply

YMR_27 = (b"$VNRRG,27,+006.380,+000.023,-001.953,+1.0640,-0.2531,+3.0614,+00.005,+00.344,"
          b"-09.758,-0.001222,-0.000450,-0.001218*4F")
QMR_15 = (b"$VNRRG,15,-0.017057,-0.000767,+0.056534,+0.998255,+1.0670,-0.2568,+3.0696,"
          b"-00.019,+00.320,-09.802,-0.002801,-0.001186,-0.001582*65")
MAR_20 = (b"$VNRRG,20,+1.0684,-0.2578,+3.0649,-00.005,+00.341,-09.780,-0.000963,+0.000840,"
          b"-0.000466*64")
YPR = b"$VNYPR,+010.071,+000.278,-002.026*60"
YPR_COUNT = b"$VNYPR,+010.071,+000.278,-002.026,T1162704*2F"
ERR = b"$VNERR,03*72"


def feed(*lines: bytes):
    d = VectorNavDecoder()
    return d, d.feed(b"".join(line + b"\r\n" for line in lines))


def test_the_manuals_checksums_are_what_we_compute():
    for line in (YMR_27, QMR_15, MAR_20, YPR, YPR_COUNT, ERR, b"$VNRRG,11*73"):
        body, ck = line[1:].split(b"*")
        assert checksum8(body) == int(ck, 16)


def test_crc16_is_the_manuals_calculate_crc():
    def calculate_crc(data: bytes) -> int:  # UM001 3.8.3, transcribed
        crc = 0
        for b in data:
            crc = ((crc >> 8) | (crc << 8)) & 0xFFFF
            crc ^= b
            crc ^= (crc & 0xFF) >> 4
            crc ^= (crc << 12) & 0xFFFF
            crc ^= ((crc & 0x00FF) << 5) & 0xFFFF
        return crc

    for data in (b"123456789", YMR_27[1:-3], QMR_15[1:-3], b""):
        assert crc16(data) == calculate_crc(data)
    assert crc16(b"123456789") == 0x31C3
    body = YMR_27[1:-3]
    d, out = feed(b"$" + body + b"*" + f"{crc16(body):04X}".encode())
    assert len(out) == 2 and d.c["checksum_errors"] == 0


def test_ymr_example_gives_the_sample_and_the_sensors_attitude():
    d, (imu, board) = feed(YMR_27)
    assert imu.reading.mag_gauss == pytest.approx([1.0640, -0.2531, 3.0614])
    assert imu.reading.acc_m_s2 == pytest.approx([0.005, 0.344, -9.758])
    assert imu.reading.gyr_rad_s == pytest.approx([-0.001222, -0.000450, -0.001218])
    assert isinstance(board, BoardAttitudeRecord) and board.seq == imu.seq
    assert board.t_device_ns == imu.t_device_ns
    q = euler_to_quat(np.deg2rad([-1.953, 0.023, 6.380]))  # roll, pitch, yaw
    assert board.quat_wxyz == pytest.approx(q)


def test_qmr_example_scalar_last_and_the_same_frame_as_ymr():
    """The manual's QMR and YMR examples are of the same resting sensor (their fields agree to
    a few thousandths): its quaternion, read scalar-last as body→NED, is the rotation its yaw,
    pitch and roll give — within 0.15°, the two examples' own difference."""
    _, (imu, board) = feed(QMR_15)
    assert board.quat_wxyz == pytest.approx([0.998255, -0.017057, -0.000767, 0.056534],
                                            abs=2e-6)
    assert imu.reading.acc_m_s2 == pytest.approx([-0.019, 0.320, -9.802])
    _, (_, from_ypr) = feed(YMR_27)
    diff = quat_multiply(quat_conj(np.array(board.quat_wxyz)), np.array(from_ypr.quat_wxyz))
    assert np.rad2deg(quat_angle(diff)) < 0.15
    # at rest the accelerometer reads specific force: up, -z in these z-down axes
    assert imu.reading.acc_m_s2[2] < -9.7


def test_mar_example_is_a_sample_without_an_attitude():
    _, out = feed(MAR_20)
    (imu,) = out
    assert imu.reading.gyr_rad_s == pytest.approx([-0.000963, 0.000840, -0.000466])


def test_other_sentences_errors_and_the_serial_count_suffix():
    d, out = feed(YPR, YPR_COUNT, ERR, b"$VNRRG,11*73")
    assert out == []
    assert (d.c["other_messages"], d.c["sensor_errors"]) == (3, 1)
    body = YMR_27[1:-3] + b",T1162704"
    d, out = feed(b"$" + body + f"*{checksum8(body):02X}".encode())
    assert len(out) == 2 and d.c["bad_lines"] == 0


def test_bad_checksums_garbled_and_unchecked_lines():
    flipped = YMR_27.replace(b"+006.380", b"+006.389")  # one digit changed in transit
    garbled = (b"$VNRRG,20,+1.0684,-0.2578,+3.0649,-00.005,+00.341,-09.780,-0.0.000840,"
               b"-0.000466*64")  # the VN-100 manual's MAR example as one web copy mangled it
    d, out = feed(flipped, YMR_27.replace(b"*4F", b"*4"), garbled, b"MPU ready",
                  b"+000.023,-001.953,+1.0640*11", YMR_27)
    assert len(out) == 2  # only the intact example
    assert d.c["checksum_errors"] == 3 and d.c["bad_lines"] == 2
    # the manual's bypass (*XX) and SerialChecksum off are taken, and counted
    body = YMR_27[:-3]
    d, out = feed(body + b"*XX", body)
    assert len(out) == 4 and d.c["unchecked_lines"] == 2
    # a field count that is not the sentence's, unchecked: a bad line
    d, out = feed(b"$VNYMR,+006.380,+000.023*XX", b"$VNQMR,0,0,0,0,1,0,0,0,0,-9.8,0,0,0*XX")
    assert out == [] and d.c["bad_lines"] == 1 and d.c["bad_values"] == 1  # zero quaternion


def test_host_time_and_seq_run_on():
    d, out = feed(YMR_27, MAR_20, QMR_15)
    imu = [r for r in out if not isinstance(r, BoardAttitudeRecord)]
    assert [r.seq for r in imu] == [0, 1, 2]
    t = [r.t_device_ns for r in imu]
    assert t == sorted(t) and len(set(t)) == 3
