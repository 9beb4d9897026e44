"""EuRoC / TUM-VI ASL folders (written here with the csv module) read as trials: 6D, the
reference's extrinsics (sensor.yaml T_BS), a folder without ground truth, garbled lines."""

from __future__ import annotations

import json

import numpy as np
import pytest
from recording_fixtures import attitude, readings, stamps, write_euroc

from triax.cli import main
from triax.conventions import (
    matrix_to_quat,
    quat_angle,
    quat_conj,
    quat_from_axis_angle,
    quat_multiply,
    quat_to_matrix,
)
from triax.datasets import DatasetError
from triax.readers import RecordingOptions, load_recordings
from triax.recording import read_log

RATE, DURATION = 200.0, 5.0
EUROC_VICON0_T_BS = [0.33638, -0.01749, 0.94156, 0.06901,
                     -0.02078, -0.99972, -0.01114, -0.02781,
                     0.94150, -0.01582, -0.33665, -0.12395,
                     0.0, 0.0, 0.0, 1.0]
EUROC_VICON0_YAML = """%YAML:1.0
# Sensor extrinsics wrt. the body-frame.
sensor_type: visual-inertial
comment: Vicon markers
T_BS:
  cols: 4
  rows: 4
  data: [0.33638, -0.01749,  0.94156,  0.06901,
         -0.02078, -0.99972, -0.01114, -0.02781,
          0.94150, -0.01582, -0.33665, -0.12395,
          0.0,      0.0,      0.0,      1.0]
"""


def _angle_deg(a, b):
    return np.degrees(quat_angle(quat_multiply(quat_conj(a), b)))


def _sequence(root, **kw):
    t = stamps(RATE, DURATION)
    gyr, acc, _ = readings(t)
    t_ref = stamps(RATE, DURATION, 0.0021)  # the ground truth has stamps of its own
    kw.setdefault("q_ref_wxyz", attitude(t_ref))
    return write_euroc(root, t, gyr, acc, t_ref_ns=t_ref, **kw), t


def test_a_sequence_reads_as_a_6d_trial(tmp_path):
    root, t = _sequence(tmp_path / "MH_01_easy")
    for path in (root, root / "mav0"):
        (trial,) = load_recordings("euroc", path)
        gyr, acc, _ = readings(t)
        assert trial.name == "MH_01_easy" and trial.mag is None
        np.testing.assert_array_equal(trial.gyr, gyr)  # written with repr: exact
        np.testing.assert_array_equal(trial.acc, acc)
        assert trial.t0_ns == t[0] and trial.rate_hz == pytest.approx(RATE)
        assert trial.pairing.paired == len(t) - 1  # the first sample precedes the reference
        err = _angle_deg(trial.quat_ref_enu[trial.movement], attitude(t[trial.movement]))
        assert err.max() < 0.01
        assert any("every filter runs 6D" in n for n in trial.notes)


def test_a_directory_of_sequences_is_one_trial_each(tmp_path):
    _sequence(tmp_path / "V1_01_easy")
    _sequence(tmp_path / "MH_01_easy")
    (tmp_path / "notes.txt").write_text("not a sequence")
    trials = load_recordings("euroc", tmp_path)
    assert [t.name for t in trials] == ["MH_01_easy", "V1_01_easy"]
    assert [t.name for t in load_recordings("euroc", tmp_path, names=["V1_01_easy"])] == \
        ["V1_01_easy"]


def test_vicon_markers_are_taken_to_the_imu_by_t_bs(tmp_path):
    """EuRoC's vicon0 measures its markers' frame S; sensor.yaml's T_BS (S → body = IMU) takes
    the reference to the IMU's axes."""
    q_bs = quat_from_axis_angle(np.array([0.2, -0.9, 0.4]), np.radians(110))
    t_bs = np.eye(4)
    t_bs[:3, :3] = quat_to_matrix(q_bs)
    t_bs[:3, 3] = [0.07, -0.02, -0.12]
    t_ref = stamps(RATE, DURATION, 0.0021)
    q_rs = quat_multiply(attitude(t_ref), q_bs)  # the markers' attitude: q_R_imu ⊗ q_imu_S
    root, t = _sequence(tmp_path / "V1_01_easy", q_ref_wxyz=q_rs, reference="vicon0",
                        t_bs=t_bs)
    (trial,) = load_recordings("euroc", root)
    err = _angle_deg(trial.quat_ref_enu[trial.movement], attitude(t[trial.movement]))
    assert err.max() < 0.01
    assert any("T_BS rotates by 110.00°: applied" in n for n in trial.notes)
    np.testing.assert_allclose(matrix_to_quat(t_bs[:3, :3]), q_bs, atol=1e-12)
    # EuRoC's own vicon0/sensor.yaml (Vicon room sequences), five digits a number
    (root / "mav0" / "vicon0" / "sensor.yaml").write_text(EUROC_VICON0_YAML)
    (trial,) = load_recordings("euroc", root)
    r = np.array(EUROC_VICON0_T_BS).reshape(4, 4)[:3, :3]
    angle = np.degrees(np.arccos((np.trace(r) - 1) / 2))  # 179.82° (ill-conditioned near 180°)
    note = next(n for n in trial.notes if "T_BS rotates by" in n)
    assert float(note.split("rotates by ")[1].split("°")[0]) == pytest.approx(angle, abs=0.05)
    (root / "mav0" / "vicon0" / "sensor.yaml").write_text("%YAML:1.0\nT_BS:\n  data: [1, 2]\n")
    with pytest.raises(DatasetError, match="T_BS is not a 4×4 matrix"):
        load_recordings("euroc", root)


def test_without_ground_truth_evaluate_cannot_score_and_import_works(tmp_path, capsys):
    t = stamps(RATE, DURATION)
    gyr, acc, _ = readings(t)
    root = write_euroc(tmp_path / "seq", t, gyr, acc, t_ref_ns=t, reference="leica0")
    rc = main(["evaluate", str(root), "--format", "euroc", "--filters", "madgwick", "--quiet"])
    err = " ".join(capsys.readouterr().err.split())
    assert rc == 2
    assert "cannot score, no reference (no attitude ground truth (state_groundtruth_estimate0 / " \
        "vicon0 / mocap0): leica0 has positions only); triax import still converts it" in err
    out = tmp_path / "seq.mcap"
    assert main(["import", "euroc", str(root), "-o", str(out)]) == 0
    records, reader = read_log(out)
    imu = [m for r in records if r.topic == "triax/rig1/imu" for m in r.messages()]
    assert len(imu) == len(t) and not any(r.topic == "triax/rig1/reference" for r in records)
    assert imu[0].missing == 4 and np.isnan(imu[0].mag_gauss).all()  # no magnetometer
    assert imu[0].t_host_ns == t[0] and imu[1].t_device_ns == 5_000_000
    assert imu[3].gyr_rad_s == tuple(gyr[3])  # full float64


def test_garbled_lines_are_counted_and_skipped(tmp_path):
    root, t = _sequence(tmp_path / "seq")
    csv = root / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines()
    lines.insert(10, "1403636579763555584,0.1,nan-ish,0.3")
    lines.insert(20, "")
    lines.insert(30, "garbage")
    csv.write_text("\n".join(lines) + "\n")
    (trial,) = load_recordings("euroc", root)
    assert len(trial) == len(t)
    assert any("2 lines that do not parse skipped (the first: line 11)" in n for n in trial.notes)


def test_evaluate_says_what_6d_metrics_mean(tmp_path, capsys):
    root, _ = _sequence(tmp_path / "seq")
    out = tmp_path / "r.json"
    for align in ([], ["--align"]):
        rc = main(["evaluate", str(root), "--format", "euroc", "--filters", "madgwick",
                   "--quiet", "--json", str(out), *align])
        text = " ".join(capsys.readouterr().out.split())
        assert rc == 0
        assert "No magnetometer in every trial: every filter ran 6D (gyro + accelerometer). " \
            "Meaningful: incl., roll, pitch." in text
        assert ("--align removed the constant offset" in text) == bool(align)
        res = json.loads(out.read_text())
        assert res["recordings"]["seq"]["magnetometer"] is False
        assert res["trials"]["seq"]["madgwick"]["inclination_rmse_deg"] < 1.0
    # triax tune takes the same trials
    assert main(["tune", "--filter", "madgwick", str(root), "--format", "euroc", "--folds", "0",
                 "--budget", "2", "--quiet"]) == 0
    assert "in-sample (fit on all)" in capsys.readouterr().out


def test_missing_layout_is_a_clear_error(tmp_path):
    with pytest.raises(DatasetError, match="no mav0/ folder"):
        load_recordings("euroc", tmp_path)
    (tmp_path / "mav0").mkdir()
    with pytest.raises(DatasetError, match="no mav0/imu0/data.csv"):
        load_recordings("euroc", tmp_path)
    root, _ = _sequence(tmp_path / "s")
    with pytest.raises(DatasetError, match=r"no cam0/data.csv \(--reference-sensor\); there is: "
                       "imu0, state_groundtruth_estimate0"):
        load_recordings("euroc", root, RecordingOptions(reference_sensor="cam0"))
