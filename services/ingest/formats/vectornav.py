"""``--format vectornav``: a VectorNav sensor's ASCII output (VN-100, VN-200, VN-300 …; manual
UM001, "Serial ASCII" and "Output registers").

Taken: ``$VNYMR`` (yaw, pitch, roll in °, then magnetometer gauss, accelerometer m/s²,
gyro rad/s — register 27), ``$VNQMR`` (the attitude quaternion, scalar last, then the same —
register 15), ``$VNMAR`` (magnetometer, accelerometer, gyro — register 20) and ``$VNIMU`` (the
uncompensated ones and the temperature — register 54); a register read's answer
(``$VNRRG,27,…``) is taken like its asynchronous message. The sensor's own attitude (YMR, QMR)
is published as variant ``board``. Each sentence's checksum is checked: the 8-bit XOR (``*hh``)
or the 16-bit CRC (``*hhhh``, CRC16-CCITT as the manual's ``calculateCRC``); ``*XX`` (the
manual's checksum bypass) and a sentence without a checksum (SerialChecksum off) are taken and
counted (``unchecked_lines``). An appended SerialCount (``,T…``) or SerialStatus (``,S…``)
field is ignored. ``$VNERR`` is counted (``sensor_errors``); other sentences
(``other_messages``), bad checksums (``checksum_errors``), garbled lines (``bad_lines``) and
values out of bounds (``bad_values``) are counted and skipped. The ASCII output carries no
time: the host's arrival time is the device time.

Frames: the sensor's body axes (printed on its case) are x forward, y right, z down; yaw,
pitch, roll are the 3-2-1 Euler angles of the body relative to NED (magnetic north) and the
quaternion the same rotation, body→NED — ours, so nothing is rotated; the accelerometer reads
specific force (−9.8 m/s² on z when level).
"""

from __future__ import annotations

import binascii
import re
from dataclasses import replace
from functools import reduce

import numpy as np
from triax.services.ingest.formats.base import LineDecoder, OnceLog, sensor_record, unit_quat
from triax.services.ingest.formats.clock import HostClock
from triax.services.ingest.records import BoardAttitudeRecord

from triax.conventions import euler_to_quat

#: sentence → (register, fields, the attitude's form)
SENTENCES = {"YMR": (27, 12, "ypr"), "QMR": (15, 13, "quat"), "MAR": (20, 9, None),
             "IMU": (54, 11, None)}
_BY_REGISTER = {reg: name for name, (reg, _, _) in SENTENCES.items()}
_HEAD = re.compile(rb"^VN[A-Z]{3}(,|$)")
_HEX = re.compile(rb"^([0-9A-Fa-f]{2}|[0-9A-Fa-f]{4})$")
_SUFFIX = re.compile(r"^[TS][0-9A-Fa-f]+$")
MAX_LINE = 512
BAD_INPUT = ("checksum_errors", "bad_lines", "bad_values")


def checksum8(body: bytes) -> int:
    """The manual's 8-bit checksum: XOR of the bytes between ``$`` and ``*``."""
    return reduce(lambda a, b: a ^ b, body, 0)


def crc16(body: bytes) -> int:
    """The manual's 16-bit CRC (CRC16-CCITT, polynomial 0x1021, initial value 0: XMODEM)."""
    return binascii.crc_hqx(body, 0)


class VectorNavDecoder(LineDecoder):
    """Bytes of VectorNav ASCII output → IMU and board-attitude records. Never raises on
    input."""

    def __init__(self, host_clock: HostClock | None = None) -> None:
        super().__init__(MAX_LINE, imu_samples=0, board_samples=0, checksum_errors=0,
                         unchecked_lines=0, bad_values=0, other_messages=0, sensor_errors=0)
        self.host = host_clock or HostClock()
        self._seq = 0
        self.once = OnceLog()

    def _checked(self, line: bytes):
        """(sentence name, fields) of a line whose checksum holds, or None (counted)."""
        start = line.find(b"$VN")
        body, star, ck = line[start + 1:].partition(b"*")
        if start < 0 or not _HEAD.match(body):
            self.c["bad_lines"] += 1
            self.once("vn-bad", f"vectornav: skipped a line that is no $VN sentence: "
                      f"{line[:80]!r}")
            return None
        ck = ck.strip()
        if not star or ck.upper() in (b"XX", b"XXXX"):
            self.c["unchecked_lines"] += 1
        elif not (_HEX.match(ck) and (checksum8(body) if len(ck) == 2 else crc16(body))
                  == int(ck, 16)):
            self.c["checksum_errors"] += 1
            self.once("vn-ck", f"vectornav: skipped a sentence with a bad checksum: "
                      f"{line[:80]!r}")
            return None
        text = body.decode("ascii", "replace")
        return text[2:5], text[6:].split(",") if len(text) > 6 else []

    def _sample(self, line: bytes):
        """(IMU reading parts, quaternion or None) of one line, or None."""
        got = self._checked(line)
        if got is None:
            return None
        name, fields = got
        if name == "RRG" and fields:
            name = _BY_REGISTER.get(int(fields[0]) if fields[0].isdigit() else -1, "RRG")
            fields = fields[1:]
        if name == "ERR":
            self.c["sensor_errors"] += 1
            self.once("vn-err", f"vectornav: the sensor reports error {','.join(fields)}")
            return None
        if name not in SENTENCES:
            self.c["other_messages"] += 1
            return None
        _, n, att = SENTENCES[name]
        while len(fields) > n and _SUFFIX.match(fields[-1].strip()):
            fields.pop()  # SerialCount / SerialStatus
        try:
            v = np.array([float(f) for f in fields], dtype=float)
        except ValueError:
            v = np.zeros(0)
        if v.shape != (n,):
            self.c["bad_lines"] += 1
            self.once("vn-fields", f"vectornav: skipped a {name} sentence of {len(fields)} "
                      f"fields ({n} expected): {line[:80]!r}")
            return None
        k = {"ypr": 3, "quat": 4, None: 0}[att]
        quat = None
        if att == "ypr":
            quat = unit_quat(euler_to_quat(np.deg2rad(v[2::-1]))) if np.all(
                np.isfinite(v[:3])) else None
        elif att == "quat":
            quat = unit_quat((v[3], v[0], v[1], v[2]))
        temp = float(v[k + 9]) if name == "IMU" else None
        if att is not None and quat is None:
            self.c["bad_values"] += 1
            return None
        return (v[k + 6:k + 9], v[k + 3:k + 6], v[k:k + 3], temp), quat

    def scan(self, data: bytes) -> list:
        parsed = []
        for line in self.lines.feed(data):
            if not line.strip():
                continue
            self.c["lines"] += 1
            got = self._sample(line)
            if got is None:
                continue
            (gyr, acc, mag, temp), quat = got
            rec = sensor_record(self._seq, 0, gyr, acc, mag, temp)
            if rec is None:
                self.c["bad_values"] += 1
                continue
            self._seq += 1
            parsed.append((rec, quat))
        out: list = []
        for (rec, quat), t in zip(parsed, self.host.times(len(parsed)), strict=True):
            rec = replace(rec, t_device_ns=t)
            out.append(rec)
            if quat is not None:
                out.append(BoardAttitudeRecord(rec.seq, t, quat))
        self.c["imu_samples"] += len(parsed)
        self.c["board_samples"] += len(out) - len(parsed)
        return out


def decoder(cfg) -> VectorNavDecoder:
    return VectorNavDecoder()
