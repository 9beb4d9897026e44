"""Wire protocol: framing, resynchronisation and counters under bad input (hypothesis)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from triax.services.ingest.adis16405 import decode_burst, encode_burst
from triax.services.ingest.protocol import (
    SYNC,
    TYPE_ENCODER,
    TYPE_IMU,
    FrameDecoder,
    RigStreamDecoder,
    crc16,
    encode_encoder_frame,
    encode_imu_frame,
)
from triax.services.ingest.thesis_log import ThesisLogDecoder, format_line, parse_line

SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])

words_st = st.lists(st.integers(0, 0xFFFF), min_size=12, max_size=12)
counts_st = st.lists(st.integers(0, 0xFFFF), min_size=3, max_size=3)


@st.composite
def frames_st(draw, n_min=1, n_max=20):
    n = draw(st.integers(n_min, n_max))
    out = []
    for i in range(n):
        t_us = draw(st.integers(0, 2**32 - 1))
        if draw(st.booleans()):
            out.append((TYPE_IMU, i, encode_imu_frame(i, t_us, draw(words_st))))
        else:
            out.append((TYPE_ENCODER, i, encode_encoder_frame(i, t_us, draw(counts_st))))
    return out


def decode_all(data: bytes, chunks: list[int] | None = None):
    d = FrameDecoder()
    got = []
    if chunks:
        pos = 0
        for c in chunks:
            got += d.feed(data[pos:pos + c])
            pos += c
        got += d.feed(data[pos:])
    else:
        got = d.feed(data)
    return d, got


def test_crc_check_value_and_frame_size():
    assert crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE
    assert len(encode_imu_frame(0, 0, [0] * 12)) == 36
    assert len(encode_encoder_frame(0, 0, [0] * 3)) == 18
    f = encode_imu_frame(0x1234, 0xDEADBEEF, list(range(12)))
    assert f[:2] == SYNC and f[2] == 31 and f[3] == TYPE_IMU and f[4:6] == b"\x12\x34"
    assert f[6:10] == b"\xde\xad\xbe\xef" and f[10:12] == b"\x00\x00"
    assert int.from_bytes(f[-2:], "big") == crc16(f[2:-2])


@SETTINGS
@given(data=st.binary(max_size=4000), chunks=st.lists(st.integers(1, 300), max_size=20))
def test_random_bytes_never_raise(data, chunks):
    d = RigStreamDecoder()
    pos = 0
    for c in chunks:
        d.feed(data[pos:pos + c])
        pos += c
    d.feed(data[pos:])
    d.flush()
    c = d.counters_dict()
    assert c["bytes_in"] == len(data)
    assert all(v >= 0 for v in c.values())


@SETTINGS
@given(frames=frames_st(), noise=st.lists(st.binary(max_size=80), min_size=21, max_size=21),
       chunks=st.lists(st.integers(1, 100), max_size=30))
def test_frames_in_noise_all_recovered_in_order(frames, noise, chunks):
    data = b"".join(noise[i] + f for i, (_, _, f) in enumerate(frames)) + noise[-1]
    _, got = decode_all(data, chunks)
    assert [(g.type, g.seq) for g in got] == [(t, s) for t, s, _ in frames]
    assert [SYNC + bytes([len(g.payload) + 3, g.type]) + g.seq.to_bytes(2, "big") + g.payload
            for g in got] == [f[:-2] for _, _, f in frames]


def test_a_frame_cut_before_the_end_of_the_stream_costs_only_itself():
    # found by the property below: a header whose length reaches past the end of the stream
    # must not swallow the whole frames that follow it
    a = encode_imu_frame(0, 0, [0] * 12)
    cut = encode_imu_frame(1, 0, [0] * 12)[:4]
    b = encode_encoder_frame(2, 0, [0, 0, 0])
    d = FrameDecoder()
    got = d.feed(a + cut + b)
    assert [g.seq for g in got] == [0]  # frame 2 is still inside the cut frame's span
    got += d.flush()
    assert [g.seq for g in got] == [0, 2]
    assert d.counters.truncated == 1


@SETTINGS
@given(frames=frames_st(n_min=3), data=st.data())
def test_a_corrupt_or_truncated_frame_costs_that_frame_alone(frames, data):
    k = data.draw(st.integers(0, len(frames) - 1))
    bad = bytearray(frames[k][2])
    how = data.draw(st.sampled_from(["flip", "truncate"]))
    if how == "flip":
        i = data.draw(st.integers(0, len(bad) - 1))
        bad[i] ^= data.draw(st.integers(1, 255))
    else:
        bad = bad[:data.draw(st.integers(1, len(bad) - 1))]
    stream = b"".join(bytes(bad) if i == k else f for i, (_, _, f) in enumerate(frames))
    # a tail cut off that the next frame begins with (its sync byte 0xA5 as the last CRC byte)
    # leaves the stream holding the whole frame and the next one without its sync: that
    # stream is another case (the next frame is the one lost), not this one
    at = sum(len(f) for _, _, f in frames[:k])
    assume(stream[at:at + len(frames[k][2])] != frames[k][2])
    d, got = decode_all(stream)
    got += d.flush()  # the end of the stream: what follows a cut frame is still recovered
    expect = [(t, s) for i, (t, s, _) in enumerate(frames) if i != k]
    assert [(g.type, g.seq) for g in got] == expect
    c = d.counters
    assert c.crc_errors + c.truncated + c.bad_header + (c.skipped_bytes > 0) >= 1


def test_counters_for_crc_truncation_and_gaps():
    w = encode_burst([0, 0, 0], [0, 0, -9.81], [0.2, 0, 0.4])
    f = [encode_imu_frame(i, i * 10_000, w) for i in range(6)]
    corrupt = bytearray(f[1])
    corrupt[12] ^= 0x40
    stream = f[0] + bytes(corrupt) + f[2][:20] + f[3] + f[5]  # 1 CRC, 1 truncated, gap 4
    d = RigStreamDecoder()
    recs = d.feed(b"\x00junk" + stream)
    c = d.counters_dict()
    assert [r.seq for r in recs] == [0, 3, 5]
    assert c["crc_errors"] == 1 and c["truncated"] == 1
    assert c["seq_gaps"] == 2 and c["lost_frames"] == 3  # 1, 2 and 4 missing
    assert c["imu_seq_gaps"] == 2 and c["encoder_seq_gaps"] == 0
    assert c["skipped_bytes"] >= 5
    assert recs[2].t_device_ns == 50_000_000


def test_ea_and_stale_samples_are_counted_not_dropped():
    base = dict(gyr_rad_s=[0, 0, 0], acc_m_s2=[0, 0, -9.81], mag_gauss=[0.2, 0, 0.4])
    frames = [encode_imu_frame(0, 0, encode_burst(**base)),
              encode_imu_frame(1, 1, encode_burst(**base, ea=1 << 2)),
              encode_imu_frame(2, 2, encode_burst(**base, nd=False)),
              encode_imu_frame(3, 3, encode_burst(**base, nd=0xFF0, ea=True))]
    d = RigStreamDecoder()
    recs = d.feed(b"".join(frames))
    c = d.counters_dict()
    assert len(recs) == 4 and c["ea_samples"] == 2 and c["stale_samples"] == 2
    assert [r.reading.alarm for r in recs] == [False, True, False, True]


def test_sequence_and_time_wrap_are_unwrapped():
    w = encode_burst([0, 0, 0], [0, 0, 0], [0, 0, 0])
    seqs = [65534, 65535, 0, 1]
    times = [2**32 - 2000, 2**32 - 1000, 0, 1000 - 2000 + 2000]
    d = RigStreamDecoder()
    recs = d.feed(b"".join(encode_imu_frame(s, t, w) for s, t in zip(seqs, times, strict=True)))
    assert [r.seq for r in recs] == [65534, 65535, 65536, 65537]
    t = [r.t_device_ns for r in recs]
    assert np.all(np.diff(t) == 1_000_000) and d.counters.seq_gaps == 0


def test_sequence_reset_is_counted_and_stays_monotonic():
    w = encode_burst([0, 0, 0], [0, 0, 0], [0, 0, 0])
    d = RigStreamDecoder()
    recs = d.feed(b"".join(encode_imu_frame(s, s, w) for s in [10, 11, 0, 1]))
    assert [r.seq for r in recs] == [10, 11, 12, 13]
    assert d.counters.seq_resets == 1


def test_a_rig_that_restarts_is_a_reset_with_the_samples_missing_around_it():
    """Issue 20: a rig that restarted its seq (1 s without frames, 100 Hz) went on as if
    nothing was lost; now the frames the host clock says are missing are a gap in the seq."""
    w = encode_burst([0, 0, 0], [0, 0, 0], [0, 0, 0])
    d = RigStreamDecoder()
    before = [encode_imu_frame(s, 10_000 * s, w) for s in range(100, 150)]
    after = [encode_imu_frame(s, 10_000 * s, w) for s in range(0, 20)]  # rebooted: 0 again
    frames = d.scan(b"".join(before + after))
    host = [10_000_000 * k for k in range(50)] + [490_000_000 + 1_000_000_000 + 10_000_000 * k
                                                  for k in range(20)]
    seqs = [r.seq for r in d.records(frames, host)]
    assert seqs[:50] == list(range(100, 150)) and d.counters.seq_resets == 1
    assert d.counters.reset_lost_frames == 99 == seqs[50] - seqs[49] - 1  # 1 s at 100 Hz
    assert seqs[50:] == list(range(seqs[50], seqs[50] + 20))
    assert d.counters.lost_frames == 99


def test_encoder_frames_decode_and_unwrap():
    d = RigStreamDecoder()
    counts = [[65000, 32000, 100], [65535, 32001, 0], [500, 31999, 65500]]
    recs = d.feed(b"".join(encode_encoder_frame(i, i, c) for i, c in enumerate(counts)))
    assert [r.counts for r in recs] == [tuple(c) for c in counts]
    assert recs[-1].counts_unwrapped == (65536 + 500, 31999, -36)


# ---- thesis text log ----------------------------------------------------------------------
def test_thesis_line_units():
    line = "12 -34 1800  10 -20 30  0 0 -1000  250 10 400  32000 32100 31900  11 -33 1799"
    p = parse_line(line)
    assert p.est_deg == pytest.approx([1.2, -3.4, 180.0])
    assert p.gyr_rad_s == pytest.approx([0.010, -0.020, 0.030])
    assert p.acc_m_s2 == pytest.approx([0, 0, -9.80665])
    assert p.mag_gauss == pytest.approx([0.25, 0.01, 0.4])
    assert p.enc_counts == (32000, 32100, 31900)
    assert p.ref_deg == pytest.approx([1.1, -3.3, 179.9])
    assert parse_line(" ".join(line.split()[:12])).enc_counts is None
    assert parse_line("1 2 3 4 5 6 7 8 9 10 11") is None  # < 12 words: rejected
    assert parse_line("a b c d e f g h i j k l") is None
    assert parse_line(format_line(p.est_deg, p.gyr_rad_s, p.acc_m_s2, p.mag_gauss,
                                  p.enc_counts, p.ref_deg)).mag_gauss == pytest.approx(
        p.mag_gauss)


@SETTINGS
@given(data=st.binary(max_size=2000))
def test_thesis_decoder_never_raises(data):
    d = ThesisLogDecoder()
    d.feed(data)
    d.flush()
    assert d.counters_dict()["bytes_in"] == len(data)


def test_thesis_decoder_stream():
    good = "0 0 0 1 2 3 0 0 -1000 200 0 400 32000 32000 32000\n"
    data = (good * 2 + "garbage line\n" + good).encode()
    d = ThesisLogDecoder(rate_hz=50)
    recs = d.feed(data[:17]) + d.feed(data[17:])
    imu = [r for r in recs if not hasattr(r, "counts")]
    assert [r.seq for r in imu] == [0, 1, 2]
    assert imu[2].t_device_ns == 40_000_000
    assert d.rejected_lines == 1 and d.encoder_samples == 3
    assert decode_burst(encode_burst([0, 0, 0], [0, 0, 0], [0, 0, 0])).temp_c == 25.0
