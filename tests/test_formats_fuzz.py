"""Fuzzing the new decoders (csv, mavlink, vectornav) with hypothesis: whatever bytes come, in
whatever pieces, no decoder raises; what it gives is bounded (finite readings within the
bounds, strictly increasing seq, device time never going back) and every line or message it
takes or skips is counted. Intact input mixed into the garbage is still decoded."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from triax.services.ingest.formats.base import MAX_ACC_M_S2, MAX_GYR_RAD_S, MAX_MAG_GAUSS
from triax.services.ingest.formats.csv_lines import CsvDecoder, CsvOptions
from triax.services.ingest.formats.mavlink import MavlinkDecoder
from triax.services.ingest.formats.vectornav import VectorNavDecoder
from triax.services.ingest.records import BoardAttitudeRecord

mavlink = pytest.importorskip("pymavlink.dialects.v20.ardupilotmega")
FUZZ = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _check(records) -> None:
    last_seq, last_t = -1, -1
    for r in records:
        if isinstance(r, BoardAttitudeRecord):
            assert np.isfinite(r.quat_wxyz).all()
            assert abs(np.linalg.norm(r.quat_wxyz) - 1) < 1e-9
            continue
        assert r.seq > last_seq and r.t_device_ns >= last_t
        last_seq, last_t = r.seq, r.t_device_ns
        g, a, m = r.reading.gyr_rad_s, r.reading.acc_m_s2, r.reading.mag_gauss
        assert np.isfinite(g).all() and np.isfinite(a).all()
        assert np.abs(g).max() <= MAX_GYR_RAD_S and np.abs(a).max() <= MAX_ACC_M_S2
        assert np.isnan(m).all() or (np.isfinite(m).all() and np.abs(m).max() <= MAX_MAG_GAUSS)


def _in_pieces(decoder, data: bytes, cuts: list[int]) -> list:
    out, pos = [], 0
    for c in sorted(set(cuts)):
        out += decoder.feed(data[pos:c])
        pos = c
    out += decoder.feed(data[pos:])
    decoder.reset_stream()
    decoder.counters_dict()
    return out


cuts = st.lists(st.integers(0, 4000), max_size=20)
number = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                   st.integers(-2**70, 2**70).map(str), st.sampled_from(["", "-", "1e999",
                                                                         "0x10", "1,2"]))
csv_line = st.lists(number, min_size=0, max_size=12).map(lambda f: ",".join(f) + "\n")
junk = st.binary(max_size=300)


@FUZZ
@given(lines=st.lists(st.one_of(csv_line, junk.map(lambda b: b.decode("latin-1"))),
                      max_size=40), cuts=cuts, header=st.booleans())
def test_csv_never_raises(lines, cuts, header):
    d = CsvDecoder(CsvOptions(columns=None if header else
                              ("t_ms", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz")))
    text = ("t_ms,ax,ay,az,gx,gy,gz\n" if header else "") + "".join(lines)
    out = _in_pieces(d, text.encode("latin-1"), cuts)
    _check(out)
    c = d.counters_dict()
    assert c["imu_samples"] == len(out) <= c["lines"]


@FUZZ
@given(good=st.lists(st.tuples(st.integers(0, 2**32 - 1), st.floats(-50, 50)), max_size=20),
       junk_between=st.lists(junk, max_size=20), cuts=cuts)
def test_csv_takes_every_intact_line_among_junk(good, junk_between, cuts):
    d = CsvDecoder(CsvOptions(columns=("t_ms", "ax", "ay", "az", "gx", "gy", "gz")))
    data = b""
    for i, (t, v) in enumerate(good):
        j = junk_between[i] if i < len(junk_between) else b""
        data += j.replace(b"\n", b"") + b"\n" + f"{t},{v},0,1,0,0,{v}\n".encode()
    out = _in_pieces(d, data, cuts)
    _check(out)
    assert len(out) == len(good)


def _mav_frames(draw_ints) -> bytes:
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    out = b""
    for i, kind in enumerate(draw_ints):
        k = kind % 6
        if k == 0:
            out += tx.highres_imu_encode(i * 1000, 0, 0, -9.8, 0, 0, 0, 0.2, 0, 0.4, 0, 0, 0, 0,
                                         0, 0).pack(tx)
        elif k == 1:
            out += tx.attitude_quaternion_encode(i, 1, 0, 0, 0, 0, 0, 0).pack(tx)
        elif k == 2:
            out += tx.scaled_imu_encode(i, 0, 0, -1000, 0, 0, 0, 0, 0, 0, 0).pack(tx)
        elif k == 3:
            out += tx.attitude_encode(i, 0.1, 0.2, 0.3, 0, 0, 0).pack(tx)
        elif k == 4:
            out += tx.heartbeat_encode(2, 12, 0, 0, 4).pack(tx)
        else:
            out += tx.raw_imu_encode(i * 1000, 1, 2, 3, 4, 5, 6, 7, 8, 9, 0, 0).pack(tx)
    return out


@FUZZ
@given(kinds=st.lists(st.integers(0, 5), max_size=30), flips=st.lists(
    st.tuples(st.integers(0, 3000), st.integers(1, 255)), max_size=10), noise=junk, cuts=cuts)
def test_mavlink_never_raises(kinds, flips, noise, cuts):
    data = bytearray(_mav_frames(kinds) + noise)
    for pos, x in flips:
        if pos < len(data):
            data[pos] ^= x
    d = MavlinkDecoder()
    out = _in_pieces(d, bytes(data), cuts)
    _check(out)
    d.outgoing(0.0)


@FUZZ
@given(data=st.binary(max_size=3000), cuts=cuts)
def test_mavlink_on_pure_garbage(data, cuts):
    d = MavlinkDecoder()
    _check(_in_pieces(d, b"\xfd" + data + b"\xfe" + data, cuts))


vn_field = st.one_of(number, st.sampled_from(["T123", "S00FF", "+006.380", "-09.758"]))
vn_line = st.tuples(st.sampled_from(["VNYMR", "VNQMR", "VNMAR", "VNIMU", "VNRRG,27", "VNRRG,15",
                                     "VNERR", "VNYPR", "VNXYZ", "VN"]),
                    st.lists(vn_field, max_size=15),
                    st.sampled_from(["ck", "crc", "XX", "", "*ZZ", "*1"]))


def _vn(line) -> bytes:
    from triax.services.ingest.formats.vectornav import checksum8, crc16

    head, fields, ck = line
    body = ",".join([head, *fields]).encode("latin-1")
    tail = {"ck": f"*{checksum8(body):02X}", "crc": f"*{crc16(body):04X}", "XX": "*XX",
            "": ""}.get(ck, ck)
    return b"$" + body + tail.encode() + b"\r\n"


@FUZZ
@given(lines=st.lists(st.one_of(vn_line.map(_vn), junk), max_size=40), cuts=cuts)
def test_vectornav_never_raises(lines, cuts):
    d = VectorNavDecoder()
    out = _in_pieces(d, b"".join(lines), cuts)
    _check(out)
    c = d.counters_dict()
    imu = [r for r in out if not isinstance(r, BoardAttitudeRecord)]
    assert c["imu_samples"] == len(imu) and c["board_samples"] == len(out) - len(imu)
