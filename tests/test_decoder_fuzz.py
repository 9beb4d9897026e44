"""Seeded fuzz runs of both ingest decoders: the framed binary protocol
(``services/ingest/protocol.py``) and the thesis's text log (``services/ingest/thesis_log.py``).

Each run builds a hostile stream from a seeded generator that knows what it sent — intact
frames, bit-flipped and cut-off frames, garbage, lost samples, board resets, counter wraps; text
lines with huge, boundary and malformed numbers, overlong lines, stray bytes — feeds it in random
pieces, and checks that the decoder never raises and that its output and counters are exactly
what was sent: every intact frame or valid line decoded, in order, nothing corrupt accepted, a
reset counted as a reset and not as loss.

``TRIAX_FUZZ_INPUTS`` sets the number of inputs per decoder (default 100 000, what CI runs;
``TRIAX_FUZZ_INPUTS=1000000`` is the full run) and ``TRIAX_FUZZ_SEED`` the seed.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field

import numpy as np
import pytest
from triax.services.ingest.protocol import (
    FRAME_LEN,
    SYNC,
    TYPE_ENCODER,
    TYPE_IMU,
    ImuRecord,
    RigStreamDecoder,
    crc16,
    encode_encoder_frame,
    encode_imu_frame,
)
from triax.services.ingest.thesis_log import MAX_LINE, WORD_LIMIT, ThesisLogDecoder

N_INPUTS = int(os.environ.get("TRIAX_FUZZ_INPUTS", "100000"))
SEED = int(os.environ.get("TRIAX_FUZZ_SEED", "20240610"))

def _feed_in_pieces(rng, data: bytes, feed, max_piece: int = 300) -> list:
    out = []
    pos = 0
    while pos < len(data):
        n = int(rng.integers(1, max_piece))
        out += feed(data[pos:pos + n])
        pos += n
    return out


# ---- framed binary protocol ---------------------------------------------------------------
@dataclass
class _Sent:
    """What the generator sent intact, per stream: (boot, index in boot, raw seq, raw t_us,
    payload values)."""

    frames: dict[int, list[tuple]] = field(default_factory=lambda: {TYPE_IMU: [],
                                                                    TYPE_ENCODER: []})
    order: list[tuple[int, int]] = field(default_factory=list)  # (type, position) in order
    boots: int = 1
    inputs: int = 0
    #: damaged pieces left out because CRC-16 accepted them (see _without_crc_collisions)
    collisions: dict[str, int] = field(default_factory=lambda: {"same": 0, "false": 0})


def _flip_bits(rng, frame: bytes) -> bytes:
    """1 to 3 distinct bits flipped (CRC-16/CCITT detects every such error in a frame)."""
    b = bytearray(frame)
    for bit in rng.choice(8 * len(b), size=int(rng.integers(1, 4)), replace=False):
        b[bit // 8] ^= 1 << (bit % 8)
    return bytes(b)


def _reset_is_visible(d_seq: int, d_t: int, period: int) -> bool:
    """docs/wire-protocol.md: a reset is SEQ repeating or going back (by its 16 bits), the
    clock going back (by its 32 bits), or a SEQ jump whose clock step is more than 1 + ds/20
    periods away from ds periods."""
    ds, dt = d_seq % (1 << 16), d_t % (1 << 32)
    if ds == 0 or ds >= 1 << 15 or dt >= 1 << 31:
        return True
    return ds > 1 and abs(dt / period - ds) > 1 + ds / 20


def framed_stream(rng, n_inputs: int) -> tuple[bytes, _Sent]:
    """A stream of samples (an IMU and an encoder frame each, as the rig sends) with every kind
    of damage between and in them."""
    sent = _Sent()
    parts: list[bytes] = []
    intact: set[int] = set()  # indices of the parts that are whole frames
    originals: dict[int, bytes] = {}  # damaged part → the frame it was
    boot, u = 0, 0  # u: sample index within the boot
    seq0 = int(rng.integers(0, 1 << 16))  # joining a board mid-run, near or past a wrap
    t0 = int(rng.integers((1 << 32) - 50_000_000, 1 << 32))
    period = 10_000
    clean = True  # the samples either side of a reset arrive intact (see _check_framed)
    reset_next = False
    seq = t_us = 0
    while sent.inputs < n_inputs:
        r = rng.random()
        if reset_next:  # a board reset: SEQ back to 0 (or anywhere), clock to ~0
            boot += 1
            sent.boots += 1
            u = 0
            last_seq, last_t, last_period = seq, t_us, period
            period = int(rng.choice([500, 3_500, 10_000]))
            while True:  # a reset the stream shows as one (not a SEQ jump its clock agrees to)
                seq0 = 0 if rng.random() < 0.7 else int(rng.integers(0, 1 << 16))
                t0 = int(rng.integers(0, 1000))
                if _reset_is_visible(seq0 - last_seq, t0 - last_t, last_period):
                    break
            clean, reset_next = True, False
            sent.inputs += 1
            continue
        if r < 0.01 and u >= 2:  # samples lost on the way (SEQ and clock move on)
            u += int(rng.integers(1, 6))
            sent.inputs += 1
            continue
        if r < 0.10:  # garbage, sometimes full of sync bytes
            n = int(rng.integers(0, 64))
            blob = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            if rng.random() < 0.3:
                blob = blob.replace(b"\x00", b"\xa5").replace(b"\x01", b"\x5a")
            parts.append(blob)
            sent.inputs += 1
            continue
        seq = (seq0 + u) & 0xFFFF
        t_us = (t0 + u * period) & 0xFFFFFFFF
        # a reset after this sample, once the clock has clearly left its boot value
        reset_next = u >= 2 and t_us >= 2000 and rng.random() < 0.004
        clean = clean or reset_next
        words = [int(x) for x in rng.integers(0, 1 << 16, 12)]
        counts = [int(x) for x in rng.integers(0, 1 << 16, 3)]
        for ftype, frame, values in (
                (TYPE_IMU, encode_imu_frame(seq, t_us, words), tuple(words)),
                (TYPE_ENCODER, encode_encoder_frame(seq, t_us, counts), tuple(counts))):
            damage = 0.0 if clean else rng.random()
            sent.inputs += 1
            if damage < 0.80:
                intact.add(len(parts))
                parts.append(frame)
                sent.frames[ftype].append((boot, u, seq, t_us, values))
                sent.order.append((ftype, len(sent.frames[ftype]) - 1))
            elif damage < 0.90:
                originals[len(parts)] = frame
                parts.append(_flip_bits(rng, frame))
            elif damage < 0.96:
                originals[len(parts)] = frame
                parts.append(frame[:int(rng.integers(1, len(frame)))])
            # else: the frame is lost outright
        clean = False
        u += 1
    return _without_crc_collisions(parts, intact, originals, sent), sent


def _crc_collisions(data: bytes, starts: set[int]) -> list[int]:
    """Offsets, other than ``starts``, where a whole frame passes its CRC: a cut-off frame or
    garbage spliced with what follows that CRC-16 accepts by chance (1 in 65 536)."""
    out = []
    i = data.find(SYNC)
    while i >= 0:
        if i not in starts and i + 4 <= len(data) and FRAME_LEN.get(data[i + 3]) == data[i + 2]:
            end = i + 2 + 1 + data[i + 2] + 2
            if end <= len(data) and crc16(data[i + 2:end - 2]) == int.from_bytes(
                    data[end - 2:end], "big"):
                out.append(i)
        i = data.find(SYNC, i + 1)
    return out


def _without_crc_collisions(parts: list[bytes], intact: set[int], originals: dict[int, bytes],
                            sent: _Sent) -> bytes:
    """The stream, with every damaged piece that forms a frame passing its CRC left out (the
    protocol cannot tell those from a real frame). Counted in ``sent.collisions``: ``same``
    when the frame holds the original's header and payload (a frame cut just before its CRC's
    last byte, followed by the next frame's 0xA5 — CRC-16 passes that 1 time in 256),
    ``false`` otherwise (1 in 65 536)."""
    while True:
        offsets = np.cumsum([0] + [len(p) for p in parts])
        data = b"".join(parts)
        hits = _crc_collisions(data, {int(offsets[j]) for j in intact})
        if not hits:
            return data
        for i in hits:
            j = int(np.searchsorted(offsets, i, side="right")) - 1
            while j in intact or not parts[j]:  # the damaged piece the false frame starts in
                j -= 1
            orig = originals.get(j, b"")
            same = i == offsets[j] and data[i:i + len(orig) - 2] == orig[:-2]
            sent.collisions["same" if same else "false"] += 1
            parts[j] = b""


def _check_framed(records, decoder: RigStreamDecoder, sent: _Sent, n_bytes: int) -> None:
    c = decoder.counters_dict()
    assert c["bytes_in"] == n_bytes
    # exactly the intact frames, in order: nothing corrupt accepted, nothing good lost
    assert c["frames"] == len(sent.order) == len(records)
    for rec, (ftype, i) in zip(records, sent.order, strict=True):
        values = sent.frames[ftype][i][4]
        assert isinstance(rec, ImuRecord) == (ftype == TYPE_IMU)
        assert (rec.words if ftype == TYPE_IMU else rec.counts) == values
    lost = 0
    by_type = {TYPE_IMU: [r for r in records if isinstance(r, ImuRecord)],
               TYPE_ENCODER: [r for r in records if not isinstance(r, ImuRecord)]}
    joint: dict[tuple[int, int], tuple[int, int]] = {}
    for ftype, recs in by_type.items():
        truth = sent.frames[ftype]
        seqs = np.array([r.seq for r in recs], dtype=np.int64)
        times = np.array([r.t_device_ns for r in recs], dtype=np.int64)
        assert np.all(np.diff(seqs) > 0) and np.all(np.diff(times) > 0)
        for k in range(1, len(truth)):
            (b1, u1, _, t1, _), (b2, u2, _, t2, _) = truth[k - 1], truth[k]
            if b1 == b2:  # within a boot: the 64-bit values move exactly as the board's
                assert seqs[k] - seqs[k - 1] == u2 - u1
                assert times[k] - times[k - 1] == ((t2 - t1) % (1 << 32)) * 1000
                lost += u2 - u1 - 1
        for (boot, u, *_), s, t in zip(truth, seqs, times, strict=True):
            if joint.setdefault((boot, u), (s, t)) != (s, t):
                raise AssertionError(f"IMU and encoder frames of sample {boot}/{u} differ")
    assert c["lost_frames"] == lost
    assert c["seq_resets"] == len({b for b, *_ in sent.frames[TYPE_IMU]}) - 1 == sent.boots - 1


@pytest.mark.slow
def test_framed_decoder_fuzz():
    rng = np.random.default_rng(SEED)
    data, sent = framed_stream(rng, N_INPUTS)
    decoder = RigStreamDecoder()
    records = _feed_in_pieces(rng, data, decoder.feed)
    records += decoder.flush()
    _check_framed(records, decoder, sent, len(data))
    # CRC-16 passes a random span 1 time in 65 536: so few damaged pieces formed a frame
    assert sent.collisions["false"] <= 5 + 3 * N_INPUTS / 65536
    print(f"framed fuzz: {sent.inputs} inputs, {len(data)} bytes, {len(records)} frames, "
          f"{sent.boots - 1} resets; left out as CRC-16 collisions: {sent.collisions}")


def test_a_board_reset_past_half_the_seq_range_is_a_reset_not_loss():
    """The rig ran 350 s at 100 Hz (SEQ 34999, past half of 16 bits), then rebooted: SEQ and
    clock start again at 0 — one reset, no lost frames, both streams numbered alike."""
    from triax.services.ingest.adis16405 import encode_burst
    w = encode_burst([0.1, 0, 0], [0, 0, -9.81], [0.2, 0, 0.4])

    def sample(k: int, t_us: int) -> bytes:
        return encode_imu_frame(k, t_us, w) + encode_encoder_frame(k, t_us, [1, 2, 3])
    d = RigStreamDecoder()
    recs = d.feed(b"".join(sample(k, k * 10_000) for k in range(34990, 35000))
                  + b"".join(sample(k, 2_000 + k * 10_000) for k in range(10)))
    c = d.counters_dict()
    assert (c["lost_frames"], c["seq_gaps"], c["seq_resets"]) == (0, 0, 1)
    imu = [r for r in recs if isinstance(r, ImuRecord)]
    enc = [r for r in recs if not isinstance(r, ImuRecord)]
    assert [r.seq for r in imu] == list(range(34990, 35010))
    assert [(r.seq, r.t_device_ns) for r in imu] == [(r.seq, r.t_device_ns) for r in enc]
    dt = np.diff([r.t_device_ns for r in imu])
    assert np.all(dt > 0) and dt[9] == 10_000_000 + 2_000_000  # a period, then the boot time


# ---- thesis text log ----------------------------------------------------------------------
_VALID_WORDS = ("0", "-1", "7", "1800", "-1000", "32000", "65535", "+12", "0007",
                str(WORD_LIMIT - 1), str(-WORD_LIMIT))
_BAD_WORDS = ("abc", "1.5", "0x10", "--3", "1e5", "12a", "-", str(WORD_LIMIT),
              str(-WORD_LIMIT - 1), "9" * 25, "-" + "9" * 300)
_SEPARATORS = (" ", "  ", "\t", ",", ", ")
_INT = re.compile(r"^[+-]?[0-9]+$")


def _expected_words(line: bytes) -> list[int] | None:
    """The values of a data line, by the format's rule, or None for a line to reject."""
    words = line.decode("ascii", errors="replace").replace(",", " ").split()
    if len(words) < 12 or not all(_INT.match(w) for w in words[:18]):
        return None
    v = [int(w) for w in words[:18]]
    return v if all(-WORD_LIMIT <= x < WORD_LIMIT for x in v) else None


def thesis_stream(rng, n_inputs: int) -> tuple[bytes, list[list[int] | None]]:
    """Lines (each one input) and, per line, its values or None (rejected; blank lines are
    left out, the decoder does not count them)."""
    lines: list[bytes] = []
    truth: list[list[int] | None] = []
    for _ in range(n_inputs):
        r = rng.random()
        if r < 0.05:  # garbage without digits (or blank)
            n = int(rng.integers(0, 80))
            raw = bytes(b for b in rng.integers(0, 256, n, dtype=np.uint8).tobytes()
                        if b not in b"0123456789\n")
            line = raw
        elif r < 0.07:  # an overlong line, digits and all
            line = (b"1 " * int(rng.integers(MAX_LINE // 2 + 1, MAX_LINE))).strip()
        else:
            n = int(rng.integers(8, 22))
            words = [_VALID_WORDS[k] for k in rng.integers(0, len(_VALID_WORDS), n)]
            if rng.random() < 0.3:
                words[int(rng.integers(0, n))] = _BAD_WORDS[int(rng.integers(0,
                                                                            len(_BAD_WORDS)))]
            seps = [_SEPARATORS[k] for k in rng.integers(0, len(_SEPARATORS), n)]
            line = "".join(w + sep for w, sep in zip(words, seps, strict=True)).encode()
        end = b"\r\n" if rng.random() < 0.1 else b"\n"
        lines.append(line + end)
        if len(line) + len(end) - 1 > MAX_LINE:
            truth.append(None)
        elif line.strip():
            truth.append(_expected_words(line + end))
    return b"".join(lines), truth


def _check_thesis(records, decoder: ThesisLogDecoder, truth, n_bytes: int) -> None:
    c = decoder.counters_dict()
    good = [v for v in truth if v is not None]
    assert c["bytes_in"] == n_bytes
    assert c["rejected_lines"] == len(truth) - len(good)
    assert c["imu_samples"] == len(good)
    assert c["encoder_samples"] == sum(len(v) >= 15 for v in good)
    imu = [r for r in records if isinstance(r, ImuRecord)]
    assert [r.seq for r in imu] == list(range(len(good)))
    gyr = np.array([r.reading.gyr_rad_s for r in imu]).reshape(-1, 3)
    np.testing.assert_allclose(gyr, np.array([v[3:6] for v in good]).reshape(-1, 3) * 1e-3)


@pytest.mark.slow
def test_thesis_decoder_fuzz():
    rng = np.random.default_rng(SEED + 1)
    data, truth = thesis_stream(rng, N_INPUTS)
    decoder = ThesisLogDecoder()
    records = _feed_in_pieces(rng, data, decoder.feed, max_piece=700)
    decoder.flush()
    _check_thesis(records, decoder, truth, len(data))


def test_big_integers_are_rejected_lines_not_errors():
    good = b"0 0 0 10 20 30 0 0 -1000 250 10 400 32000 32000 32250\n"
    hostile = [b"0 0 0 10 20 30 0 0 -1000 250 10 400 99999999999999999999 1 1\n",
               b"1 2 3 4 5 6 7 8 9 10 11 " + b"9" * 400 + b"\n",
               b"0 0 0 10 20 30 0 0 -1000 250 10 400 32000 32000 32250 "
               + str(1 << 31).encode() + b" 0 0\n"]
    d = ThesisLogDecoder()
    recs = d.feed(good + b"".join(hostile) + good)
    assert d.imu_samples == 2 and d.rejected_lines == 3
    assert [r.seq for r in recs if isinstance(r, ImuRecord)] == [0, 1]


def test_the_tail_of_an_overlong_line_is_not_a_line():
    d = ThesisLogDecoder()
    line = b"1 " * 300 + b"\n"  # 601 bytes, 300 valid words
    recs = _feed_in_pieces(np.random.default_rng(3), line, d.feed, max_piece=100)
    assert recs == [] and d.rejected_lines == 1
