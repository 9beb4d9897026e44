"""The reference firmware's portable core (``firmware/core``), compiled with the host compiler
and driven through ctypes (``firmware/host/fwhost.c``):

- the C frame writer's bytes are the Python encoder's, bit for bit, and ingest's decoder takes
  them back exactly — across SEQ wraps and over every field's whole range, the new
  board-attitude frame included;
- the float32 C filters (``eskf``, ``ekf_dcm_ext``) follow the float64 Python variants on every
  BROAD trial within 0.05° RMS, and stay finite on hostile input the Python variants survive;
- the on-board turntable profile (``SENSOR=emulated``) is the simulator's motion, field and
  burst encoding;
- the generated headers (parameters, layouts, scenarios) are what the Python declarations give.
"""

from __future__ import annotations

import ctypes
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from triax.services.ingest import protocol as P
from triax.services.ingest.records import BoardAttitudeRecord

from triax.conventions import quat_angle, quat_conj, quat_multiply

FIRMWARE = Path(__file__).resolve().parents[1] / "firmware"
LIB = FIRMWARE / "build" / "host" / "libtriax_fw.so"
KINDS = {"eskf": 1, "ekf_dcm_ext": 2}
#: the C-vs-Python bound per BROAD trial (issue 19)
MAX_RMS_DEG = 0.05

u8p = ctypes.POINTER(ctypes.c_uint8)
u16p = ctypes.POINTER(ctypes.c_uint16)
u32p = ctypes.POINTER(ctypes.c_uint32)
f32p = ctypes.POINTER(ctypes.c_float)
f64p = ctypes.POINTER(ctypes.c_double)
i32p = ctypes.POINTER(ctypes.c_int32)


@pytest.fixture(scope="module")
def lib():
    subprocess.run(["make", "-s", "-C", str(FIRMWARE), "host-lib", f"PYTHON={sys.executable}"],
                   check=True)
    lib = ctypes.CDLL(str(LIB))
    lib.fwh_frame_imu.argtypes = [ctypes.c_uint16, ctypes.c_uint32, u16p, u8p]
    lib.fwh_frame_encoder.argtypes = [ctypes.c_uint16, ctypes.c_uint32, u16p, u8p]
    lib.fwh_frame_board_attitude.argtypes = [ctypes.c_uint16, ctypes.c_uint32, ctypes.c_uint16,
                                             ctypes.c_uint16, ctypes.c_uint8, f32p, u8p]
    for f in (lib.fwh_frame_imu, lib.fwh_frame_encoder, lib.fwh_frame_board_attitude):
        f.restype = ctypes.c_size_t
    lib.fwh_crc16.argtypes = [u8p, ctypes.c_size_t]
    lib.fwh_crc16.restype = ctypes.c_uint16
    lib.fwh_run.argtypes = [ctypes.c_int, ctypes.c_int, f64p, f64p, f64p, ctypes.c_int, f64p,
                            f64p, i32p]
    lib.fwh_profile.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_double, ctypes.c_uint32,
                                ctypes.c_int, f64p, u16p, u16p, u32p]
    return lib


def _ptr(a: np.ndarray, t):
    return a.ctypes.data_as(t)


def c_frame(lib, kind: str, *args) -> bytes:
    out = np.zeros(64, dtype=np.uint8)
    if kind == "imu":
        seq, t_us, words = args
        w = np.ascontiguousarray(words, dtype=np.uint16)
        n = lib.fwh_frame_imu(seq, t_us, _ptr(w, u16p), _ptr(out, u8p))
    elif kind == "encoder":
        seq, t_us, counts = args
        c = np.ascontiguousarray(counts, dtype=np.uint16)
        n = lib.fwh_frame_encoder(seq, t_us, _ptr(c, u16p), _ptr(out, u8p))
    else:
        seq, t_us, imu_seq, quat, flags, filt = args
        q = np.ascontiguousarray(quat, dtype=np.float32)
        n = lib.fwh_frame_board_attitude(seq, t_us, imu_seq, flags, filt, _ptr(q, f32p),
                                         _ptr(out, u8p))
    return out[:n].tobytes()


def c_run(lib, name: str, gyr, acc, mag, dts) -> tuple[np.ndarray, np.ndarray]:
    n = len(gyr)
    g, a = (np.ascontiguousarray(v, dtype=np.float64) for v in (gyr, acc))
    m = np.ascontiguousarray(mag if mag is not None else np.zeros((n, 3)), dtype=np.float64)
    d = np.ascontiguousarray(dts, dtype=np.float64)
    q = np.empty((n, 4))
    f = np.empty(n, dtype=np.int32)
    assert lib.fwh_run(KINDS[name], n, _ptr(g, f64p), _ptr(a, f64p), _ptr(m, f64p),
                       int(mag is not None), _ptr(d, f64p), _ptr(q, f64p), _ptr(f, i32p)) == 0
    return q, f


# ---- frames -----------------------------------------------------------------------------------


def test_crc_check_value(lib):
    data = np.frombuffer(b"123456789", dtype=np.uint8).copy()
    assert lib.fwh_crc16(_ptr(data, u8p), 9) == 0x29B1 == P.crc16(b"123456789")


def test_frames_bit_exact_across_seq_wrap_and_field_ranges(lib):
    rng = np.random.default_rng(19)
    dec = P.RigStreamDecoder()
    sent, stream = [], bytearray()
    t0 = 0xFFFFFFFF - 40 * 1221  # the µs clock wraps too, within the run
    for k in range(400):
        seq = (65500 + k) % 65536
        t_us = (t0 + k * 1221) % (1 << 32)
        words = rng.integers(0, 1 << 16, 12)
        words[:4] = [0, 0xFFFF, 0x8000, 0x7FFF] if k == 0 else words[:4]
        counts = rng.integers(0, 1 << 16, 3)
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        flags, filt = int(rng.integers(0, 1 << 16)), int(rng.integers(0, 256))
        frames = (c_frame(lib, "imu", seq, t_us, words), c_frame(lib, "encoder", seq, t_us, counts),
                  c_frame(lib, "board", seq, t_us, seq, quat, flags, filt))
        assert frames[0] == P.encode_imu_frame(seq, t_us, words.tolist())
        assert frames[1] == P.encode_encoder_frame(seq, t_us, counts.tolist())
        assert frames[2] == P.encode_board_attitude_frame(
            seq, t_us, seq, quat.astype(np.float32).tolist(), flags, filt)
        assert [len(f) for f in frames] == [36, 18, 33]
        stream += b"".join(frames)
        sent.append((words, counts, quat.astype(np.float32), flags))
    recs = dec.feed(bytes(stream))
    imu = [r for r in recs if isinstance(r, P.ImuRecord)]
    enc = [r for r in recs if isinstance(r, P.EncoderRecord)]
    board = [r for r in recs if isinstance(r, BoardAttitudeRecord)]
    assert len(imu) == len(enc) == len(board) == 400
    c = dec.counters_dict()
    assert c["crc_errors"] == c["bad_header"] == c["lost_frames"] == c["seq_resets"] == 0
    assert c["board_unpaired"] == c["board_invalid"] == c["board_lost"] == 0
    seqs = [r.seq for r in imu]
    assert seqs == list(range(65500, 65900))  # unwrapped through 65535 → 0
    for (words, counts, quat, flags), i, e, b in zip(sent, imu, enc, board, strict=True):
        assert list(i.words) == words.tolist()
        assert list(e.counts) == counts.tolist()
        assert (b.seq, b.t_device_ns, b.flags) == (i.seq, i.t_device_ns, flags)
        np.testing.assert_allclose(b.quat_wxyz, quat / np.linalg.norm(quat.astype(float)),
                                   rtol=0, atol=1e-15)
    assert [r.t_device_ns for r in imu] == sorted(r.t_device_ns for r in imu)


def test_board_frame_bounds(lib):
    """A board estimate with a non-finite or far-from-unit quaternion, or naming no recent IMU
    sample, is counted and dropped; a lost one is counted."""
    dec = P.RigStreamDecoder()
    good = (1.0, 0.0, 0.0, 0.0)
    stream = c_frame(lib, "board", 0, 10, 0, good, 0, 2)  # before any IMU sample: unpaired
    stream += c_frame(lib, "imu", 7, 1000, [0x8000] * 12)
    for seq, q in ((1, (np.nan, 0, 0, 0)), (2, (np.inf, 0, 0, 0)), (3, (3.0, 0, 0, 0)),
                   (4, good), (9, good)):
        stream += c_frame(lib, "board", seq, 1000, 7, q, 0, 2)
    stream += c_frame(lib, "board", 10, 1000, 7 + 40000, good, 0, 2)  # far off: unpaired
    recs = [r for r in dec.feed(stream) if isinstance(r, BoardAttitudeRecord)]
    c = dec.counters_dict()
    assert (c["board_unpaired"], c["board_invalid"], c["board_lost"]) == (2, 3, 4)
    assert len(recs) == 2 and all(r.seq == 7 and r.t_device_ns == 1_000_000 for r in recs)


# ---- filters vs Python --------------------------------------------------------------------------


def _python(name, trial_like, mag, dts):
    from triax.services.estimate import make_filter

    f = make_filter(name, trial_like.rate_hz, frame="NED")
    t = np.concatenate([[0.0], np.cumsum(dts[1:])])
    return f.run(trial_like.gyr, trial_like.acc, mag, rate_hz=trial_like.rate_hz,
                 timestamps_s=t if trial_like.timestamps_s is not None else None)


def _angle_deg(q1, q2):
    return np.degrees(quat_angle(quat_multiply(quat_conj(q1), q2)))


def _broad():
    from triax.datasets import broad_dir_from_env, load_broad_dir

    d = broad_dir_from_env()
    if not d.is_dir():
        pytest.skip(f"no BROAD trials in {d}")
    return load_broad_dir(d)


@pytest.mark.parametrize("name", list(KINDS))
def test_c_filter_follows_python_on_broad(lib, name):
    from triax.services.estimate.base import sample_intervals

    worst = []
    for trial in _broad():
        dts = sample_intervals(len(trial.gyr), trial.rate_hz, trial.timestamps_s)
        q_c, f_c = c_run(lib, name, trial.gyr, trial.acc, trial.mag, dts)
        res = _python(name, trial, trial.mag, dts)
        err = _angle_deg(q_c, res.quat)
        rms = float(np.sqrt(np.mean(err ** 2)))
        worst.append((rms, trial.name))
        assert np.all(np.isfinite(q_c))
        assert rms <= MAX_RMS_DEG, f"{name} on {trial.name}: C vs Python {rms:.4f}° RMS"
        # the flags follow too (a threshold crossed at float32 may move a sample or two)
        assert np.mean(f_c != res.flags) < 0.01, trial.name
    print(f"\n{name}: C float32 vs Python float64, worst trial {max(worst)}")


@pytest.mark.parametrize("name", list(KINDS))
def test_c_initial_rest_follows_python_on_a_noisy_1khz_gyro(lib, name):
    """The initial rest's low-passed test, its settling and its marks, in float32: on an
    ADIS16405's gyro noise at 1 kHz the C driver's rest lasts as long as Python's (~3 s), and
    the estimates agree."""
    from test_driver import _rest_then_turn
    from triax.services.estimate import Flag, make_filter

    gyr, acc, mag = _rest_then_turn(1000.0, 0.05, 20.0)
    q_c, f_c = c_run(lib, name, gyr, acc, mag, np.full(len(gyr), 1e-3))
    res = make_filter(name, 1000.0, frame="NED").run(gyr, acc, mag)
    calibrating = int(Flag.CALIBRATING)
    n_py = np.count_nonzero(res.flags & calibrating)
    assert n_py > 2800 and abs(np.count_nonzero(f_c & calibrating) - n_py) <= 2
    assert float(np.sqrt(np.mean(_angle_deg(q_c, res.quat) ** 2))) <= MAX_RMS_DEG


def _hostile(rng, n=3000, rate=100.0):
    """Smooth motion, then every kind of bad sample the Python variants take: NaN and ±inf in
    any input, zero and huge accelerometer and field, dt zero, negative, NaN and huge."""
    t = np.arange(n) / rate
    w = np.stack([0.6 * np.sin(2 * np.pi * f * t + p) for f, p in
                  zip(rng.uniform(0.1, 1.0, 3), rng.uniform(0, 6, 3), strict=True)], axis=1)
    gyr = w + rng.normal(scale=0.01, size=(n, 3))
    acc = np.tile([0.0, 0.0, -9.81], (n, 1)) + rng.normal(scale=0.3, size=(n, 3))
    mag = np.tile([0.2, 0.01, 0.38], (n, 1)) + rng.normal(scale=0.01, size=(n, 3))
    dts = np.full(n, 1.0 / rate)
    bad = [np.nan, np.inf, -np.inf, 0.0, 1e30, -1e30, 1e-30, 1e6]
    for _ in range(n // 10):
        k = int(rng.integers(0, n))
        which = int(rng.integers(0, 4))
        v = bad[int(rng.integers(0, len(bad)))]
        if which == 3:
            dts[k] = [0.0, -0.01, np.nan, 2.0, 1e9, 1e-9][int(rng.integers(0, 6))]
        else:
            (gyr, acc, mag)[which][k, int(rng.integers(0, 3))] = v
    return gyr, acc, mag, dts


@pytest.mark.parametrize("name", list(KINDS))
def test_c_filter_finite_on_hostile_input(lib, name):
    from triax.services.estimate import make_filter

    for seed in range(10):
        gyr, acc, mag, dts = _hostile(np.random.default_rng(seed))
        for m in (mag, None):
            q_c, f_c = c_run(lib, name, gyr, acc, m, dts)
            # the Python variant on the same per-sample dts (a NaN or negative one holds)
            f = make_filter(name, 100.0, frame="NED")
            q_py = f.run(gyr, acc, m, dts=dts).quat
            survived = np.all(np.isfinite(q_py), axis=1)
            assert survived.mean() > 0.99, f"the Python {name} itself fails on seed {seed}"
            assert np.all(np.isfinite(q_c[survived])), f"{name}, seed {seed}: non-finite C"
            np.testing.assert_allclose(np.linalg.norm(q_c, axis=1), 1.0, atol=1e-5)
            held = ~np.isfinite(dts) | (dts <= 0)
            assert np.all(f_c[held] & 1), "a sample with a bad dt is held"


# ---- the on-board profile is the simulator's ---------------------------------------------


@pytest.mark.parametrize("index", range(10))
def test_profile_is_the_simulators(lib, index):
    from triax.services.ingest import sim

    name = list(sim.SCENARIOS)[index]
    n, rate = 2000, 100.0
    ref = sim.simulate(name, rate, n / rate, seed=0, errors=sim.ErrorModel.none())
    truth = np.empty((n, 12))
    words = np.empty((n, 12), dtype=np.uint16)
    counts = np.empty((n, 3), dtype=np.uint16)
    t_us = np.empty(n, dtype=np.uint32)
    assert lib.fwh_profile(index, n, rate, 0, 0, _ptr(truth, f64p), _ptr(words, u16p),
                           _ptr(counts, u16p), _ptr(t_us, u32p)) == 0
    np.testing.assert_array_equal(t_us, ref.t_us)
    wrapped = np.angle(np.exp(1j * (truth[:, 0:3] - ref.angles_rad)))
    np.testing.assert_allclose(wrapped, 0.0, atol=5e-6)  # float32: 0.0003°
    # the simulator's rates are central differences: at the kink where the motion starts they
    # average its two sides; the profile's are the analytic ones
    smooth = np.abs(ref.t_s - sim.SCENARIOS[name].rest_s) > 2e-4
    np.testing.assert_allclose(truth[smooth, 3:6], ref.gyr_true[smooth], atol=2e-5)
    np.testing.assert_allclose(truth[smooth, 6:9], ref.acc_true[smooth], atol=2e-4)
    np.testing.assert_allclose(truth[:, 9:12], ref.mag_true, atol=2e-6)
    dw = (words[smooth].astype(np.int64) - ref.words[smooth]) % (1 << 16)
    dw = np.minimum(dw, (1 << 16) - dw)
    assert dw.max() <= 1 and np.mean(dw == 0) > 0.99  # a float32 rounding at a half LSB
    dc = (counts.astype(np.int64) - ref.encoder_counts_raw) % (1 << 16)
    assert np.all(np.minimum(dc, (1 << 16) - dc) <= 1)


def test_profile_errors_are_the_models_size(lib):
    from triax.services.ingest import sim

    n, rate = 6000, 100.0
    out = [np.empty((n, 12)), np.empty((n, 12), dtype=np.uint16), np.empty((n, 3), np.uint16),
           np.empty(n, np.uint32)]
    assert lib.fwh_profile(0, n, rate, 7, 1, _ptr(out[0], f64p), _ptr(out[1], u16p),
                           _ptr(out[2], u16p), _ptr(out[3], u32p)) == 0
    from triax.services.ingest.adis16405 import decode_bursts

    gyr = np.array([r.gyr_rad_s for r in decode_bursts(out[1].astype(np.int64))])
    em = sim.ErrorModel()
    noise = np.std(np.diff(gyr, axis=0), axis=0) / np.sqrt(2)
    expect = np.deg2rad(em.gyro_noise_dps_rthz) * np.sqrt(rate / 2)
    np.testing.assert_allclose(noise, expect, rtol=0.15)


def test_generated_headers_are_current():
    r = subprocess.run([sys.executable, str(FIRMWARE / "tools" / "gen_headers.py"), "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
