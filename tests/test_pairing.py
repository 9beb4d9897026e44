"""Pairing a reference with the IMU samples by time: slerp within the tolerance, counted
otherwise; and the stream builder every recording reader ends in (stamp order, magnetometer
hold)."""

from __future__ import annotations

import numpy as np
import pytest

from triax.conventions import quat_angle, quat_conj, quat_from_axis_angle, quat_multiply
from triax.datasets import DatasetError
from triax.pairing import default_tolerance_s, increasing, pair_reference, slerp
from triax.readers.streams import build_trial

AXIS = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
RATE_RAD_S = 2.0  # a constant-rate rotation about a fixed axis: slerp is exact on it


def _spin(t_ns) -> np.ndarray:
    t = np.asarray(t_ns, dtype=float) * 1e-9
    return quat_from_axis_angle(np.tile(AXIS, (t.shape[0], 1)), RATE_RAD_S * t)


def _angle_deg(a, b) -> np.ndarray:
    return np.degrees(quat_angle(quat_multiply(quat_conj(a), b)))


def test_a_slower_offset_reference_is_slerped_to_each_imu_stamp():
    """100 Hz reference, 2000/7 Hz IMU shifted by half an IMU sample: every IMU sample inside
    the reference's span gets the rotation at its own time."""
    t_imu = np.rint(1_750_000 + np.arange(2000) * 3_500_000.0).astype(np.int64)
    t_ref = np.arange(0, 7_100_000_000, 10_000_000, dtype=np.int64)
    q, p = pair_reference(t_imu, t_ref, _spin(t_ref))
    assert p.tolerance_s == pytest.approx(0.015)
    assert p.reference_samples == t_ref.shape[0]
    assert p.interpolated + p.exact == 2000 and p.gaps == p.outside == 0
    assert p.exact == int(np.isin(t_imu, t_ref).sum())
    assert _angle_deg(q, _spin(t_imu)).max() < 1e-9
    assert "2000 of 2000 IMU samples paired" in p.describe()


def test_samples_without_a_reference_within_tolerance_are_counted_not_scored():
    t_ref = np.r_[np.arange(0, 100), np.arange(150, 200)].astype(np.int64) * 10_000_000  # 0.5 s gap
    t_imu = np.arange(-5, 205).astype(np.int64) * 10_000_000 + 5_000_000
    q, p = pair_reference(t_imu, t_ref, _spin(t_ref), tolerance_s=0.012)
    nan = ~np.isfinite(q).all(axis=1)
    before, after = t_imu < t_ref[0], t_imu > t_ref[-1]
    in_gap = (t_imu > t_ref[99]) & (t_imu < t_ref[100])
    assert p.outside == int((before | after).sum()) == 5 + 6
    assert p.gaps == int(in_gap.sum()) == 51
    np.testing.assert_array_equal(nan, before | after | in_gap)
    assert p.paired == 210 - 62 == int((~nan).sum())
    assert "62 not scored (51 with no reference within ±12 ms, 11 outside" in p.describe()
    # tolerance 0: only a sample at a reference stamp is paired
    q0, p0 = pair_reference(t_ref[:10], t_ref, _spin(t_ref), tolerance_s=0.0)
    assert p0.exact == 10 and np.isfinite(q0).all()
    assert pair_reference(t_imu, t_ref, _spin(t_ref), tolerance_s=0.0)[1].paired == 0


def test_slerp_takes_the_shorter_arc_and_ends_exactly():
    a = quat_from_axis_angle(np.array([[0, 0, 1.0]]), np.array([0.1]))
    b = -quat_from_axis_angle(np.array([[0, 0, 1.0]]), np.array([0.5]))  # same rotation, w < 0
    mid = slerp(a, b, np.array([0.5]))
    assert _angle_deg(mid, quat_from_axis_angle(np.array([[0, 0, 1.0]]), np.array([0.3])))[0] \
        < 1e-12
    assert _angle_deg(slerp(a, b, np.array([0.0])), a)[0] < 1e-12
    assert _angle_deg(slerp(a, a, np.array([0.7])), a)[0] < 1e-12  # no rotation between


def test_stamp_order_is_required_and_the_filter_mask_says_which():
    with pytest.raises(ValueError, match="reference stamps must be increasing"):
        pair_reference([0, 1], [5, 3], _spin([5, 3]))
    np.testing.assert_array_equal(increasing([1, 2, 2, 5, 3, 6, 6, 7]),
                                  [1, 1, 0, 1, 0, 1, 0, 1])
    assert default_tolerance_s([0, 10_000_000, 20_000_000]) == pytest.approx(0.015)
    assert default_tolerance_s([5]) == 0.0


def _imu(n, dt_ns=5_000_000):
    t = np.arange(n, dtype=np.int64) * dt_ns
    return t, np.zeros((n, 3)), np.tile([0.0, 0.0, 9.81], (n, 1))


def test_build_trial_skips_and_counts_stamps_that_go_back():
    t, gyr, acc = _imu(100)
    t[40] = t[39]  # repeated
    t[70] = t[60]  # back
    gyr[:, 0] = np.arange(100)
    trial = build_trial("x", t_imu_ns=t, gyr=gyr, acc=acc)
    assert len(trial) == 98 and np.all(np.diff(trial.timestamps_s) > 0)
    assert 40 not in trial.gyr[:, 0] and 70 not in trial.gyr[:, 0]
    assert any("IMU: 2 samples with a stamp not later than the one before skipped (the first "
               "at sample 40)" in n for n in trial.notes)
    assert trial.rate_hz == pytest.approx(200.0)
    assert trial.pairing is None and not trial.movement.any()  # no reference: nothing scored
    t[10:] = 0  # mostly not a clock (unset header stamps)
    with pytest.raises(DatasetError, match="not a clock.*--stamps receive"):
        build_trial("x", t_imu_ns=t, gyr=gyr, acc=acc, stamp_hint=" (try --stamps receive)")


def test_build_trial_holds_the_magnetometer_and_pairs_the_reference():
    t, gyr, acc = _imu(100)
    t_mag = t[::4] + 1  # 50 Hz, 1 ns after the IMU samples
    mag = np.arange(1, t_mag.shape[0] + 1, dtype=float)[:, None] * np.ones(3)  # never all 0
    t_ref = t[::2] + 2_500_000
    trial = build_trial("x", t_imu_ns=t, gyr=gyr, acc=acc, mag=mag, t_mag_ns=t_mag,
                        t_ref_ns=t_ref, q_ref_enu=_spin(t_ref))
    # the latest magnetometer sample at or before each IMU stamp; the first before it: held
    want = 1 + np.r_[0, np.floor((np.arange(1, 100) - 1) / 4)]
    np.testing.assert_array_equal(trial.mag[:, 0], want)
    assert any("the 1 IMU samples before its first sample take that one" in n
               for n in trial.notes)
    assert trial.pairing.paired == 98 and trial.movement.sum() == 98
    assert not trial.movement[0] and not trial.movement[-1]
    assert _angle_deg(trial.quat_ref_enu[trial.movement], _spin(t[trial.movement])).max() < 1e-9
