"""Board → PC wire protocol: framing, and a stream decoder that survives bad input.

Frame (all multi-byte fields big-endian; docs/wire-protocol.md has the byte-by-byte table)::

    0xA5 0x5A | LEN u8 | TYPE u8 | SEQ u16 | PAYLOAD (LEN − 3 bytes) | CRC16 u16

``LEN`` counts TYPE + SEQ + PAYLOAD. CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no
reflection, no final xor) over LEN … PAYLOAD. Types (each with a fixed length):

- 0x01 IMU burst: ``t_us u32`` (device clock, µs, wraps) + the 12 ADIS16405 burst words → 36 B
- 0x02 encoders: ``t_us u32`` + three 16-bit counters → 18 B
- 0x03 board attitude (the reference firmware's own filter): ``t_us u32``, the IMU frame's
  ``SEQ u16``, ``flags u16``, ``filter u8``, the quaternion as four IEEE-754 ``float32`` → 33 B

:class:`FrameDecoder` finds frames in a byte stream (resynchronising after garbage, counting
CRC failures and truncated frames). :class:`RigStreamDecoder` turns frames into
:class:`ImuRecord` / :class:`EncoderRecord` with 64-bit sequence numbers and nanosecond device
times (wraps removed), and counts sequence gaps, EA-flagged and stale (ND = 0) samples.
A board-attitude frame becomes a :class:`~.records.BoardAttitudeRecord` of the IMU sample it
names. Nothing here raises on input bytes.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, field

import numpy as np
from triax.services.ingest.adis16405 import (
    DEFAULT_SCALES,
    AdisReading,
    AdisScales,
    decode_bursts,
)
from triax.services.ingest.decoder import DecoderBase
from triax.services.ingest.encoders import EncoderUnwrapper
from triax.services.ingest.records import BoardAttitudeRecord

SYNC = b"\xa5\x5a"
TYPE_IMU = 0x01
TYPE_ENCODER = 0x02
TYPE_BOARD_ATTITUDE = 0x03
#: LEN (TYPE + SEQ + PAYLOAD) of each known type.
FRAME_LEN = {TYPE_IMU: 3 + 4 + 24, TYPE_ENCODER: 3 + 4 + 6,
             TYPE_BOARD_ATTITUDE: 3 + 4 + 2 + 2 + 1 + 16}
#: The ``filter`` byte of a board-attitude frame: which of the firmware's filters made it.
BOARD_FILTERS = {1: "eskf", 2: "ekf_dcm_ext"}
HEADER = 4  # sync + LEN + TYPE
OVERHEAD = 2 + 1 + 2  # sync, LEN, CRC
_IMU = struct.Struct(">I12H")
_ENC = struct.Struct(">I3H")
_BOARD = struct.Struct(">IHHB4f")
_SEQ = struct.Struct(">H")


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (check value of b"123456789" is 0x29B1)."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_frame(frame_type: int, seq: int, payload: bytes) -> bytes:
    body = bytes([3 + len(payload), frame_type & 0xFF]) + _SEQ.pack(seq & 0xFFFF) + payload
    if len(body) - 1 > 255:
        raise ValueError("payload too long for one frame")
    return SYNC + body + crc16(body).to_bytes(2, "big")


def encode_imu_frame(seq: int, t_us: int, words) -> bytes:
    return encode_frame(TYPE_IMU, seq, _IMU.pack(t_us & 0xFFFFFFFF, *[w & 0xFFFF for w in words]))


def encode_encoder_frame(seq: int, t_us: int, counts) -> bytes:
    return encode_frame(TYPE_ENCODER, seq,
                        _ENC.pack(t_us & 0xFFFFFFFF, *[int(c) & 0xFFFF for c in counts]))


def encode_board_attitude_frame(seq: int, t_us: int, imu_seq: int, quat_wxyz, flags: int = 0,
                                filter_id: int = 2) -> bytes:
    """The reference firmware's estimate frame (the C writer in firmware/core/protocol.c makes
    the same bytes; tests/test_firmware_host.py checks it)."""
    return encode_frame(TYPE_BOARD_ATTITUDE, seq, _BOARD.pack(
        t_us & 0xFFFFFFFF, imu_seq & 0xFFFF, flags & 0xFFFF, filter_id & 0xFF,
        *[float(v) for v in quat_wxyz]))


@dataclass(frozen=True)
class Frame:
    """A frame that passed its CRC."""

    type: int
    seq: int  # 16-bit, as sent
    payload: bytes


@dataclass
class FrameCounters:
    bytes_in: int = 0
    frames: int = 0
    crc_errors: int = 0
    truncated: int = 0  # a frame cut short (a new sync inside its span, or the stream ended)
    bad_header: int = 0  # sync found but LEN/TYPE impossible
    skipped_bytes: int = 0  # bytes discarded while hunting for a sync


class FrameDecoder:
    """Incremental frame finder: ``feed(bytes) -> list[Frame]``; never raises on content."""

    MAX_BUFFER = 1 << 16

    def __init__(self) -> None:
        self._buf = bytearray()
        self.counters = FrameCounters()

    def feed(self, data: bytes) -> list[Frame]:
        self.counters.bytes_in += len(data)
        self._buf += data
        return self._scan()

    def _scan(self) -> list[Frame]:
        out: list[Frame] = []
        buf = self._buf
        c = self.counters
        pos = 0
        n = len(buf)
        while True:
            i = buf.find(SYNC, pos)
            if i < 0:
                # keep a trailing 0xA5: it may be the first half of a sync
                keep = n - 1 if n > pos and buf[n - 1] == SYNC[0] else n
                c.skipped_bytes += keep - pos
                pos = keep
                break
            c.skipped_bytes += i - pos
            pos = i
            if n - i < HEADER:
                break
            length, ftype = buf[i + 2], buf[i + 3]
            if FRAME_LEN.get(ftype) != length:
                c.bad_header += 1
                pos = i + 1
                continue
            total = 2 + 1 + length + 2
            if n - i < total:
                break
            end = i + total
            body = bytes(buf[i + 2:end - 2])
            if crc16(body) != (buf[end - 2] << 8 | buf[end - 1]):
                if buf.find(SYNC, i + 2, end) >= 0:
                    c.truncated += 1
                else:
                    c.crc_errors += 1
                pos = i + 1
                continue
            out.append(Frame(ftype, body[2] << 8 | body[3], body[4:]))
            c.frames += 1
            pos = end
        del buf[:pos]
        if len(buf) > self.MAX_BUFFER:  # cannot happen with fixed-length types; belt and braces
            c.skipped_bytes += len(buf)
            buf.clear()
        return out

    def flush(self) -> list[Frame]:
        """End of stream (or port closed): a pending partial frame counts as truncated, and the
        frames after its start are still recovered (a cut frame costs only itself)."""
        out: list[Frame] = []
        buf = self._buf
        while buf:
            i = buf.find(SYNC)
            if i < 0:
                self.counters.skipped_bytes += len(buf)
                buf.clear()
                break
            if len(buf) - i >= 3 and buf[i + 2] in FRAME_LEN.values():
                self.counters.truncated += 1
            self.counters.skipped_bytes += i + 1
            del buf[: i + 1]
            out += self._scan()
        return out


SEQ_MOD = 1 << 16
TIME_MOD = 1 << 32


@dataclass
class _Epoch:
    """One run of the board between resets: the 64-bit values its raw SEQ 0 and ``t_us`` 0
    map to. Shared by the IMU and encoder streams, so both number a frame alike."""

    number: int
    seq_base: int
    t_base_us: int


def clock_disagrees(ds: int, dt_us: int, period_us: float) -> bool:
    """A forward SEQ jump of ``ds`` frames and a clock step of ``dt_us`` that cannot be the same
    stretch of time: the clock's count of periods is off by more than 1 + ds/20 frames."""
    return ds > 1 and period_us > 0 and abs(dt_us / period_us - ds) > 1 + ds / 20


class _StreamClock:
    """One stream's 16-bit SEQ and 32-bit µs clock → 64-bit sequence and µs.

    Wraps are removed (less than half a range between two frames). A **board reset** — SEQ
    repeating or going back, the clock going back, or a SEQ jump the clock does not agree with
    (:func:`clock_disagrees`: a board up longer than half the 32-bit clock range, 36 min, comes
    back at a clock value that looks ahead) — starts a new epoch instead of counting the jump as
    lost frames: the 64-bit values then continue just after the largest ones any stream has
    given, so they stay strictly increasing, and the epoch's first frame is one clock period
    after the last one before the reset.
    """

    def __init__(self) -> None:
        self.epoch: _Epoch | None = None
        self.last_seq: int | None = None  # raw
        self.last_t: int = 0  # raw
        self.seq_u = 0  # unwrapped within the epoch
        self.t_u = 0
        self.out_seq = -1
        self.out_t = -1
        self.period_us = 0.0  # smoothed one-frame clock step

    def update(self, seq: int, t_us: int, decoder: RigStreamDecoder) -> tuple[int, int, int]:
        """→ (64-bit seq, 64-bit µs, frames missing before this one)."""
        missing = 0
        if self.last_seq is None:
            self.epoch = decoder.current_epoch()
            self.seq_u, self.t_u = seq, t_us
        else:
            ds = (seq - self.last_seq) % SEQ_MOD
            dt = (t_us - self.last_t) % TIME_MOD
            if ds == 0 or ds >= SEQ_MOD // 2 or dt >= TIME_MOD // 2 or \
                    clock_disagrees(ds, dt, self.period_us):
                self.epoch = decoder.epoch_after(self.epoch, self.period_us)
                self.seq_u, self.t_u = seq, t_us
                if self.epoch.seq_base + seq <= self.out_seq or \
                        self.epoch.t_base_us + t_us <= self.out_t:  # frames lost around it
                    self.epoch = decoder.new_epoch(self.period_us)
                self.period_us = 0.0  # the rebooted board may run at another rate
            else:
                missing = ds - 1
                self.seq_u += ds
                self.t_u += dt
                if ds == 1:
                    self.period_us += (dt - self.period_us) / 16 if self.period_us else dt
        self.last_seq, self.last_t = seq, t_us
        self.out_seq = self.epoch.seq_base + self.seq_u
        self.out_t = self.epoch.t_base_us + self.t_u
        decoder.note(self.out_seq, self.out_t)
        return self.out_seq, self.out_t, missing


@dataclass(frozen=True)
class ImuRecord:
    seq: int
    t_device_ns: int
    reading: AdisReading
    words: tuple[int, ...] = ()


@dataclass(frozen=True)
class EncoderRecord:
    seq: int
    t_device_ns: int
    counts: tuple[int, int, int]
    counts_unwrapped: tuple[int, int, int]


@dataclass
class StreamCounters:
    imu_samples: int = 0
    encoder_samples: int = 0
    ea_samples: int = 0  # IMU samples with any EA bit set
    stale_samples: int = 0  # IMU samples with any ND bit clear
    seq_gaps: int = 0  # number of jumps
    lost_frames: int = 0  # frames missing in those jumps
    seq_resets: int = 0  # board resets (SEQ repeated or went back, or the clock went back)
    reset_lost_frames: int = 0  # frames missing around those resets, by the host's clock
    board_samples: int = 0  # board-attitude frames decoded into records
    board_lost: int = 0  # board-attitude frames missing (their own SEQ jumped)
    board_unpaired: int = 0  # … naming no IMU sample seen in the last half SEQ range
    board_invalid: int = 0  # … whose quaternion is not finite or not near unit norm
    per_stream_gaps: dict[str, int] = field(default_factory=lambda: {"imu": 0, "encoder": 0})


class RigStreamDecoder(DecoderBase):
    """Bytes → IMU and encoder records, with all the bad-input counters."""

    def __init__(self, scales: AdisScales = DEFAULT_SCALES) -> None:
        self.scales = scales
        self.frames = FrameDecoder()
        self.counters = StreamCounters()
        self._clock = {TYPE_IMU: _StreamClock(), TYPE_ENCODER: _StreamClock()}
        self._enc = EncoderUnwrapper()
        self._epoch = _Epoch(0, 0, 0)
        self._max_seq = -1
        self._max_t = -1
        #: the host time (ns) the frames being decoded were read at, when the reader says
        self.host_ns: int | None = None
        self._board_stream = False  # the board sends its own estimate of each IMU sample
        #: … and the latest scanned sample's has not been scanned yet (it follows its sample
        #: by the filter's run time: a reader that stops may wait for it)
        self.estimate_due = False
        self._last_host_ns: int | None = None
        self._board_last_seq: int | None = None
        self._board_epoch = 0

    # ---- epochs (board resets), shared by the streams -------------------------------------
    def current_epoch(self) -> _Epoch:
        return self._epoch

    def new_epoch(self, period_us: float) -> _Epoch:
        """A board reset. The frames missing around it — sent before it that never arrived,
        and after it before the reader was back — are estimated from the host's clock (the
        time without frames over the stream's period) and left as a gap in the 64-bit seq,
        so every consumer counts them as lost."""
        self.counters.seq_resets += 1
        missing = self._missing_by_host_clock(period_us)
        self.counters.reset_lost_frames += missing
        self.counters.lost_frames += missing
        self._epoch = _Epoch(self._epoch.number + 1, self._max_seq + 1 + missing,
                             self._max_t + max(round(period_us), 1) * (missing + 1))
        return self._epoch

    def _missing_by_host_clock(self, period_us: float) -> int:
        if self.host_ns is None or self._last_host_ns is None or period_us <= 0:
            return 0
        return max(0, round((self.host_ns - self._last_host_ns) / 1000 / period_us) - 1)

    def epoch_after(self, epoch: _Epoch, period_us: float) -> _Epoch:
        """The epoch a stream enters at a reset: the one another stream already entered, or
        a new one."""
        return self._epoch if self._epoch.number > epoch.number else self.new_epoch(period_us)

    def note(self, seq: int, t_us: int) -> None:
        self._max_seq = max(self._max_seq, seq)
        self._max_t = max(self._max_t, t_us)
        if self.host_ns is not None:
            self._last_host_ns = self.host_ns

    def _track(self, frame: Frame, t_us: int, name: str) -> tuple[int, int]:
        c = self.counters
        seq, t, missing = self._clock[frame.type].update(frame.seq, t_us, self)
        if missing:
            c.seq_gaps += 1
            c.lost_frames += missing
            c.per_stream_gaps[name] += 1
        return seq, t * 1000

    def _board(self, frame: Frame) -> BoardAttitudeRecord | None:
        """A board-attitude frame → the record of the IMU sample it names, whose 64-bit seq
        and time follow from the IMU stream's latest (the estimate comes right after its
        sample; one naming a sample more than half a SEQ range back, or ahead, is counted as
        unpaired). Its own SEQ only counts lost frames: it takes no part in the epochs."""
        c = self.counters
        last, epoch = self._board_last_seq, self._board_epoch
        self._board_last_seq, self._board_epoch = frame.seq, self._epoch.number
        if last is not None and epoch == self._epoch.number:  # a board reset is no loss
            ds = (frame.seq - last) % SEQ_MOD
            if 1 < ds < SEQ_MOD // 2:
                c.board_lost += ds - 1
        t_us, imu_seq, flags, _filter, *quat = _BOARD.unpack(frame.payload)
        clock = self._clock[TYPE_IMU]
        back = (clock.last_seq - imu_seq) % SEQ_MOD if clock.last_seq is not None else SEQ_MOD
        if back >= SEQ_MOD // 2 or clock.out_seq - back < 0:
            c.board_unpaired += 1
            return None
        norm = float(np.sqrt(sum(v * v for v in quat)))
        if not (0.5 < norm < 2.0):  # also NaN and inf
            c.board_invalid += 1
            return None
        t_ns = max(0, clock.out_t - (clock.last_t - t_us) % TIME_MOD) * 1000
        c.board_samples += 1
        return BoardAttitudeRecord(clock.out_seq - back, t_ns,
                                   tuple(float(v) / norm for v in quat), flags)

    def feed(self, data: bytes) -> list[ImuRecord | EncoderRecord | BoardAttitudeRecord]:
        return self.records(self.scan(data))

    def scan(self, data: bytes) -> list[Frame]:
        """The complete frames in ``data`` (and what came before it), not yet decoded: a
        reader that publishes every few ms scans each read and decodes what it publishes at
        once (:meth:`records`), in order."""
        got = self.frames.feed(data)
        for frame in got:
            if frame.type == TYPE_BOARD_ATTITUDE:
                self._board_stream, self.estimate_due = True, False
            elif frame.type == TYPE_IMU and self._board_stream:
                self.estimate_due = True
        return got

    def records(self, frames: list[Frame], host_ns: list[int] | None = None
                ) -> list[ImuRecord | EncoderRecord | BoardAttitudeRecord]:
        """Scanned frames → records, one per frame, in order (sequence and clock tracking
        run here; a board-attitude frame that names no sample is counted instead).
        ``host_ns``: when each frame was read (what a board reset's missing frames are
        estimated from)."""
        out: list = []
        imu: list[tuple[int, int, int, tuple[int, ...]]] = []  # (index, seq, t_ns, words)
        c = self.counters
        for i, frame in enumerate(frames):  # sequence and clock tracking, frame by frame
            if host_ns is not None:
                self.host_ns = host_ns[i]
            if frame.type == TYPE_IMU:
                t_us, *words = _IMU.unpack(frame.payload)
                seq, t_ns = self._track(frame, t_us, "imu")
                imu.append((len(out), seq, t_ns, tuple(words)))
                out.append(None)
            elif frame.type == TYPE_ENCODER:
                t_us, *counts = _ENC.unpack(frame.payload)
                seq, t_ns = self._track(frame, t_us, "encoder")
                unwrapped = self._enc.update_counts(counts)
                c.encoder_samples += 1
                out.append(EncoderRecord(seq, t_ns, tuple(counts), unwrapped))
            elif frame.type == TYPE_BOARD_ATTITUDE:
                rec = self._board(frame)
                if rec is not None:
                    out.append(rec)
        if imu:  # the bursts of the read, decoded together
            readings = decode_bursts(np.array([w for *_, w in imu], dtype=np.int64),
                                     self.scales)
            for (i, seq, t_ns, words), reading in zip(imu, readings, strict=True):
                c.imu_samples += 1
                if reading.alarm:
                    c.ea_samples += 1
                if reading.stale:
                    c.stale_samples += 1
                out[i] = ImuRecord(seq, t_ns, reading, words)
        return out

    def flush(self) -> list[ImuRecord | EncoderRecord]:
        """End of stream: the records still in the buffer (see :meth:`FrameDecoder.flush`)."""
        return self.records(self.frames.flush())

    def reset_stream(self) -> list[ImuRecord | EncoderRecord]:
        """After a disconnect: what the buffered bytes still hold; partial bytes are dropped
        (counted) but sequence tracking goes on, so a gap across the outage is visible."""
        self.estimate_due = False
        return self.flush()

    def counters_dict(self) -> dict[str, int]:
        f = self.frames.counters
        c = self.counters
        return {
            "bytes_in": f.bytes_in, "frames": f.frames, "crc_errors": f.crc_errors,
            "truncated": f.truncated, "bad_header": f.bad_header,
            "skipped_bytes": f.skipped_bytes, "imu_samples": c.imu_samples,
            "encoder_samples": c.encoder_samples, "ea_samples": c.ea_samples,
            "stale_samples": c.stale_samples, "seq_gaps": c.seq_gaps,
            "lost_frames": c.lost_frames, "seq_resets": c.seq_resets,
            "reset_lost_frames": c.reset_lost_frames,
            "imu_seq_gaps": c.per_stream_gaps["imu"],
            "encoder_seq_gaps": c.per_stream_gaps["encoder"],
            "board_samples": c.board_samples, "board_lost": c.board_lost,
            "board_unpaired": c.board_unpaired, "board_invalid": c.board_invalid,
        }


def words_array(records: list[ImuRecord]) -> np.ndarray:
    return np.array([r.words for r in records], dtype=np.int64)
