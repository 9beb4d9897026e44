"""`triax import`: BROAD trials and thesis text logs into MCAP with the bus schemas.

The key check: the ImuSamples read back from the file, run through a filter with the live
estimator's per-sample dt (device-time differences), give the offline evaluator's estimates
to 1e-9."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
from support import write_json_recording
from triax.schemas import EncoderSample, ImuSample, ReferenceAttitude, keys
from triax.services.evaluate.offline import run_filter
from triax.services.ingest.importer import (
    UT_TO_GAUSS,
    device_times_ns,
    import_broad,
    import_thesis_log,
)
from triax.services.ingest.thesis_log import format_line

from triax.conventions import enu_to_ned, ned_to_enu, quat_canonical, quat_to_euler
from triax.datasets import load_broad
from triax.recording import read_log

N = 20000  # the first N samples of the trial keep the test fast
TRIAL = "03_undisturbed_slow_rotation_C.hdf5"


@pytest.fixture(scope="module")
def broad_import(broad_dir, tmp_path_factory):
    path = broad_dir / TRIAL
    out = tmp_path_factory.mktemp("imp") / "broad.mcap"
    topics = import_broad(path, out, rig="b", t0_ns=1_700_000_000_000_000_000, count=N)
    records, reader = read_log(out)
    return load_broad(path), topics, records, reader


def _decoded(records, key, schema):
    out = [m for r in records if r.topic == key for m in r.messages()]
    assert all(isinstance(m, schema) for m in out)
    return out


def test_broad_counts_units_and_times(broad_import):
    trial, topics, records, reader = broad_import
    assert reader.finalized
    imu = _decoded(records, keys.imu("b"), ImuSample)
    ref = _decoded(records, keys.reference("b"), ReferenceAttitude)
    scored = trial.movement[:N] & np.isfinite(trial.quat_ref_enu[:N]).all(axis=1)
    assert len(imu) == N == topics[keys.imu("b")]
    assert len(ref) == int(scored.sum()) == topics[keys.reference("b")] > 1000
    assert not any(t.startswith("/") for t in topics)  # derived: from an evaluator's errors
    assert [m.seq for m in imu] == list(range(N))
    assert [m.seq for m in ref] == list(np.flatnonzero(scored))  # movement mask = presence
    # full float64, mag µT → gauss
    np.testing.assert_array_equal([m.gyr_rad_s for m in imu], trial.gyr[:N])
    np.testing.assert_array_equal([m.acc_m_s2 for m in imu], trial.acc[:N])
    np.testing.assert_array_equal([m.mag_gauss for m in imu], trial.mag[:N] * UT_TO_GAUSS)
    assert 0.2 < np.linalg.norm(imu[0].mag_gauss) < 0.7  # an earth field in gauss
    # device time from the rate: BROAD's 2000/7 Hz is exactly 3.5 ms
    t = np.array([m.t_device_ns for m in imu])
    assert set(np.diff(t)) == {3_500_000}
    np.testing.assert_array_equal(t, device_times_ns(N, trial.rate_hz))
    assert imu[5].t_host_ns == 1_700_000_000_000_000_000 + t[5]
    first = next(r for r in records if r.topic == keys.imu("b"))
    n = len(first.batch())  # a batch, at its last sample's host time
    assert first.log_time_ns == first.publish_time_ns == imu[n - 1].t_host_ns


def test_broad_reference_is_body_to_ned(broad_import):
    trial, _, records, _ = broad_import
    ref = _decoded(records, keys.reference("b"), ReferenceAttitude)
    for m in (ref[0], ref[len(ref) // 2], ref[-1]):
        q_enu = trial.quat_ref_enu[m.seq]
        want = quat_canonical(enu_to_ned(q_enu))
        np.testing.assert_allclose(m.quat_wxyz, want, atol=1e-15)
        assert m.quat_wxyz[0] >= 0
        np.testing.assert_allclose(m.euler_rad, quat_to_euler(want), atol=1e-12)
        # and back: the same rotation as the file's ENU quaternion
        back = ned_to_enu(np.array(m.quat_wxyz))
        assert min(np.abs(back - q_enu).max(), np.abs(back + q_enu).max()) < 1e-12
        assert m.source == "dataset"


@pytest.mark.parametrize("variant", ["madgwick", "ekf_dcm_ext"])
def test_imported_samples_give_the_offline_estimates_to_1e9(broad_import, variant):
    trial, _, records, _ = broad_import
    imu = _decoded(records, keys.imu("b"), ImuSample)
    # offline, exactly as `triax evaluate` runs it (causal: the first N samples of the trial)
    part = dataclasses.replace(trial, gyr=trial.gyr[:N], acc=trial.acc[:N], mag=trial.mag[:N],
                               quat_ref_enu=trial.quat_ref_enu[:N],
                               movement=trial.movement[:N])
    offline = run_filter(variant, part)
    # live rule: first dt = 1/rate, then device-time differences, body→NED
    from triax.services.estimate import make_filter

    f = make_filter(variant, trial.rate_hz, frame="NED")
    live = np.empty((N, 4))
    prev = None
    for i, m in enumerate(imu):
        dt = 1.0 / trial.rate_hz if prev is None else (m.t_device_ns - prev) * 1e-9
        prev = m.t_device_ns
        live[i] = f.update(m.gyr_rad_s, m.acc_m_s2, m.mag_gauss, dt=dt).quat
    np.testing.assert_allclose(ned_to_enu(live), offline, rtol=0, atol=1e-9)
    assert np.abs(offline[-1] - offline[0]).max() > 0.1  # it moved: not a trivial match

    try:  # the live estimator's own core, when it is there
        from triax.services.estimate.service import EstimatorCore
    except ImportError:
        return
    core = EstimatorCore(variant, "b", trial.rate_hz)
    est = [core.process(m) for m in imu]
    q = np.array([e.quat_wxyz for e in est])
    np.testing.assert_allclose(ned_to_enu(q), offline, rtol=0, atol=1e-9)
    assert [e.input_seq for e in est] == list(range(N))


def test_thesis_log_import(tmp_path):
    src = tmp_path / "run.txt"
    lines = ["# header line, not data"]
    for i in range(50):
        lines.append(format_line(est_deg=[0, 0, 0], gyr_rad_s=[0.001 * i, 0.0, -0.002],
                                 acc_m_s2=[0.0, 0.0, -9.80665], mag_gauss=[0.2, 0.0, 0.4],
                                 enc_counts=[32000 + 10 * i, 32000, 32000 - i],
                                 ref_deg=[0, 0, 0]))
    lines.insert(20, "garbage")
    lines.append("1 2 3 4 5 6 7 8 9 10 11 12")  # IMU only, no encoder
    src.write_text("\n".join(lines) + "\n")
    out = tmp_path / "run.mcap"
    topics, counters = import_thesis_log(src, out, rig="t", rate_hz=50.0, t0_ns=10**18)
    assert counters["rejected_lines"] == 2
    assert topics[keys.imu("t")] == 51
    assert topics[keys.encoder("t")] == topics[keys.reference("t")] == 50
    records, reader = read_log(out)
    assert reader.finalized
    imu = _decoded(records, keys.imu("t"), ImuSample)
    enc = _decoded(records, keys.encoder("t"), EncoderSample)
    ref = _decoded(records, keys.reference("t"), ReferenceAttitude)
    assert [m.seq for m in imu] == list(range(51))
    assert imu[10].t_device_ns == 10 * 20_000_000 and imu[10].t_host_ns == 10**18 + 2 * 10**8
    assert imu[10].gyr_rad_s == pytest.approx((0.010, 0.0, -0.002))
    assert imu[3].acc_m_s2[2] == pytest.approx(-9.80665, abs=1e-9)
    assert imu[0].temp_c is None and imu[-1].mag_gauss == pytest.approx((0.010, 0.011, 0.012))
    assert enc[7].counts == (32070, 32000, 31993)
    # encoder angles → reference (table roll = x counts): 70 counts = 70·2π/10000 rad
    assert ref[7].euler_rad[0] == pytest.approx(70 * 2 * np.pi / 10000)
    assert ref[7].euler_rad[2] == pytest.approx(-7 * 2 * np.pi / 10000)
    assert ref[7].source == "turntable-encoders"


def test_import_cli_and_inspect(tmp_path):
    src = tmp_path / "run.txt"
    src.write_text("\n".join(format_line([0, 0, 0], [0, 0, 0], [0, 0, -9.8], [0.2, 0, 0.4],
                                         [32000, 32000, 32000]) for _ in range(10)) + "\n")
    out = tmp_path / "o.mcap"
    cli = [sys.executable, "-c", "import sys; from triax.cli import main; sys.exit(main())"]
    r = subprocess.run([*cli, "import", "thesis-log", str(src), "-o", str(out), "--rate", "10",
                        "--rig", "c"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([*cli, "inspect", str(out), "--json"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    topics = json.loads(r.stdout)["topics"]
    assert topics["triax/c/imu"]["count"] == 10
    assert topics["triax/c/imu"]["rate_hz"] == pytest.approx(10.0)
    r = subprocess.run([*cli, "import", "broad", str(tmp_path / "nope.hdf5"), "-o",
                        str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no such file" in r.stderr


def _trial_with_nan_samples(n: int = 400):
    from triax.datasets import Trial

    rng = np.random.default_rng(8)
    gyr = rng.normal(0.0, 0.05, (n, 3))
    acc = np.tile([0.0, 0.0, 9.81], (n, 1)) + rng.normal(0.0, 0.05, (n, 3))
    mag = np.tile([20.0, 0.0, -40.0], (n, 1))
    nan_at = {"gyr": [50, 51, 300], "acc": [120], "mag": [200, 399]}
    for name, rows in nan_at.items():
        {"gyr": gyr, "acc": acc, "mag": mag}[name][rows, 1] = np.nan
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    trial = Trial("nan", 100.0, gyr, acc, mag, q, np.ones(n, dtype=bool))
    return trial, nan_at


def test_nan_samples_import_flagged_and_replay_into_held_estimates(tmp_path):
    """A NaN in a source sample: on the bus that vector is [0, 0, 0] with its `missing` bit —
    a message that passes its own schema — so replay takes it, and an estimator holds its
    previous estimate for a missing gyro or accel (HELD, `bad_inputs`) instead of using zeros,
    and runs a sample whose magnetometer alone is missing without it (6D: NO_MAG)."""
    from triax.schemas.imu import MISSING_ACC, MISSING_GYR, MISSING_MAG
    from triax.services.estimate import Flag
    from triax.services.estimate.service import EstimatorCore
    from triax.services.ingest.importer import broad_messages, write_messages
    from triax.services.ingest.replay import replay_plan

    trial, nan_at = _trial_with_nan_samples()
    out = tmp_path / "nan.mcap"
    write_messages(broad_messages(trial, "n", 10**18), out)
    records, _ = read_log(out)
    rows = [r.batch() for r in records if r.topic == keys.imu("n")]
    missing = np.concatenate([b.missing for b in rows]).tolist()
    gyr = np.concatenate([b.gyr_rad_s for b in rows])
    assert len(missing) == len(trial)
    bits = {"gyr": MISSING_GYR, "acc": MISSING_ACC, "mag": MISSING_MAG}
    want = {i: 0 for i in range(len(trial))}
    for name, rows in nan_at.items():
        for i in rows:
            want[i] |= bits[name]
    assert missing == [want[i] for i in range(len(trial))]
    assert np.isnan(gyr[50]).all() and np.isfinite(gyr[52]).all() and gyr[52][0] != 0.0
    invalid: dict[str, int] = {}
    plan = [m for item in replay_plan(out, invalid=invalid) if item.key == keys.imu("n")
            for m in item.message.messages()]
    assert invalid == {} and len(plan) == len(trial)
    assert all(np.isnan(plan[50].gyr_rad_s)) and plan[50].missing == MISSING_GYR
    core = EstimatorCore("madgwick", "n", rate_hz=100.0)
    est = [core.process(m) for m in plan]
    held = [i for i, e in enumerate(est) if e.flags & Flag.HELD]
    assert held == sorted(nan_at["gyr"] + nan_at["acc"])
    assert core.counters["bad_inputs"] == 4 and core.counters["mag_missing"] == 2
    assert all(est[i].flags & Flag.NO_MAG for i in nan_at["mag"])
    assert not est[198].flags & Flag.NO_MAG
    assert est[51].quat_wxyz == est[49].quat_wxyz
    assert np.isfinite([e.quat_wxyz for e in est]).all()


def test_files_with_null_floats_from_before_replay_as_flagged(tmp_path):
    """Files imported before (NaN written as JSON null) replay too: a null is not a number."""
    from triax.services.ingest.replay import replay_plan

    sample = ImuSample(rig="o", seq=0, t_device_ns=0, t_host_ns=1, gyr_rad_s=(0.1, 0.0, 0.0),
                       acc_m_s2=(0.0, 0.0, -9.81), mag_gauss=(0.2, 0.0, 0.4))
    old = sample.to_json().replace(b'"gyr_rad_s":[0.1,0.0,0.0]', b'"gyr_rad_s":[null,0.0,0.0]')
    old = old.replace(b',"missing":0', b"")
    path = tmp_path / "old.mcap"

    write_json_recording(path, [(keys.imu("o"), sample, 1, old),
                                (keys.imu("o"), sample.model_copy(update={"seq": 1}), 2)])
    got = [m for item in replay_plan(path) for m in item.message.messages()]
    assert [m.missing for m in got] == [1, 0]


def test_import_says_which_file_it_wrote(tmp_path):
    src = tmp_path / "run7.txt"
    src.write_text("\n".join(format_line([0, 0, 0], [0, 0, 0], [0, 0, -9.8], [0.2, 0, 0.4],
                                         [32000, 32000, 32000]) for _ in range(5)) + "\n")
    cli = [sys.executable, "-c", "import sys; from triax.cli import main; sys.exit(main())"]
    outdir = tmp_path / "out"
    outdir.mkdir()
    for out_args, want, cwd in (([], tmp_path / "run7.mcap", tmp_path),
                                (["-o", str(outdir)], outdir / "run7.mcap", tmp_path),
                                (["-o", str(tmp_path / "x.mcap")], tmp_path / "x.mcap", None)):
        r = subprocess.run([*cli, "import", "thesis-log", str(src), *out_args],
                           capture_output=True, text=True, timeout=60, cwd=cwd)
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() in (str(want), want.name) and want.is_file()
        assert f"wrote {r.stdout.strip()} (" in r.stderr
    r = subprocess.run([*cli, "import", "thesis-log", str(src), "-o", str(src)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "is the input" in r.stderr and src.read_text()
