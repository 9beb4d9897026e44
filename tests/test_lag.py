"""``triax calibrate lag``: a known magnetometer delay on simulated data is recovered by both the
reference scan and the reference-free consistency scan, within one sample."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from triax.services.ingest.lag import advance, scan_consistency, scan_reference
from triax.services.ingest.sim import ErrorModel, simulate

from triax.cli import main
from triax.conventions import ned_to_enu

RATE = 200.0
#: the rig's noise, without the (uncalibrated) hard and soft iron: a body-fixed field offset
#: turns with the gyro and would hide the delay from the consistency scan
ERRORS = dataclasses.replace(ErrorModel(), hard_iron_gauss=(0.0, 0.0, 0.0), soft_iron_sigma=0.0)


def _sim(delay_s, scenario="TN2-AXYZ", seed=3, seconds=40.0):
    return simulate(scenario, RATE, seconds, seed, errors=ERRORS, mag_delay_s=delay_s)


@pytest.mark.parametrize("delay_samples", [0.0, 2.0, 4.0, 6.5])
def test_known_delay_recovered_by_both_methods(delay_samples):
    d = delay_samples / RATE
    r = _sim(d)
    ref = scan_reference(r.mag, ned_to_enu(r.quat_true_ned), RATE)
    con = scan_consistency(r.gyr, r.mag, RATE)
    assert abs(ref.delay_samples - delay_samples) < 1.0, ref.delay_samples
    assert abs(con.delay_samples - delay_samples) < 1.0, con.delay_samples


def test_delay_changes_the_score():
    """Control: the scans really see the delay (a delayed field scores worse at zero lag than at
    the true lag, and an undelayed one the other way round)."""
    r = _sim(4.0 / RATE)
    con = scan_consistency(r.gyr, r.mag, RATE)
    assert con.contrast > 1.2
    zero = _sim(0.0)
    ref0 = scan_reference(zero.mag, ned_to_enu(zero.quat_true_ned), RATE)
    assert ref0.delay_samples == pytest.approx(0.0, abs=0.5)


def test_constant_rate_hides_the_delay_from_consistency():
    """A constant rotation rate turns a delay into a constant offset: the consistency scan must
    not claim a sharp answer there (its curve is flat)."""
    r = simulate("TN2-Z", RATE, 30.0, 1, errors=ERRORS, mag_delay_s=4.0 / RATE)
    moving = r.t_s > 3.0
    con = scan_consistency(r.gyr[moving], r.mag[moving], RATE)
    assert con.contrast < 1.05 and con.verdict == "not shown"


def test_advance_interpolates():
    x = np.arange(10.0)[:, None] * np.ones((1, 3))
    np.testing.assert_allclose(advance(x, 1.5)[:5, 0], [1.5, 2.5, 3.5, 4.5, 5.5])
    np.testing.assert_allclose(advance(x, -2.0)[:3, 0], [0.0, 0.0, 0.0])


def test_cli_on_a_broad_like_file(tmp_path, capsys):
    """The verb reads a BROAD .hdf5 (written here from simulated data) and prints both."""
    h5py = pytest.importorskip("h5py")
    d = 3.0 / RATE
    r = _sim(d)
    path = tmp_path / "sim_trial.hdf5"
    with h5py.File(path, "w") as f:
        f["imu_gyr"], f["imu_acc"], f["imu_mag"] = r.gyr, r.acc, r.mag * 100.0  # µT
        f["opt_quat"] = ned_to_enu(r.quat_true_ned)
        f["movement"] = np.ones(len(r), dtype=bool)
        f.attrs["sampling_rate"] = RATE
    out = tmp_path / "lag.json"
    assert main(["calibrate", "lag", str(path), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "reference" in text and "consistency" in text
    # the delay's contrast, named, judged and explained (it was "depth 3.303", unexplained)
    assert "contrast" in text and ": clear" in text and "does not show its delay" in text
    assert "depth" not in text
    rows = json.loads(out.read_text())
    for method in ("reference", "consistency"):
        assert abs(rows[0][method]["delay_samples"] - 3.0) < 1.0
        assert rows[0][method]["contrast"] >= 1.3 and rows[0][method]["verdict"] == "clear"


def test_cli_bad_file(tmp_path, capsys):
    bad = tmp_path / "x.txt"
    bad.write_text("nothing")
    assert main(["calibrate", "lag", str(bad)]) == 2
    assert "expected" in capsys.readouterr().err


def test_cli_on_an_mcap_recording(tmp_path, capsys):
    """A triax recording (IMU samples and the reference, written with the recorder's writer and
    read back) with a known magnetometer delay: both methods find it."""
    from triax.schemas import ImuSample, ReferenceAttitude, keys

    from triax.conventions import quat_canonical, quat_to_euler
    from triax.recording import LogWriter

    d = 4.0 / RATE
    r = _sim(d, seconds=25.0)
    path = tmp_path / "rec.mcap"
    with LogWriter(path) as w:
        for k in range(len(r)):
            t_ns = int(r.t_us[k]) * 1000
            w.write(keys.imu("lagrig"), ImuSample(
                rig="lagrig", seq=k, t_device_ns=t_ns, t_host_ns=t_ns,
                gyr_rad_s=tuple(r.gyr[k]), acc_m_s2=tuple(r.acc[k]),
                mag_gauss=tuple(r.mag[k])), t_ns)
            q = quat_canonical(r.quat_true_ned[k])
            w.write(keys.reference("lagrig"), ReferenceAttitude(
                rig="lagrig", seq=k, t_device_ns=t_ns, t_host_ns=t_ns,
                quat_wxyz=tuple(q), euler_rad=tuple(quat_to_euler(q))), t_ns)
    out = tmp_path / "lag.json"
    assert main(["calibrate", "lag", str(path), "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert rows[0]["rate_hz"] == pytest.approx(RATE, rel=1e-3)
    for method in ("reference", "consistency"):
        assert abs(rows[0][method]["delay_samples"] - 4.0) < 1.0, rows[0][method]
