"""NEES against a recording's reference (``triax evaluate DIR --nees``): the reference read as
the truth gives the sim suite's figures on a sim recording, optical dropouts leave their seconds
out (never counted as consistent), and on BROAD the command reports every Kalman variant."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from triax.services.evaluate import consistency as C
from triax.services.evaluate import sim_suite as S

from triax.cli import main


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """The suite's first recording (hand-held, with its truth)."""
    return S.load_suite_with_truth(1, seed=0, directory=tmp_path_factory.mktemp("suite"))[0]


@pytest.mark.parametrize("variant", ["eskf", "ekf_dcm_ext"])
def test_the_reference_as_truth_gives_the_sim_suites_nees(sim, variant):
    """A sim recording's reference is its truth in ENU: read back into NED it gives the same
    tilt and heading NEES at the same seconds; without the true specific force, no a_e check."""
    exact = C.run_nees(variant, C.from_sim(sim))
    ref = C.run_nees(variant, C.from_reference(sim.trial))
    assert "ext_acc" not in ref and ("ext_acc" in exact) == (variant == "ekf_dcm_ext")
    common, i, j = np.intersect1d(exact["t_s"], ref["t_s"], return_indices=True)
    assert len(common) >= 20
    for check in ("tilt", "heading"):
        a, b = exact[check][i], ref[check][j]
        assert np.isfinite(a).all() and np.all(a > 0)
        np.testing.assert_allclose(b, a, rtol=1e-9, err_msg=check)


def test_dropouts_in_the_reference_are_left_out_not_scored(sim):
    """Where the reference is missing the NEES is NaN, the other seconds are unchanged."""
    q = sim.trial.quat_ref_enu.copy()
    n = len(q)
    q[n // 3: n // 2] = np.nan
    trial = dataclasses.replace(sim.trial, quat_ref_enu=q)
    full = C.run_nees("ekf_dcm", C.from_reference(sim.trial))
    cut = C.run_nees("ekf_dcm", C.from_reference(trial))
    gone = ~np.isfinite(cut["tilt"])
    k = (full["t_s"] * sim.trial.rate_hz).round().astype(int)
    np.testing.assert_array_equal(gone, (k >= n // 3) & (k < n // 2))
    np.testing.assert_array_equal(cut["tilt"][~gone], full["tilt"][~gone])


def test_a_second_most_recordings_miss_is_left_out_and_the_rest_keep_their_band():
    """χ²-distributed NEES (a consistent covariance) over 12 recordings, a third of them
    missing at random seconds: still consistent, each second against the band of the recordings
    it has; seconds that fewer than half have are not counted."""
    rng = np.random.default_rng(3)
    t = np.arange(80.0)
    runs = []
    for r in range(12):
        tilt, heading = rng.chisquare(2, 80), rng.chisquare(1, 80)
        miss = rng.random(80) < 1 / 3
        miss[70:] = r < 7  # the last ten seconds: 7 of 12 missing
        tilt[miss] = heading[miss] = np.nan
        runs.append({"t_s": t, "tilt": tilt, "heading": heading})
    by = {v.check: v for v in C.verdicts("eskf", runs)}
    assert all(v.consistent for v in by.values()), by
    assert all(v.grid <= 70 for v in by.values())
    # overconfident by 1.5: not consistent, with or without the gaps
    worse = [{**r, "tilt": 1.5 * r["tilt"], "heading": 1.5 * r["heading"]} for r in runs]
    assert not any(v.consistent for v in C.verdicts("eskf", worse))


def test_a_single_recording_has_a_verdict():
    t = np.arange(40.0)
    one = [{"t_s": t, "tilt": np.full(40, 2.0), "heading": np.full(40, 1.0)}]
    by = {v.check: v for v in C.verdicts("eskf", one)}
    assert by["tilt"].grid == 40 and by["tilt"].mean_anees == 2.0 and by["tilt"].consistent
    assert math.isclose(by["heading"].band[1], 5.02, abs_tol=0.01)


def test_evaluate_nees_on_broad_reports_the_kalman_variants(broad_dir, capsys):
    trials = "01_undisturbed_slow_rotation_A,28_disturbed_stationary_magnet_A"
    assert main(["evaluate", str(broad_dir), "--trials", trials, "--filters",
                 "eskf,ekf_dcm_ext,madgwick", "--nees", "--quiet"]) == 0
    out = capsys.readouterr().out
    text = out[out.index("NEES against the recordings' reference"):]
    rows = [line.split() for line in text.splitlines() if line.startswith("  e")]
    seen = {(r[0], r[1], r[2]) for r in rows}
    for v in ("eskf", "ekf_dcm_ext"):
        assert {(v, "all", "tilt"), (v, "all", "heading")} <= seen
    assert ("ekf_dcm_ext", "all", "acc_nis") in seen
    assert not any(r[2] == "ext_acc" for r in rows) and "madgwick" not in text
    assert main(["evaluate", str(broad_dir), "--trials", trials, "--nees-datasheet",
                 "--nees"]) == 2
    assert "--sim-suite" in capsys.readouterr().err
