"""Metrics on hand-made quaternions with known errors."""

from __future__ import annotations

import numpy as np
import pytest
from triax.services.evaluate.metrics import (
    METRIC_KEYS,
    RunningRmse,
    WindowSums,
    evaluate_quats,
    mean_metrics,
    sample_errors,
)

from triax.conventions import (
    enu_to_ned,
    euler_to_quat,
    ned_to_enu,
    quat_from_axis_angle,
    quat_multiply,
    quat_normalize,
)


def _refs(n=200, seed=0):
    return quat_normalize(np.random.default_rng(seed).standard_normal((n, 4)))


def _with_earth_error(q_ref, axis, deg):
    """q_est = q_err ⊗ q_ref with q_err a rotation in the ENU earth frame."""
    q_err = quat_from_axis_angle(axis, np.radians(deg))
    return quat_multiply(q_err, q_ref)


def test_pure_heading_error():
    ref = _refs()
    m = evaluate_quats(_with_earth_error(ref, [0, 0, 1], 10.0), ref)
    assert m["heading_rmse_deg"] == pytest.approx(10.0)
    assert m["inclination_rmse_deg"] == pytest.approx(0.0, abs=1e-6)
    assert m["total_rmse_deg"] == pytest.approx(10.0)
    assert m["samples"] == 200 and m["nan_outputs"] == 0
    assert tuple(m) == METRIC_KEYS


@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [1, 1, 0]])
def test_pure_tilt_error(axis):
    ref = _refs()
    m = evaluate_quats(_with_earth_error(ref, axis, 5.0), ref)
    assert m["inclination_rmse_deg"] == pytest.approx(5.0)
    assert m["heading_rmse_deg"] == pytest.approx(0.0, abs=1e-6)
    assert m["total_rmse_deg"] == pytest.approx(5.0)


def test_sign_and_body_error():
    ref = _refs()
    est = -_with_earth_error(ref, [0, 0, 1], 3.0)  # q and −q are one rotation
    assert evaluate_quats(est, ref)["heading_rmse_deg"] == pytest.approx(3.0)
    # a 4° error in the *body* frame of a level, north-facing body: a tilt error of 4°
    level = np.tile([1.0, 0, 0, 0], (10, 1))
    est = quat_multiply(level, quat_from_axis_angle([1, 0, 0], np.radians(4.0)))
    assert evaluate_quats(est, level)["inclination_rmse_deg"] == pytest.approx(4.0)


def test_rmse_over_movement_and_nan():
    ref = _refs(100)
    err_deg = np.where(np.arange(100) < 50, 2.0, 6.0)
    est = np.array([_with_earth_error(r, [0, 0, 1], d) for r, d in zip(ref, err_deg, strict=True)])
    assert evaluate_quats(est, ref)["heading_rmse_deg"] == pytest.approx(np.sqrt(20.0))
    movement = np.arange(100) < 50
    m = evaluate_quats(est, ref, movement)
    assert m["heading_rmse_deg"] == pytest.approx(2.0) and m["samples"] == 50
    est[3] = np.nan  # inside movement: counted and excluded
    est[70] = np.nan  # outside movement: counted
    ref2 = ref.copy()
    ref2[4] = np.nan  # reference gap: excluded, not counted as an output NaN
    m = evaluate_quats(est, ref2, movement)
    assert m["nan_outputs"] == 2 and m["samples"] == 48
    assert m["heading_rmse_deg"] == pytest.approx(2.0)


def test_euler_errors_ned():
    ref_ned = euler_to_quat(np.radians([[10.0, 20.0, 30.0]] * 5))
    est_ned = euler_to_quat(np.radians([[13.0, 18.0, 37.0]] * 5))
    m = evaluate_quats(ned_to_enu(est_ned), ned_to_enu(ref_ned))
    assert m["roll_rmse_deg"] == pytest.approx(3.0)
    assert m["pitch_rmse_deg"] == pytest.approx(2.0)
    assert m["yaw_rmse_deg"] == pytest.approx(7.0)
    np.testing.assert_allclose(np.abs(enu_to_ned(ned_to_enu(est_ned))), np.abs(est_ned), atol=1e-12)


def test_wrap_rule():
    # yaw 179° vs −179°: the raw difference is 358°; wrapped it is −2°, the thesis's rule gives 0
    ref = ned_to_enu(euler_to_quat(np.radians([[0.0, 0.0, -179.0]])))
    est = ned_to_enu(euler_to_quat(np.radians([[0.0, 0.0, 179.0]])))
    assert evaluate_quats(est, ref, wrap_rule="wrap")["yaw_rmse_deg"] == pytest.approx(2.0)
    assert evaluate_quats(est, ref, wrap_rule="zero")["yaw_rmse_deg"] == pytest.approx(0.0)
    # no wrap involved: both rules agree
    ref = ned_to_enu(euler_to_quat(np.radians([[0.0, 0.0, 170.0]])))
    est = ned_to_enu(euler_to_quat(np.radians([[0.0, 0.0, 175.0]])))
    for rule in ("wrap", "zero"):
        assert evaluate_quats(est, ref, wrap_rule=rule)["yaw_rmse_deg"] == pytest.approx(5.0)
    with pytest.raises(ValueError, match="wrap_rule"):
        evaluate_quats(est, ref, wrap_rule="clip")


def test_running_equals_batch():
    rng = np.random.default_rng(3)
    ref = _refs(500, seed=4)
    est = quat_multiply(quat_normalize(np.array([1, 0, 0, 0]) + 0.05 * rng.standard_normal(
        (500, 4))), ref)
    movement = rng.random(500) < 0.7
    batch = evaluate_quats(est, ref, movement)
    run = RunningRmse()
    for i in range(500):
        e = sample_errors(est[i : i + 1], ref[i : i + 1])
        run.update(e, mask=movement[i : i + 1])
    for k in METRIC_KEYS:
        assert run.result()[k] == pytest.approx(batch[k], rel=1e-9)


def test_mean_metrics():
    a = dict.fromkeys(METRIC_KEYS, 1.0) | {"samples": 10, "nan_outputs": 0}
    b = dict.fromkeys(METRIC_KEYS, 3.0) | {"samples": 5, "nan_outputs": 2}
    m = mean_metrics([a, b])
    assert m["total_rmse_deg"] == 2.0 and m["samples"] == 15 and m["nan_outputs"] == 2


def _brute_window(t, rows, newest, window_ns):
    keep = (t > newest - window_ns) & (t <= newest)
    return int(keep.sum()), rows[keep].sum(axis=0)


def test_window_sums_equal_a_brute_force_window_in_any_chunking_and_order():
    rng = np.random.default_rng(3)
    n = 3000
    t = np.sort(rng.integers(0, 60_000_000_000, n))  # 60 s of device time, irregular
    rows = rng.random((n, 3))
    cuts = np.sort(rng.choice(np.arange(1, n), 40, replace=False))
    chunks = list(zip(np.split(t, cuts), np.split(rows, cuts), strict=True))
    order = list(range(len(chunks)))
    order[10], order[11] = order[11], order[10]  # one chunk out of time order
    w = WindowSums(2.5, 3)
    seen_t, seen_r = [], []
    for i in order:
        ct, cr = chunks[i]
        w.add(ct, cr)
        seen_t.append(ct)
        seen_r.append(cr)
        newest = int(max(x.max() for x in seen_t))
        w.prune(newest)
        n_w, s_w = w.sums(newest)
        n_b, s_b = _brute_window(np.concatenate(seen_t), np.concatenate(seen_r), newest,
                                 2_500_000_000)
        assert n_w == n_b
        np.testing.assert_allclose(s_w, s_b, rtol=1e-12, atol=1e-12)
    # a newest time from another stream (later than all of this one's rows) empties it
    later = int(t.max()) + 3_000_000_000
    w.prune(later)
    assert w.sums(later)[0] == 0 and w.rows_kept() == 0


def test_window_sums_memory_is_the_window_and_one_chunk():
    w = WindowSums(1.0, 1)
    step = 10_000_000  # 100 Hz, chunks of 25 rows
    for k in range(400):
        t = (k * 25 + np.arange(25)) * step
        w.add(t, np.ones((25, 1)))
        w.prune(int(t[-1]))
        assert w.rows_kept() <= 100 + 25
    assert w.sums(int(t[-1]))[0] == 100
    w.clear()
    assert w.rows_kept() == 0 and w.sums(int(t[-1]))[0] == 0
