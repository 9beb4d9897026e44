"""One BROAD trial converted to each recording format — a ROS 2 bag (rosbags, both storages), an
EuRoC folder and a CSV file (the csv module) — scores what the trial itself scores.

BROAD's reference is body→ENU with body = the sensor's axes. The bag carries it as ROS would:
the sensor axes taken as our FRD body and put in FLU (``ros_vector_to_frd``), the reference as
FLU body → ENU (``quat_to_ros``); the reader turns both back (``ros_vector_to_frd``,
``ros_quat_to_enu``), so the conventions' mapping is exercised both ways. The movement mask
travels as the presence of reference samples, as ``triax import broad`` writes it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from recording_fixtures import (
    imu_msg,
    mag_msg,
    reference_msgs,
    typestore,
    write_bag,
    write_csv,
    write_euroc,
)
from triax.services.evaluate.offline import evaluate

from triax.conventions import enu_to_ned, quat_to_ros, ros_vector_to_frd
from triax.datasets import load_broad
from triax.pairing import pair_reference
from triax.readers import RecordingOptions, load_recordings

pytestmark = [pytest.mark.data, pytest.mark.slow]

TRIAL = "15_undisturbed_fast_translation_A"  # fast, with reference dropouts in its movement
FILTERS = ["madgwick", "eskf", "vqf"]
T0_NS = 1_600_000_000_000_000_000
SAME_DEG = 0.05  # the bound for a converted trial
SLOW_REFERENCE_DEG = 0.02  # a 100 Hz reference half an IMU sample off (measured ≤ 0.006°)
METRICS = ("total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg")


@pytest.fixture(scope="module")
def trial(broad_dir):
    t = load_broad(broad_dir / f"{TRIAL}.hdf5")
    t_ns = T0_NS + np.rint(np.arange(len(t)) * (1e9 / t.rate_hz)).astype(np.int64)
    ref = t.movement & np.isfinite(t.quat_ref_enu).all(axis=1)
    return t, t_ns, ref


@pytest.fixture(scope="module")
def scores(trial):
    t = trial[0]
    return {"9D": evaluate([t], FILTERS, log=None)["trials"][t.name],
            "6D": evaluate([dataclasses.replace(t, mag=None)], FILTERS,
                           log=None)["trials"][t.name]}


def _same(got: dict, want: dict, bound: float) -> dict:
    diffs = {f: max(abs(got[f][k] - want[f][k]) for k in METRICS) for f in FILTERS}
    assert max(diffs.values()) < bound, (diffs, got, want)
    return diffs


def _bag(path, trial, storage, ref_t_ns, ref_q_enu, ref_type):
    t, t_ns, _ = trial
    ts = typestore()
    gyr, acc = ros_vector_to_frd(t.gyr), ros_vector_to_frd(t.acc)
    mag_t = ros_vector_to_frd(t.mag) * 1e-6
    q_ros = quat_to_ros(ref_q_enu, earth="ENU")
    return write_bag(path, {
        "/imu/data": ("sensor_msgs/msg/Imu", [(int(s), imu_msg(ts, s, g, a)) for s, g, a in
                                               zip(t_ns, gyr, acc, strict=True)]),
        "/imu/mag": ("sensor_msgs/msg/MagneticField", [(int(s), mag_msg(ts, s, m)) for s, m in
                                                       zip(t_ns, mag_t, strict=True)]),
        "/vicon/imu": ({"pose": "geometry_msgs/msg/PoseStamped",
                        "tf": "tf2_msgs/msg/TFMessage"}[ref_type],
                       [(int(s), reference_msgs(ts, ref_type, s, q)) for s, q in
                        zip(ref_t_ns, q_ros, strict=True)]),
    }, storage)


def _bag_options(**kw):
    return RecordingOptions(imu_topic="/imu/data", mag_topic="/imu/mag",
                            reference_topic="/vicon/imu", **kw)


def _score(trials):
    (t,) = trials
    return t, evaluate([t], FILTERS, log=None)["trials"][t.name]


def test_rosbag2_scores_what_the_trial_scores(tmp_path, trial, scores, capsys):
    t, t_ns, ref = trial
    bag = _bag(tmp_path / "b", trial, "sqlite3", t_ns[ref], t.quat_ref_enu[ref], "pose")
    got, res = _score(load_recordings("rosbag2", bag, _bag_options()))
    np.testing.assert_array_equal(got.gyr, t.gyr)  # the FRD ↔ FLU flip is exact
    np.testing.assert_allclose(got.mag, t.mag, rtol=1e-12)
    assert got.pairing.exact == int(ref.sum())
    diffs = _same(res, scores["9D"], SAME_DEG)
    with capsys.disabled():
        print(f"\nrosbag2 (sqlite3) vs {TRIAL}: max |Δ| {max(diffs.values()):.2g}° over "
              f"{', '.join(FILTERS)}; scored {res['madgwick']['samples']} vs "
              f"{scores['9D']['madgwick']['samples']} samples")


def test_a_slower_offset_reference_scores_within_its_tolerance(tmp_path, trial, scores, capsys):
    """The reference as a 100 Hz motion-capture system half an IMU sample (1.75 ms) late would
    have given it: BROAD's reference at those times (slerped between its own samples), in an
    mcap bag as TF messages; the trial paired back to the 285.7 Hz IMU stamps."""
    t, t_ns, ref = trial
    t_ref = np.arange(t_ns[0] + 1_750_000, t_ns[-1], 10_000_000)
    q_at, _ = pair_reference(t_ref, t_ns[ref], t.quat_ref_enu[ref], tolerance_s=0.0036)
    ok = np.isfinite(q_at).all(axis=1)
    bag = _bag(tmp_path / "b", trial, "mcap", t_ref[ok], q_at[ok], "tf")
    got, res = _score(load_recordings("rosbag2", bag, _bag_options(reference_frame="imu_link")))
    assert got.pairing.tolerance_s == pytest.approx(0.015) and got.pairing.exact == 0
    diffs = _same(res, scores["9D"], SLOW_REFERENCE_DEG)
    with capsys.disabled():
        print(f"\n100 Hz reference, 1.75 ms late (mcap, TF) vs full rate: max |Δ| "
              f"{max(diffs.values()):.2g}° (bound {SLOW_REFERENCE_DEG}°); "
              f"{got.pairing.describe()}")


def test_euroc_scores_what_the_trial_scores_6d(tmp_path, trial, scores):
    t, t_ns, ref = trial
    root = write_euroc(tmp_path / "seq", t_ns, t.gyr, t.acc, t_ref_ns=t_ns[ref],
                       q_ref_wxyz=t.quat_ref_enu[ref])
    got, res = _score(load_recordings("euroc", root))
    assert got.mag is None
    _same(res, scores["6D"], SAME_DEG)


def test_csv_scores_what_the_trial_scores(tmp_path, trial, scores):
    """Units of a board (deg/s, g, gauss), the reference in NED, blank where there is none."""
    t, t_ns, ref = trial
    q_ned = enu_to_ned(t.quat_ref_enu)
    rows = [[(t_ns[i] - T0_NS) * 1e-9, *np.degrees(t.gyr[i]), *(t.acc[i] / 9.80665),
             *(t.mag[i] * 0.01), *(q_ned[i] if ref[i] else [None] * 4)] for i in range(len(t))]
    path = write_csv(tmp_path / f"{TRIAL}.csv", ["t_s", "gx", "gy", "gz", "ax", "ay", "az",
                                                 "mx", "my", "mz", "qw", "qx", "qy", "qz"], rows,
                     garbled_every=5000)
    got, res = _score(load_recordings("csv", path, RecordingOptions(
        gyr_unit="deg/s", acc_unit="g", mag_unit="gauss")))
    assert len(got) == len(t) and any("10 lines that do not fit" in n for n in got.notes)
    _same(res, scores["9D"], SAME_DEG)
    # the claim against the reference (triax evaluate FILE --nees): the trial's where the file
    # has a reference (its movement samples)
    from triax.services.evaluate import consistency as C

    mine, theirs = (C.run_nees("ekf_dcm", C.from_reference(x)) for x in (got, t))
    for check in ("tilt", "heading"):
        a, b = mine[check], theirs[check]
        have = np.isfinite(a)
        assert have.sum() > 100 and np.isfinite(b[have]).all()
        np.testing.assert_allclose(a[have], b[have], rtol=1e-3, err_msg=check)
