"""ADIS16405 burst codec and turntable encoders."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from triax.services.ingest.adis16405 import (
    ACCEL_SCALE_THESIS_MG,
    EA_BIT,
    ND_BIT,
    AdisScales,
    decode_burst,
    encode_burst,
    quantisation_lsb,
)
from triax.services.ingest.encoders import (
    EncoderUnwrapper,
    counts_to_deg,
    rad_to_counts,
    table_quat,
    wrap_counts,
)

from triax.conventions import GRAVITY_M_S2, euler_to_quat, quat_rotate


def test_thesis_table_reference_points():
    # 5 V = 0x0814 on SUPPLY_OUT, 1 V = 0x04D9 on AUX_ADC, TEMP 0x000 = 25 °C (thesis §4)
    words = [ND | v for ND, v in zip([ND_BIT] * 12, [0x0814] + [0] * 10 + [0x04D9],
                                     strict=True)]
    r = decode_burst(words)
    assert r.supply_v == pytest.approx(5.0, abs=2.418e-3)
    assert r.aux_adc_v == pytest.approx(1.0, abs=0.806e-3)
    assert r.temp_c == 25.0
    assert not r.stale and not r.alarm


def test_twos_complement_and_scales():
    s = AdisScales()
    words = [0x0000, 0x1FFF, 0x2000, 0x3FFF, 0x0001, 0x3FFE, 0, 0x0002, 0, 0, 0xFFF, 0]
    r = decode_burst(words)
    assert r.gyr_rad_s == pytest.approx(np.deg2rad([8191 * 0.05, -8192 * 0.05, -0.05]))
    assert r.acc_m_s2[:2] == pytest.approx(np.array([1, -2]) * 3.33e-3 * GRAVITY_M_S2)
    assert r.mag_gauss[0] == pytest.approx(2 * 0.5e-3)
    assert r.temp_c == pytest.approx(25.0 - 0.14)
    assert r.stale and r.nd_mask == 0
    thesis = AdisScales.for_range(150, ACCEL_SCALE_THESIS_MG)
    r2 = decode_burst(words, thesis)
    assert r2.acc_m_s2[0] == pytest.approx(10e-3 * GRAVITY_M_S2)
    assert r2.gyr_rad_s[0] == pytest.approx(np.deg2rad(8191 * 0.025))
    assert s.gyro_dps == 0.05
    with pytest.raises(ValueError):
        AdisScales.for_range(200)
    with pytest.raises(ValueError):
        decode_burst([0] * 11)


def test_nd_and_ea_flags_per_word():
    w = encode_burst([0, 0, 0], [0, 0, -9.81], [0.2, 0, 0.4], nd=0xFFF & ~(1 << 5),
                     ea=1 << 3)
    assert not w[5] & ND_BIT and w[4] & ND_BIT
    assert w[3] & EA_BIT and not w[2] & EA_BIT
    r = decode_burst(w)
    assert r.stale and r.alarm and r.nd_mask == 0xFFF & ~(1 << 5) and r.ea_mask == 1 << 3
    assert r.acc_m_s2[2] == pytest.approx(-9.81, abs=0.02)  # flags do not disturb values


vec = st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.array)


@settings(max_examples=200, deadline=None)
@given(g=vec, a=vec, m=vec, temp=st.floats(-40, 85), supply=st.floats(4.5, 5.5),
       scale=st.sampled_from([AdisScales(), AdisScales.for_range(75, 10.0)]))
def test_encode_decode_within_half_lsb(g, a, m, temp, supply, scale):
    gyr, acc, mag = g * np.deg2rad(70), a * 80.0, m * 2.5
    r = decode_burst(encode_burst(gyr, acc, mag, temp, supply, 0.5, scales=scale), scale)
    lsb = quantisation_lsb(scale)
    tol = 0.5 + 1e-9
    assert np.all(np.abs(r.gyr_rad_s - gyr) <= tol * lsb["gyr_rad_s"])
    assert np.all(np.abs(r.acc_m_s2 - acc) <= tol * lsb["acc_m_s2"])
    assert np.all(np.abs(r.mag_gauss - mag) <= tol * lsb["mag_gauss"])
    assert abs(r.temp_c - temp) <= tol * lsb["temp_c"]
    assert abs(r.supply_v - supply) <= tol * lsb["supply_v"]


def test_encode_saturates_instead_of_wrapping():
    r = decode_burst(encode_burst([100.0, -100.0, 0], [0, 0, 0], [0, 0, 0]))
    assert r.gyr_rad_s[0] > 7 and r.gyr_rad_s[1] < -7


# ---- encoders -----------------------------------------------------------------------------
def test_encoder_formula():
    assert counts_to_deg(32000) == 0.0
    assert counts_to_deg(42000) == 360.0
    assert counts_to_deg(31975) == pytest.approx(-0.9)


@settings(max_examples=100, deadline=None)
@given(start=st.integers(-100_000, 100_000),
       steps=st.lists(st.integers(-30_000, 30_000), min_size=1, max_size=60))
def test_unwrapper_recovers_continuous_counts(start, steps):
    true = np.cumsum([start, *steps])
    u = EncoderUnwrapper()
    out = [u.update(wrap_counts([c, -c, 2 * c % 7]))[0] for c in true]
    # unwrapped counts equal the truth up to the unknown initial wrap
    assert np.all(np.asarray(out) - true == out[0] - true[0])
    assert (out[0] - true[0]) % 65536 == 0


def test_counts_round_trip_within_one_count():
    a = np.deg2rad(np.array([[10.0, -20.0, 1234.5], [0.0, 0.0, -4000.0]]))
    c = rad_to_counts(a)
    assert np.all(np.abs(np.deg2rad(counts_to_deg(c)) - a) <= np.deg2rad(0.036 / 2 + 1e-9))


def test_table_kinematics_is_z_y_x():
    # outer axis z carries middle y carries inner x: q = qz ⊗ qy ⊗ qx
    x, y, z = 0.3, -0.4, 1.2
    q = table_quat([x, y, z])
    assert q == pytest.approx(euler_to_quat([x, y, z]) * np.sign(euler_to_quat([x, y, z])[0]))
    # rotating only the outer (yaw) axis by 90° turns body x to east
    assert quat_rotate(table_quat([0, 0, np.pi / 2]), [1, 0, 0]) == pytest.approx([0, 1, 0],
                                                                                   abs=1e-12)
    # inner axis alone: body y goes down when rolling +90°
    assert quat_rotate(table_quat([np.pi / 2, 0, 0]), [0, 1, 0]) == pytest.approx([0, 0, 1],
                                                                                   abs=1e-12)
