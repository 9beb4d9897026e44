"""The wire codec (schemas/codec.py): generated from the pydantic models, checked once,
decoded by an independent ROS 2 decoder, hostile bytes counted never crashing."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from triax.schemas import (
    DATA_SCHEMAS,
    AttitudeEstimate,
    EncoderSample,
    ImuSample,
    ReferenceAttitude,
    codec,
)
from triax.schemas.codec import WireError

RNG = np.random.default_rng(17)


def valid_columns(sample, n: int = 5) -> codec.Columns:
    """A batch of ``sample`` whose every value is inside its declared bounds."""
    lay = codec.layout(sample)
    values = {}
    for c in lay.columns:
        shape = (n, c.width) if c.width > 1 else (n,)
        if c.dtype == "f8":
            lo = -1.0 if c.lo is None else float(c.lo)
            hi = 1.0 if c.hi is None else float(c.hi)
            v = RNG.uniform(max(lo, -1e3), min(hi, 1e3), shape)
        elif c.dtype == "b1":
            v = RNG.integers(0, 2, shape).astype(bool)
        else:
            v = RNG.integers(max(c.lo, -1000), min(c.hi, 1000) + 1, shape)
        values[c.name] = v
    values["seq"] = np.arange(100, 100 + n)
    if sample is ImuSample:
        values["missing"] = np.zeros(n, dtype=np.uint8)
    shared = {s: "abc" for s in lay.shared}
    return codec.columns(sample, "rig1", "run7", "sess42", **shared, **values)


@pytest.mark.parametrize("sample", DATA_SCHEMAS, ids=lambda s: s.__name__)
def test_round_trip_gives_the_columns_and_the_models_messages(sample):
    cols = valid_columns(sample)
    data = codec.encode(cols)
    back = codec.decode(data, sample)
    assert (back.rig, back.run_id, back.session_id) == ("rig1", "run7", "sess42")
    for c in codec.layout(sample).columns:
        np.testing.assert_array_equal(np.asarray(getattr(back, c.name)),
                                      np.asarray(getattr(cols, c.name)).astype(
                                          np.asarray(getattr(back, c.name)).dtype))
    # each sample is a valid message of the model, and as a batch of one encodes the same
    for i, msg in enumerate(back.messages()):
        assert isinstance(msg, sample) and msg.seq == 100 + i
        one = codec.decode(codec.encode(codec.from_messages([msg])), sample)
        assert one.message(0) == msg
    h = codec.head(data)
    assert (h.seq_first, h.seq_last, h.count) == (100, 104, 5)


def _just_outside(c: codec.Column):
    """A value just beyond a declared bound, or None when the dtype holds nothing beyond."""
    if c.dtype == "f8":
        if c.hi is not None:
            return float(c.hi) * (1 + 1e-9) + 1e-9
        return None
    if c.dtype == "b1":
        return 2
    top = np.iinfo(np.dtype(c.dtype)).max
    return c.hi + 1 if c.hi < top else None


@pytest.mark.parametrize("sample", DATA_SCHEMAS, ids=lambda s: s.__name__)
def test_bounds_are_the_models_declarations(sample):
    """Each field's bound refuses on the wire exactly what the pydantic model refuses: the
    layout is generated from the one declaration (a bound changed in the model changes the
    codec)."""
    lay = codec.layout(sample)
    checked = 0
    for c in lay.columns:
        bad = _just_outside(c)
        if bad is None:
            continue
        cols = valid_columns(sample)
        v = np.array(getattr(cols, c.name), dtype=np.float64 if c.dtype == "f8" else object)
        if c.width > 1:
            v[2, 1] = bad
        else:
            v[2] = bad
        raw = cols.replace(**{c.name: v.astype(np.float64 if c.dtype == "f8" else
                                               np.uint64 if c.dtype != "i8" else np.int64)})
        with pytest.raises(WireError, match=c.name):
            codec.decode(codec.encode(raw), sample)
        fields = cols.message_fields(2)
        fields[c.name] = (tuple(bad if j == 1 else x for j, x in enumerate(fields[c.name]))
                          if c.width > 1 else bad)
        with pytest.raises(ValidationError):
            sample.model_validate(fields)
        checked += 1
    assert checked >= 3


def test_nan_rules_follow_the_model():
    cols = valid_columns(ImuSample, 3)
    # nullable: NaN is None
    nan_temp = cols.replace(temp_c=np.array([np.nan, 20.0, np.nan]))
    back = codec.decode(codec.encode(nan_temp), ImuSample)
    assert [m.temp_c for m in back.messages()] == [None, 20.0, None]
    # … but an infinity is not
    with pytest.raises(WireError, match="temp_c"):
        codec.decode(codec.encode(cols.replace(temp_c=np.array([np.inf, 1.0, 1.0]))))
    # a NaN in a vector is refused unless its not-measured bit is set
    gyr = np.array(cols.gyr_rad_s, dtype=float)
    gyr[1, 0] = np.nan
    with pytest.raises(WireError, match="gyr_rad_s"):
        codec.decode(codec.encode(cols.replace(gyr_rad_s=gyr)))
    flagged = cols.replace(gyr_rad_s=gyr, missing=np.array([0, 1, 0], dtype=np.uint8))
    back = codec.decode(codec.encode(flagged))
    assert np.isnan(back.gyr_rad_s[1]).all() and np.isfinite(back.gyr_rad_s[0]).all()
    msg = back.message(1)
    assert msg.missing == 1 and all(math.isnan(x) for x in msg.gyr_rad_s)
    # a bit set over finite values: the vector is not measured, whatever was sent
    back = codec.decode(codec.encode(cols.replace(missing=np.array([4, 0, 0], np.uint8))))
    assert np.isnan(back.mag_gauss[0]).all()
    # a float that is never NaN
    q = np.array(valid_columns(AttitudeEstimate, 2).quat_wxyz, dtype=float)
    q[0, 0] = np.nan
    with pytest.raises(WireError, match="quat_wxyz"):
        codec.decode(codec.encode(valid_columns(AttitudeEstimate, 2).replace(quat_wxyz=q)))


def test_header_lies_are_refused():
    cols = valid_columns(EncoderSample, 4)
    data = codec.encode(cols)
    h = codec.head(data)
    for wrong in (3, 5, 129, 0xFFFFFFFF):  # the rows' count disagrees with the header's
        with pytest.raises(WireError):
            codec.decode(_set_row_count(data, h, wrong), EncoderSample)
    # the schema of another key
    with pytest.raises(WireError, match="expected"):
        codec.decode(data, ImuSample)
    # seq range disagrees
    shifted = cols.replace(seq=np.array([1, 2, 3, 4]))
    good = codec.encode(shifted)
    lie = good.replace((1).to_bytes(8, "little") + (4).to_bytes(8, "little"),
                       (0).to_bytes(8, "little") + (4).to_bytes(8, "little"), 1)
    with pytest.raises(WireError, match="seq_first"):
        codec.decode(lie, EncoderSample)
    # a name that is not one
    with pytest.raises(WireError):
        codec.decode(codec.encode(cols.replace(rig="a/b")), EncoderSample)


def _set_row_count(data: bytes, h: codec.Head, n: int) -> bytes:
    """The payload with the sequence length before the rows set to ``n``."""
    at = h.rows_at - 4
    while at > 0 and int.from_bytes(data[at:at + 4], "little") != h.count:
        at -= 1
    return data[:at] + n.to_bytes(4, "little") + data[at + 4:]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=600))
def test_random_bytes_only_ever_raise_wire_error(data):
    for sample in DATA_SCHEMAS:
        with pytest.raises(ValueError):
            codec.decode(b"\x00\x01\x00\x00" + data, sample)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(DATA_SCHEMAS), st.integers(1, 20), st.data())
def test_truncated_flipped_and_oversized_payloads_are_refused_or_valid(sample, n, data):
    payload = codec.encode(valid_columns(sample, n))
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(ValueError):
        codec.decode(payload[:cut], sample)
    with pytest.raises(ValueError):
        codec.decode(payload + b"\0" * data.draw(st.integers(1, 64)), sample)
    pos = data.draw(st.integers(0, len(payload) - 1))
    flipped = bytearray(payload)
    flipped[pos] ^= 1 << data.draw(st.integers(0, 7))
    try:
        cols = codec.decode(bytes(flipped), sample)
    except ValueError:
        return
    for m in cols.messages():  # what passes is a valid message of the model
        assert isinstance(m, sample)


def test_the_msg_definitions_are_generated_and_decode_with_an_independent_decoder():
    """mcap-ros2-support's own CDR decoder (not ours) reads our bytes with the .msg text."""
    from mcap_ros2._dynamic import generate_dynamic

    for sample in DATA_SCHEMAS:
        lay = codec.layout(sample)
        assert lay.msg.startswith(f"# {lay.ros_name.rsplit('/', 1)[-1]}")
        cols = valid_columns(sample, 3)
        decoded = generate_dynamic(lay.ros_name, lay.msg)[lay.ros_name](codec.encode(cols))
        assert decoded.schema == lay.schema and decoded.rig == "rig1"
        assert decoded.count == 3 and len(decoded.samples) == 3
        for c in lay.columns:
            ours = np.asarray(getattr(cols, c.name))
            theirs = np.array([getattr(r, c.name) for r in decoded.samples])
            np.testing.assert_array_equal(theirs.astype(float), ours.astype(float))


def test_decoding_costs_no_python_per_sample():
    """A decoded batch is views of the payload: no copy of the rows per sample."""
    cols = valid_columns(ReferenceAttitude, 128)
    data = codec.encode(cols)
    back = codec.decode(data)
    q = back.quat_wxyz
    assert q.base is not None and not q.flags.writeable and q.shape == (128, 4)
