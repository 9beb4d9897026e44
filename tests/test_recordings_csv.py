"""CSV recordings (written here with the csv module) read as trials through the column map shared
with the live CSV decoder: header or --columns, units, a banner and garbled lines counted and
skipped, 32-bit millis() wrap, reference quaternion columns in NED or ENU."""

from __future__ import annotations

import numpy as np
import pytest
from recording_fixtures import attitude, readings, stamps, write_csv
from triax.services.ingest.formats.columns import header_columns, parse_columns, scales

from triax.conventions import enu_to_ned, quat_angle, quat_conj, quat_multiply
from triax.datasets import DatasetError
from triax.readers import RecordingOptions, load_recordings

RATE, DURATION = 100.0, 4.0
SI = RecordingOptions(gyr_unit="rad/s", acc_unit="m/s2")
HEADER = ["t_s", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz", "qw", "qx", "qy", "qz"]


def _angle_deg(a, b):
    return np.degrees(quat_angle(quat_multiply(quat_conj(a), b)))


def _rows(t, *, ref_every=1, earth="NED", gyr_scale=1.0, acc_scale=1.0):
    gyr, acc, mag = readings(t)
    q = attitude(t)
    q = enu_to_ned(q) if earth == "NED" else q
    rows = []
    for i in range(len(t)):
        ref = list(q[i]) if i % ref_every == 0 else [None] * 4
        rows.append([(t[i] - t[0]) * 1e-9, *(gyr[i] * gyr_scale), *(acc[i] * acc_scale),
                     *mag[i], *ref])
    return rows


def test_header_units_and_a_slower_reference(tmp_path):
    t = stamps(RATE, DURATION)
    path = write_csv(tmp_path / "board.csv", HEADER,
                     _rows(t, ref_every=4, gyr_scale=180 / np.pi, acc_scale=1 / 9.80665),
                     before=["MPU-9250 ready", "calibrating... done"])
    (trial,) = load_recordings("csv", path)  # deg/s and g: the defaults, as the live format's
    gyr, acc, mag = readings(t)
    np.testing.assert_allclose(trial.gyr, gyr, rtol=1e-12)
    np.testing.assert_allclose(trial.acc, acc, rtol=1e-12)
    np.testing.assert_allclose(trial.mag, mag, rtol=1e-12)  # µT
    assert trial.rate_hz == pytest.approx(RATE)
    p = trial.pairing
    assert p.reference_samples == 100 and p.exact == 100 and p.interpolated == 297
    assert p.outside == 3  # after the last reference row
    err = _angle_deg(trial.quat_ref_enu[trial.movement], attitude(t[trial.movement]))
    assert err.max() < 0.05  # slerped over 40 ms
    assert any("2 lines that do not fit the columns" in n and "the first: line 1" in n
               for n in trial.notes)  # the banner


def test_garbled_lines_are_counted_and_skipped(tmp_path):
    t = stamps(RATE, DURATION)
    path = write_csv(tmp_path / "g.csv", HEADER, _rows(t), garbled_every=50)
    (trial,) = load_recordings("csv", path, SI)
    assert len(trial) == len(t)
    assert any("8 lines that do not fit the columns" in n for n in trial.notes)
    np.testing.assert_allclose(trial.gyr, readings(t)[0], rtol=1e-12)


def test_columns_option_reference_in_enu_and_no_magnetometer(tmp_path):
    t = stamps(RATE, DURATION)
    rows = [[r[0] * 1000.0, *r[4:7], *r[1:4], 0.0, *r[10:]] for r in _rows(t, earth="ENU")]
    path = write_csv(tmp_path / "x.csv", None, rows, delimiter=";")
    opts = RecordingOptions(columns="t_ms,ax,ay,az,gx,gy,gz,_,qw,qx,qy,qz",
                            delimiter="semicolon", reference_earth="ENU", gyr_unit="rad/s",
                            acc_unit="m/s2")
    (trial,) = load_recordings("csv", path, opts)
    assert trial.mag is None and any("6D" in n for n in trial.notes)
    assert trial.pairing.exact == len(t)
    assert _angle_deg(trial.quat_ref_enu, attitude(t)).max() < 1e-6
    np.testing.assert_allclose(trial.timestamps_s, (t - t[0]) * 1e-9, atol=1e-9)
    # the same file read as if NED: another attitude (the option is used)
    (wrong,) = load_recordings("csv", path, RecordingOptions(**{**opts.__dict__,
                                                                "reference_earth": "NED"}))
    assert _angle_deg(wrong.quat_ref_enu, attitude(t)).min() > 10


def test_millis_wrap_and_no_time_column(tmp_path):
    """32-bit millis() wraps after 49.7 days: the time goes on."""
    t = stamps(RATE, DURATION)
    rows = _rows(t)
    start = 2**32 - 1500  # wraps 1.5 s in
    ms = [(start + round(r[0] * 1000)) % 2**32 for r in rows]
    path = write_csv(tmp_path / "w.csv", ["t_ms", *HEADER[1:]],
                     [[m, *r[1:]] for m, r in zip(ms, rows, strict=True)])
    (trial,) = load_recordings("csv", path, SI)
    assert len(trial) == len(t) and np.all(np.diff(trial.timestamps_s) > 0)
    np.testing.assert_allclose(trial.timestamps_s, (t - t[0]) * 1e-9, atol=1e-9)
    no_time = write_csv(tmp_path / "n.csv", HEADER[1:], [r[1:] for r in rows])
    with pytest.raises(DatasetError, match="no time column.*--csv-rate"):
        load_recordings("csv", no_time, SI)
    (trial,) = load_recordings("csv", no_time, RecordingOptions(**{**SI.__dict__,
                                                                   "rate_hz": RATE}))
    assert trial.rate_hz == pytest.approx(RATE) and trial.pairing.exact == len(t)


def test_a_board_reset_in_the_time_column_is_a_new_epoch_as_live(tmp_path):
    """millis() from 0 again halfway (the board reset while logging): the live format's
    device clock continues one period after the last time, so no sample is lost (the offline
    reader used to drop the second half as stamps that go back)."""
    t = stamps(RATE, DURATION)
    rows = _rows(t)
    half = len(rows) // 2
    ms = [round(r[0] * 1000) for r in rows]
    ms = ms[:half] + [m - ms[half] for m in ms[half:]]  # 0 again at the reset
    path = write_csv(tmp_path / "r.csv", ["t_ms", *HEADER[1:]],
                     [[m, *r[1:]] for m, r in zip(ms, rows, strict=True)])
    (trial,) = load_recordings("csv", path, SI)
    assert len(trial) == len(t)
    np.testing.assert_allclose(trial.timestamps_s, np.arange(len(t)) / RATE, atol=1e-9)
    assert any("went back 1 times (a board reset)" in n for n in trial.notes)


def test_the_live_column_map_with_reference_columns():
    """The live format's map (aliases, negation) and, for recordings only, qw,qx,qy,qz."""
    lay = parse_columns("t_s,gx,gy,gz,-ax,ay,-az,qw,qx,qy,qz", quaternion=True)
    assert lay.quat == (7, 8, 9, 10) and lay.time == (0, "t_s") and not lay.has_mag
    assert (4, "a", 0, -1.0) in lay.vectors
    with pytest.raises(ValueError, match="unknown column 'qw'"):
        parse_columns("gx,gy,gz,ax,ay,az,qw,qx,qy,qz")  # live: no reference columns
    with pytest.raises(ValueError, match="all four quaternion columns"):
        parse_columns("gx,gy,gz,ax,ay,az,qw,qx", quaternion=True)
    with pytest.raises(ValueError, match="unknown column '-qw'"):
        parse_columns("gx,gy,gz,ax,ay,az,-qw,qx,qy,qz", quaternion=True)
    assert header_columns(["time_ns", "GyroX", "gyro y", "gyr_z", "AccX", "acc y", "az",
                           "quat_w", "quat x", "q_y", "qz"], quaternion=True) == \
        ["t_ns", "gx", "gy", "gz", "ax", "ay", "az", "qw", "qx", "qy", "qz"]
    assert header_columns(["Initializing", "MPU6050"]) is None
    with pytest.raises(ValueError, match="unknown unit 'rpm'"):
        scales("rpm", "g", "uT")


def test_a_file_without_header_or_columns_is_refused(tmp_path):
    path = write_csv(tmp_path / "h.csv", None, [[1.0, 2.0, 3.0]] * 5)
    with pytest.raises(DatasetError, match="no --columns and no header line"):
        load_recordings("csv", path)
    with pytest.raises(DatasetError, match="--columns: unknown column 'a'"):
        load_recordings("csv", path, RecordingOptions(columns="a,b,c"))
