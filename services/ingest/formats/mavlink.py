"""``--format mavlink``: a flight controller's MAVLink stream (PX4, ArduPilot …), parsed by
pymavlink, on a serial port (``/dev/ttyACM0``, ``--baud``) or UDP/TCP (``udpin:127.0.0.1:14550``,
``udpout:HOST:PORT``, ``tcp:HOST:PORT``).

IMU samples from one of HIGHRES_IMU (SI units), SCALED_IMU/SCALED_IMU2/SCALED_IMU3 (mg,
mrad/s, mgauss) or RAW_IMU (counts × ``--raw-scale``): ``--message`` picks one, ``auto`` takes
the best one the board sends (in that order; it moves up once when a better one appears).
``--imu-id N`` picks the board's IMU N (HIGHRES_IMU/RAW_IMU ``id`` N, SCALED_IMU for 0,
SCALED_IMU2 for 1, SCALED_IMU3 for 2). The board's own attitude (ATTITUDE_QUATERNION, else
ATTITUDE) becomes a :class:`~triax.services.ingest.records.BoardAttitudeRecord` for the latest
IMU sample, published as variant ``board``. Frames: MAVLink's body frame is FRD and its earth
frame NED — ours are the same (body→NED, z down), so nothing is rotated.

The stream's source is locked to the first system (and component) whose IMU or attitude
messages pass ``--system-id`` (default any); frames from other systems are counted
(``foreign_system``), frames with a bad CRC (``crc_errors``), other bytes (``bad_data``) and
messages of other types (``other_messages``) too, and skipped. The decoder also speaks: a GCS
HEARTBEAT once a second (a board on ``udpout`` learns where to send from it), and with
``--request-rate HZ`` MAV_CMD_SET_MESSAGE_INTERVAL for the IMU message and ATTITUDE_QUATERNION
(resent until the board acknowledges it, at most 5 times).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from triax.services.ingest.formats.base import (
    DecoderBase,
    OnceLog,
    option_group,
    sensor_record,
    unit_quat,
)
from triax.services.ingest.formats.clock import DeviceClock
from triax.services.ingest.formats.transport import open_port
from triax.services.ingest.records import BoardAttitudeRecord

from triax.conventions import GRAVITY_M_S2, euler_to_quat

IMU_MESSAGES = ("HIGHRES_IMU", "SCALED_IMU", "RAW_IMU")  #: best first
SCALED_BY_ID = ("SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3")
ATTITUDE_MESSAGES = ("ATTITUDE_QUATERNION", "ATTITUDE")  #: best first
#: ArduPilot's RAW_IMU units (it sends mg, mrad/s, mgauss there too): per LSB, SI
DEFAULT_RAW_SCALE = {"acc": GRAVITY_M_S2 * 1e-3, "gyr": 1e-3, "mag": 1e-3}
HEARTBEAT_S = 1.0
REQUEST_EVERY_S = 3.0
REQUEST_TRIES = 5
GCS_SYSTEM, GCS_COMPONENT = 255, 190  # the ids we send with (a ground station's)
MAV_AUTOPILOT_INVALID = 8
BAD_INPUT = ("crc_errors", "bad_data", "foreign_system", "bad_values")


def _mavlink():
    from pymavlink.dialects.v20 import ardupilotmega

    return ardupilotmega


@dataclass(frozen=True)
class MavlinkOptions:
    message: str = "auto"  #: "auto" or one of IMU_MESSAGES
    imu_id: int = 0
    system_id: int | None = None  #: None: the first system that sends IMU or attitude
    request_rate_hz: float | None = None
    raw_scale: tuple[tuple[str, float], ...] = tuple(DEFAULT_RAW_SCALE.items())
    heartbeat: bool = True


def parse_raw_scale(text: str) -> dict[str, float]:
    """``acc=0.00981,gyr=0.001,mag=0.001`` (SI units per LSB; any subset) → the scale."""
    out = dict(DEFAULT_RAW_SCALE)
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, value = part.partition("=")
        if name not in out:
            raise ValueError(f"unknown --raw-scale name {name!r} (acc, gyr, mag)")
        try:
            v = float(value)
        except ValueError:
            raise ValueError(f"--raw-scale {name}: not a number: {value!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"--raw-scale {name} must be positive")
        out[name] = v
    return out


def _imu_kind(msg_type: str, msg, imu_id: int) -> str | None:
    """The IMU_MESSAGES name of an IMU message of the chosen IMU, or None."""
    if msg_type in ("HIGHRES_IMU", "RAW_IMU"):
        return msg_type if getattr(msg, "id", 0) == imu_id else None
    if msg_type in SCALED_BY_ID:
        return "SCALED_IMU" if SCALED_BY_ID.index(msg_type) == imu_id else None
    return None


class MavlinkDecoder(DecoderBase):
    """Bytes of a MAVLink stream → IMU and board-attitude records (see the module). Never
    raises on input."""

    def __init__(self, opts: MavlinkOptions | None = None) -> None:
        self.opts = opts = opts or MavlinkOptions()
        self.mod = _mavlink()
        self.rx = self._parser()
        self.tx = self.mod.MAVLink(None, srcSystem=GCS_SYSTEM, srcComponent=GCS_COMPONENT)
        self.raw_scale = dict(opts.raw_scale)
        self.source: tuple[int, int] | None = None
        self.target: tuple[int, int] | None = None  # whom requests go to
        self.imu_kind: str | None = None if opts.message == "auto" else opts.message
        self.att_kind: str | None = None
        self.clocks: dict[str, DeviceClock] = {}
        self._seq = 0
        self._last_imu: tuple[int, int] | None = None  # (seq, t_ns) of the latest IMU sample
        self._board_for: int | None = None  # the IMU seq the last board record was for
        self._next_heartbeat = 0.0
        self._next_request = 0.0
        self._last_t = -1
        self.once = OnceLog()
        self.c = {"bytes_in": 0, "messages": 0, "imu_samples": 0, "board_samples": 0,
                  "crc_errors": 0, "bad_data": 0, "skipped_bytes": 0, "foreign_system": 0,
                  "foreign_component": 0, "other_messages": 0, "other_imu_messages": 0,
                  "bad_values": 0, "board_unpaired": 0, "parser_errors": 0,
                  "requests_sent": 0, "requests_accepted": 0, "requests_refused": 0,
                  "heartbeats_sent": 0, "send_failures": 0, "clock_resets": 0}

    def _parser(self):
        rx = self.mod.MAVLink(None)
        rx.robust_parsing = True
        return rx

    # ---- input -------------------------------------------------------------------------------
    def scan(self, data: bytes) -> list:
        self.c["bytes_in"] += len(data)
        try:
            msgs = self.rx.parse_buffer(bytes(data)) or []
        except Exception as exc:  # noqa: BLE001 — pymavlink's own failure: count, start afresh
            self.c["parser_errors"] += 1
            self.once("mav-parser", f"mavlink: the parser failed ({exc!r}); restarted")
            self.rx = self._parser()
            return []
        out: list = []
        for msg in msgs:
            rec = self._message(msg)
            if rec is not None:
                out.append(rec)
        return out

    def _message(self, msg):
        kind = msg.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "CRC" in reason:
                self.c["crc_errors"] += 1
            else:
                self.c["bad_data"] += 1
                self.c["skipped_bytes"] += len(getattr(msg, "data", b"") or b"")
            return None
        self.c["messages"] += 1
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.opts.system_id is not None and src[0] != self.opts.system_id or \
                self.source is not None and src[0] != self.source[0]:
            self.c["foreign_system"] += 1
            return None
        if kind == "HEARTBEAT":
            self._heartbeat(msg, src)
            return None
        if kind == "COMMAND_ACK":
            self._ack(msg)
            return None
        imu = _imu_kind(kind, msg, self.opts.imu_id)
        if imu is None and kind not in ATTITUDE_MESSAGES:
            self.c["other_imu_messages" if kind in (*SCALED_BY_ID, "HIGHRES_IMU", "RAW_IMU")
                   else "other_messages"] += 1
            return None
        if self.source is None:
            self.source = self.target = src
        elif src != self.source:
            self.c["foreign_component"] += 1
            return None
        return self._imu(imu, msg) if imu is not None else self._attitude(kind, msg)

    def _heartbeat(self, msg, src) -> None:
        if self.target is None and getattr(msg, "autopilot", MAV_AUTOPILOT_INVALID) != \
                MAV_AUTOPILOT_INVALID:
            self.target = src
        self.c["other_messages"] += 1

    def _ack(self, msg) -> None:
        if getattr(msg, "command", None) != self.mod.MAV_CMD_SET_MESSAGE_INTERVAL:
            self.c["other_messages"] += 1
            return
        if msg.result == self.mod.MAV_RESULT_ACCEPTED:
            self.c["requests_accepted"] += 1
        else:
            self.c["requests_refused"] += 1
            self.once("mav-refused", f"mavlink: the board refused SET_MESSAGE_INTERVAL "
                      f"(result {msg.result})")

    def _takes(self, kind: str, order: tuple[str, ...], current: str | None) -> bool:
        """Whether a message of ``kind`` is the stream's: the current kind, or a better one
        (IMU messages only with ``--message auto``)."""
        if current is None or kind == current:
            return True
        better = order is ATTITUDE_MESSAGES or self.opts.message == "auto"
        return better and order.index(kind) < order.index(current)

    def _clock(self, kind: str, ns_per_tick: float, wrap: int | None) -> DeviceClock:
        clock = self.clocks.get(kind)
        if clock is None:
            clock = self.clocks[kind] = DeviceClock(ns_per_tick, wrap)
            clock.start_after(self._last_t)
        return clock

    def _imu(self, kind: str, msg):
        if not self._takes(kind, IMU_MESSAGES, self.imu_kind):
            self.c["other_imu_messages"] += 1
            return None
        self.imu_kind = kind
        try:
            acc = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float)
            gyr = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float)
            mag = np.array([msg.xmag, msg.ymag, msg.zmag], dtype=float)
            if kind == "HIGHRES_IMU":
                temp = float(msg.temperature)
                t = self._clock(kind, 1e3, None)(msg.time_usec)
            else:
                cdeg = int(getattr(msg, "temperature", 0) or 0)
                temp = cdeg / 100.0 if cdeg else None  # 0: no temperature (the spec)
                if kind == "SCALED_IMU":
                    acc, gyr, mag = acc * GRAVITY_M_S2 * 1e-3, gyr * 1e-3, mag * 1e-3
                    t = self._clock(kind, 1e6, 1 << 32)(msg.time_boot_ms)
                else:
                    s = self.raw_scale
                    acc, gyr, mag = acc * s["acc"], gyr * s["gyr"], mag * s["mag"]
                    t = self._clock(kind, 1e3, None)(msg.time_usec)
        except (AttributeError, TypeError, ValueError, OverflowError):
            t = None
        rec = None if t is None else sensor_record(self._seq, t, gyr, acc, mag, temp)
        if rec is None:
            self.c["bad_values"] += 1
            return None
        self._seq += 1
        self._last_t = t
        self._last_imu = (rec.seq, t)
        self.c["imu_samples"] += 1
        return rec

    def _attitude(self, kind: str, msg):
        if not self._takes(kind, ATTITUDE_MESSAGES, self.att_kind):
            self.c["other_messages"] += 1
            return None
        self.att_kind = kind
        try:
            if kind == "ATTITUDE_QUATERNION":
                q = unit_quat((msg.q1, msg.q2, msg.q3, msg.q4))
            else:
                e = np.array([msg.roll, msg.pitch, msg.yaw], dtype=float)
                q = unit_quat(euler_to_quat(e)) if np.all(np.isfinite(e)) else None
        except (AttributeError, TypeError, ValueError):
            q = None
        if q is None:
            self.c["bad_values"] += 1
            return None
        if self._last_imu is None or self._board_for == self._last_imu[0]:
            self.c["board_unpaired"] += 1  # no IMU sample to pair with, or it has one already
            return None
        self._board_for = self._last_imu[0]
        self.c["board_samples"] += 1
        return BoardAttitudeRecord(self._last_imu[0], self._last_imu[1], q)

    def reset_stream(self) -> list:
        """The port closed: a frame cut off is lost; the lock, clocks and seq go on."""
        self.rx = self._parser()
        return []

    def counters_dict(self) -> dict[str, int]:
        c = dict(self.c)
        c["clock_resets"] = sum(k.resets for k in self.clocks.values())
        return c

    # ---- output ------------------------------------------------------------------------------
    def _request_ids(self) -> list[int]:
        m = self.mod
        kind = self.imu_kind or "HIGHRES_IMU"
        name = SCALED_BY_ID[min(self.opts.imu_id, 2)] if kind == "SCALED_IMU" else kind
        return [getattr(m, f"MAVLINK_MSG_ID_{name}"), m.MAVLINK_MSG_ID_ATTITUDE_QUATERNION]

    def outgoing(self, now: float | None = None) -> bytes:
        """What to send now: the heartbeat when due, the stream request when due."""
        now = time.monotonic() if now is None else now
        m, out = self.mod, b""
        if self.opts.heartbeat and now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_S
            out += self.tx.heartbeat_encode(m.MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0,
                                            m.MAV_STATE_ACTIVE).pack(self.tx)
            self.c["heartbeats_sent"] += 1
        rate = self.opts.request_rate_hz
        target = self.target or ((self.opts.system_id, 1) if self.opts.system_id else None)
        if rate and target and now >= self._next_request and \
                self.c["requests_sent"] < REQUEST_TRIES * 2 and self.c["requests_accepted"] < 2:
            self._next_request = now + REQUEST_EVERY_S
            for msg_id in self._request_ids():
                out += self.tx.command_long_encode(
                    target[0], target[1], m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                    1e6 / rate, 0, 0, 0, 0, 0).pack(self.tx)
                self.c["requests_sent"] += 1
        return out


class MavlinkPort:
    """A port (serial, UDP, TCP) that sends the decoder's :meth:`~MavlinkDecoder.outgoing`
    before each read."""

    def __init__(self, port, decoder: MavlinkDecoder) -> None:
        self.port = port
        self.decoder = decoder

    @property
    def in_waiting(self) -> int:
        return self.port.in_waiting

    @property
    def timeout(self):
        return self.port.timeout

    @timeout.setter
    def timeout(self, value) -> None:
        self.port.timeout = value

    def read(self, n: int = 1) -> bytes:
        data = self.decoder.outgoing()
        if data:
            try:
                self.port.write(data)
            except Exception:  # noqa: BLE001 — a full or gone link: the read will tell
                self.decoder.c["send_failures"] += 1
        return self.port.read(n)

    def close(self) -> None:
        self.port.close()


# ---- command line ---------------------------------------------------------------------------
def add_arguments(parser) -> list:
    g = option_group(parser, "--format mavlink", "a MAVLink flight controller on --port "
                                  "/dev/ttyACM0, udpin:HOST:PORT, udpout:HOST:PORT or "
                                  "tcp:HOST:PORT (docs/inputs.md)")
    return [
        g.add_argument("--message", choices=("auto", *IMU_MESSAGES), default="auto",
                       help="the IMU message to take (default auto: HIGHRES_IMU, else "
                       "SCALED_IMU[2|3], else RAW_IMU, whichever the board sends)"),
        g.add_argument("--imu-id", type=int, choices=(0, 1, 2), default=0,
                       help="which of the board's IMUs (default 0: the first)"),
        g.add_argument("--system-id", type=int, default=None, metavar="ID",
                       help="take only this MAVLink system (default: the first that sends IMU "
                       "or attitude)"),
        g.add_argument("--request-rate", type=float, default=None, metavar="HZ",
                       help="ask the board for the IMU message and ATTITUDE_QUATERNION at HZ "
                       "(MAV_CMD_SET_MESSAGE_INTERVAL)"),
        g.add_argument("--raw-scale", default="", metavar="acc=A,gyr=G,mag=M",
                       help="RAW_IMU's units per count in m/s², rad/s, gauss (default "
                       "ArduPilot's: 1 mg, 1 mrad/s, 1 mgauss)"),
        g.add_argument("--no-heartbeat", action="store_true",
                       help="do not send a GCS heartbeat once a second"),
    ]


def options(args) -> MavlinkOptions:
    return MavlinkOptions(message=args.message, imu_id=args.imu_id, system_id=args.system_id,
                          request_rate_hz=args.request_rate,
                          raw_scale=tuple(parse_raw_scale(args.raw_scale or "").items()),
                          heartbeat=not args.no_heartbeat)


def check(args) -> str | None:
    try:
        parse_raw_scale(getattr(args, "raw_scale", "") or "")
    except ValueError as exc:
        return str(exc)
    rate = getattr(args, "request_rate", None)
    if rate is not None and not (math.isfinite(rate) and 0 < rate <= 10_000):
        return "--request-rate must be between 0 and 10000 Hz"
    sid = getattr(args, "system_id", None)
    if sid is not None and not 1 <= sid <= 255:
        return "--system-id must be 1…255"
    try:
        _mavlink()
    except ImportError:
        return "--format mavlink needs pymavlink (pip install pymavlink)"
    return None


def decoder(cfg) -> MavlinkDecoder:
    return MavlinkDecoder(cfg.format_options)


def open(url: str, baud: int, timeout: float, decoder: MavlinkDecoder) -> MavlinkPort:  # noqa: A001
    return MavlinkPort(open_port(url, baud, timeout, write_timeout=0), decoder)
