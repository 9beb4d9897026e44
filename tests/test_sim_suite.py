"""The sim suite: reproducible from its seed, every error model and profile in turn, the trial
objects BROAD's loader gives, the motion profiles' truth self-consistent."""

from __future__ import annotations

import math

import numpy as np
import pytest
from triax.services.evaluate import sim_suite as S
from triax.services.evaluate.offline import evaluate
from triax.services.ingest.sim import ERROR_MODELS, ErrorModel
from triax.services.ingest.sim_motion import (
    MAG_DISTURBANCES,
    PROFILES,
    Warp,
    draw_disturbances,
    simulate_motion,
)

from triax.conventions import quat_angle, quat_conj, quat_from_rotvec, quat_multiply
from triax.datasets import Trial, family_of


def test_entries_cover_every_combination_and_depend_on_the_seed():
    es = S.entries(64, seed=0)
    combos = {(e.errors, e.profile, e.mag) for e in es}
    assert len(combos) == len(ERROR_MODELS) * len(PROFILES) * len(MAG_DISTURBANCES) == 64
    assert all(100 <= e.rate_hz <= 1000 and 60 <= e.duration_s <= 120 for e in es)
    assert S.entries(64, seed=0) == es
    other = S.entries(64, seed=1)
    assert [e.rate_hz for e in other] != [e.rate_hz for e in es]
    assert [(e.errors, e.profile) for e in other] == [(e.errors, e.profile) for e in es]


def test_a_suite_is_reproducible_from_its_seed(tmp_path):
    """The same (seed, index) gives the same recording, simulated afresh or read from the
    cache; another seed another one."""
    e = S.entries(2, seed=3)[1]
    a = S.load_entry(e, tmp_path / "a")
    b = S.load_entry(e, tmp_path / "b")  # simulated again, elsewhere
    files = list((tmp_path / "a").iterdir())
    assert len(files) == 1
    c = S.load_entry(e, tmp_path / "a")  # from the cache
    for k in ("gyr", "acc", "mag", "quat_true_ned", "moving", "acc_true"):
        np.testing.assert_array_equal(a[k], b[k])
        np.testing.assert_array_equal(a[k], c[k])
    f = S.entries(2, seed=4)[1]
    d = S.load_entry(f, tmp_path / "a")
    assert d["gyr"].shape != a["gyr"].shape or not np.array_equal(d["gyr"], a["gyr"])


def test_suite_trials_are_trials_with_groups_and_family(tmp_path):
    sims = S.load_suite_with_truth(2, seed=0, directory=tmp_path)
    for s in sims:
        t = s.trial
        assert isinstance(t, Trial)
        n = len(t)
        assert t.gyr.shape == t.acc.shape == t.mag.shape == (n, 3)
        assert t.quat_ref_enu.shape == (n, 4) and t.movement.shape == (n,)
        assert not t.movement[: int(S.REST_S * t.rate_hz)].any()  # the rest is not scored
        assert 0.5 < t.movement.mean() < 1.0
        assert f"errors:{s.entry.errors}" in t.groups and f"motion:{s.entry.profile}" in t.groups
        assert family_of(t) == s.entry.profile
    # per-group tables work on them as on BROAD's
    res = evaluate([s.trial for s in sims], ["madgwick"], log=None)
    assert {"all_trials", "errors:industrial", "errors:consumer"} <= set(res["groups"])


@pytest.mark.parametrize("profile", PROFILES)
def test_the_error_free_gyro_integrates_to_the_true_attitude(profile):
    """The gyro reads the mean rate over each interval: integrating the error-free rates
    reproduces the truth (to rounding), whatever the profile, its taps and jolts."""
    dist = draw_disturbances(5, 30.0, 3.0, mag="none", taps=True)
    r = simulate_motion(profile, 200.0, 30.0, 5, errors=ErrorModel.none(), disturbances=dist,
                        mag_delay_s=0.0)
    q = r.quat_true_ned[0].copy()
    for k in range(1, len(r)):
        q = quat_multiply(q, quat_from_rotvec(r.gyr_true[k] / r.rate_hz))
    assert np.rad2deg(quat_angle(quat_multiply(quat_conj(q), r.quat_true_ned[-1]))) < 1e-6


@pytest.mark.parametrize("profile", PROFILES)
def test_every_profile_stands_still_in_its_initial_rest(profile):
    """The rest the filters calibrate their gyro bias on is a rest: no rotation before the
    motion starts (a parked car's road slope changed with time, 0.2–0.4 °/s, taken for bias)."""
    r = simulate_motion(profile, 200.0, 30.0, 7, errors=ErrorModel.none(), mag_delay_s=0.0)
    still = r.t_s < S.REST_S - 0.3  # (a vehicle's first acceleration is smoothed over 0.5 s)
    assert np.abs(r.gyr_true[still]).max() < 1e-5


def test_error_model_terms_show_in_the_outputs():
    """Scale factor and temperature drift: what the suite's models add is there."""
    em = ErrorModel.none()
    warm = ERROR_MODELS["warming"]
    r0 = simulate_motion("turntable", 100.0, 40.0, 2, errors=em, mag_delay_s=0.0)
    r1 = simulate_motion("turntable", 100.0, 40.0, 2, errors=warm, mag_delay_s=0.0)
    np.testing.assert_array_equal(r0.gyr, r0.gyr_true)
    g = r1.extra["gyro_matrix"]
    assert np.abs(np.diag(g) - 1).max() > 1e-4 and np.abs(g - np.diag(np.diag(g))).max() > 1e-5
    drift = r1.gyro_bias[-1] - r1.gyro_bias[0]
    assert np.abs(drift).max() > np.deg2rad(0.01)  # warming: the bias moves with temperature


def test_warp_holds_still_in_breaks():
    w = Warp(((3.0, 10.0), (20.0, 30.0)))
    t = np.linspace(0, 35, 35001)
    tau, rate = w(t), w.rate(t)
    np.testing.assert_allclose(np.gradient(tau, t), rate, atol=1e-5)
    assert np.all(rate[(t < 3) | ((t > 10) & (t < 20)) | (t > 30)] == 0)
    assert np.ptp(tau[(t > 10) & (t < 20)]) == 0


def test_evaluate_nees_on_a_one_recording_suite(tmp_path, monkeypatch, capsys):
    """``triax evaluate --sim-suite 1 --nees``: the consistency table, with the accelerometer's
    NIS for the DCM cascades, in the report and the JSON; --nees-datasheet without the suite
    is refused (the chips are the suite's)."""
    import json

    from triax.cli import main

    monkeypatch.setenv("TRIAX_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "r.json"
    assert main(["evaluate", "--sim-suite", "1", "--filters", "ekf_dcm,madgwick", "--nees",
                 "--quiet", "--json", str(out)]) == 0
    assert "NEES on the sim suite" in capsys.readouterr().out
    cons = json.loads(out.read_text())["consistency"]
    assert set(cons) == {"ekf_dcm"}
    assert {c["check"] for c in cons["ekf_dcm"]["all"]} == {"tilt", "heading", "acc_nis"}
    # the groups of the accuracy tables, each with the one recording
    (e,) = S.entries(1)
    assert set(cons["ekf_dcm"]) == {"all", *e.groups()[1:]}
    assert {g.split(":")[0] for g in cons["ekf_dcm"] if g != "all"} >= {"errors", "motion", "mag"}
    (only,) = {w[0] for c in cons["ekf_dcm"]["all"] for w in c["worst"]}
    assert only.startswith("sim000_")  # the one recording, named as the most overconfident
    assert main(["evaluate", str(tmp_path), "--nees", "--nees-datasheet"]) == 2
    assert "--nees-datasheet needs --nees and --sim-suite" in capsys.readouterr().err
    # the chip's error budget: ekf_dcm's claim (no budget by default) changes — the chip's
    # errors added, its noise taken at the chip's densities, far below the tuned variances,
    # so here the tilt's claim narrows (its NEES rises); the NIS (the filter's own S) stays
    out2 = tmp_path / "r2.json"
    assert main(["evaluate", "--sim-suite", "1", "--filters", "ekf_dcm", "--nees",
                 "--nees-datasheet", "--quiet", "--json", str(out2)]) == 0
    with_ds = {c["check"]: c["mean_anees"]
               for c in json.loads(out2.read_text())["consistency"]["ekf_dcm"]["all"]}
    without = {c["check"]: c["mean_anees"] for c in cons["ekf_dcm"]["all"]}
    assert with_ds["tilt"] > without["tilt"] and with_ds["heading"] != without["heading"]
    assert with_ds["acc_nis"] == without["acc_nis"]
    capsys.readouterr()
    assert main(["evaluate", "--sim-suite", "1", "--nees-datasheet"]) == 2
    assert "--nees-datasheet needs --nees" in capsys.readouterr().err


def test_the_datasheet_budget_follows_the_chips_error_model():
    """Every budget field of the DCM cascades, each from its terms: the warming chip's gyro bias
    is the consumer chip's with its temperature drift added; the badly calibrated magnetometer's
    error and delay are the largest; the industrial chip's figures are the smallest but its
    noise."""
    from triax.services.estimate import error_budget
    from triax.services.estimate.variants.ekf_dcm_ext import DcmExtParams
    from triax.services.evaluate.sim_suite import datasheet_budget
    from triax.services.ingest.sim import ERROR_MODELS

    b = {m: datasheet_budget(m, 90.0, "handheld") for m in ERROR_MODELS}
    assert set(b["consumer"]) == set(error_budget.fields_of(DcmExtParams)) - {
        "budget_mag_err_angle_rad", "budget_mag_noise_gauss"}
    assert b["warming"]["budget_gyro_bias_rad_s"] > 2 * b["consumer"]["budget_gyro_bias_rad_s"]
    assert b["warming"]["budget_gyro_scale"] == b["consumer"]["budget_gyro_scale"]
    noise = ("budget_gyro_noise_rad_s_rthz", "budget_acc_noise_g_rthz")
    platform = {"budget_platform_acc_g", "budget_platform_acc_tau_s", "budget_ext_acc_hz"}
    for f in set(b["consumer"]) - set(noise) - set(error_budget.MOTION) - platform:
        assert b["industrial"][f] < b["consumer"][f], f
    # the noise densities are the chips' own (the ADIS-like industrial one is the noisier); the
    # motion a rigid body's, whatever the chip
    for m, em in ERROR_MODELS.items():
        assert b[m][noise[0]] == pytest.approx(math.radians(em.gyro_noise_dps_rthz))
        assert b[m][noise[1]] == pytest.approx(1e-3 * em.accel_noise_mg_rthz)
        assert b[m]["budget_ang_acc_psd"] == 0.0
        assert b[m]["budget_ext_acc_g"] == S.PLATFORM_MOTION["handheld"][0]
        assert b[m]["budget_platform_acc_g"] == 0.0  # a hand: no sustained acceleration
    # a car's acceleration returns to rest far more slowly than a hand's, and lasts
    car = datasheet_budget("consumer", 90.0, "vehicle")
    assert car["budget_ext_acc_hz"] < 0.5 * b["consumer"]["budget_ext_acc_hz"]
    assert car["budget_platform_acc_g"] == 0.1 and car["budget_platform_acc_tau_s"] == 4.0
    platform = {"budget_ext_acc_g", "budget_ext_acc_hz", "budget_platform_acc_g",
                "budget_platform_acc_tau_s"}
    # ekf_dcm_ext takes the zero-DC model for the whole acceleration, ekf_dcm the sustained part
    from triax.services.estimate.variants.ekf_dcm import DcmParams

    ext = S.for_variant(car, error_budget.fields_of(DcmExtParams))
    dcm = S.for_variant(car, error_budget.fields_of(DcmParams))
    assert "budget_ext_acc_g" in ext and "budget_platform_acc_g" not in ext
    assert dcm["budget_platform_acc_g"] == 0.1 and "budget_ext_acc_g" not in dcm
    assert {k: v for k, v in car.items() if k not in platform} == {
        k: v for k, v in b["consumer"].items() if k not in platform}
    assert max(b, key=lambda m: b[m]["budget_mag_err"]) == "distorted_mag"
    assert max(b, key=lambda m: b[m]["budget_mag_delay_s"]) == "distorted_mag"
    # the consumer's zero-g offset of 30 mg dominates its accelerometer term
    assert b["consumer"]["budget_acc_bias_g"] == pytest.approx(0.0336, abs=5e-4)
    # a longer recording: the random walks have longer to grow
    assert (datasheet_budget("industrial", 120.0, "handheld")["budget_gyro_bias_rad_s"]
            > b["industrial"]["budget_gyro_bias_rad_s"])


def test_verdicts_name_the_recordings_a_pooled_mean_hides():
    """Two recordings, one overconfident (NEES 4 n) and one pessimistic (n / 4): the pooled
    mean may look near n, each recording's own NEES / n does not, and the worst is named."""
    from triax.services.evaluate.consistency import verdicts

    t = np.arange(30.0)
    runs = [{"t_s": t, "tilt": np.full(30, 8.0), "heading": np.full(30, 4.0)},
            {"t_s": t, "tilt": np.full(30, 0.5), "heading": np.full(30, 0.25)}]
    by = {v.check: v for v in verdicts("eskf", runs, ["over", "under"], worst=1)}
    tilt = by["tilt"]
    assert tilt.mean_anees == pytest.approx(4.25)
    lo, mid, hi = tilt.per_recording
    assert mid == pytest.approx(2.125) and lo < 0.7 and hi > 3.5
    assert tilt.worst == (("over", 4.0),)
    assert by["heading"].worst == (("over", 4.0),)


def test_verdicts_judge_every_second_at_least_half_the_recordings_reach():
    """Recordings of different lengths: a second is judged while at least half of them last,
    with the band of those present, not only up to the shortest one's end — an error late in
    a long recording is seen (it was not while the grid stopped at the shortest)."""
    from triax.services.evaluate.consistency import band, verdicts

    def run(n, late=None):
        tilt = np.full(n, 2.0)
        if late is not None:
            tilt[late:] = 200.0  # overconfident after `late` s
        return {"t_s": np.arange(float(n)), "tilt": tilt, "heading": np.full(n, 1.0)}

    # four recordings of 20, 30, 40, 40 s: 0–29 s have ≥ 2 of them, 30–39 s two as well
    runs = [run(20), run(30), run(40, late=30), run(40)]
    tilt = next(v for v in verdicts("eskf", runs) if v.check == "tilt")
    assert tilt.grid == 40
    assert tilt.mean_anees == pytest.approx((30 * 2.0 + 10 * (200.0 + 2.0) / 2) / 40)
    assert not tilt.consistent and tilt.worst[0][1] > 10
    # where fewer than half remain the seconds are left out: 20 and 60 s of four
    short = [run(20), run(20), run(20), run(60, late=30)]
    tilt = next(v for v in verdicts("eskf", short) if v.check == "tilt")
    assert tilt.grid == 20 and tilt.mean_anees == pytest.approx(2.0) and tilt.consistent
    assert band(2, 2) != band(2, 4)  # the band follows the number present


def test_the_band_test_passes_a_consistent_covariance_and_fails_a_wrong_one():
    """NEES drawn as a consistent filter's would be (χ² of n, independent recordings) pass
    Bar-Shalom's test; the same with the covariance 1.5 × too small, or 1.5 × too large, fail."""
    from triax.services.evaluate.consistency import verdicts

    rng = np.random.default_rng(7)
    t = np.arange(60.0)

    def runs(scale):
        return [{"t_s": t, "tilt": scale * rng.chisquare(2, 60),
                 "heading": scale * rng.chisquare(1, 60)} for _ in range(64)]

    assert all(v.consistent for v in verdicts("eskf", runs(1.0)))
    assert not any(v.consistent for v in verdicts("eskf", runs(1.5)))
    assert not any(v.consistent for v in verdicts("eskf", runs(1 / 1.5)))


def test_ekf_dcm_ext_nees_on_the_whole_suite_with_each_chips_budget_is_in_its_band(tmp_path):
    """The issue's consistency target, on the 64-recording suite (every error model, profile
    and disturbance) of seed 0, each recording's error budget from its chip's and its
    platform's datasheet (:func:`.sim_suite.datasheet_budget`, what a user would set): the
    tilt's and the heading's mean ANEES inside their 95 % bands, each motion profile's tilt at
    most its band's upper edge (the vehicles' is near it: 3.06 against 3.09), and no
    recording's tilt NEES / n above 5 (the worst, 4.09, is the warming chip walking, sim006:
    a bias that grows with temperature, which the budget takes as one σ for the whole
    recording; the next is 2.77, and no other may pass 3.5). The
    tilt was pessimistic (0.90 against 1.54–2.52) while the claim took the a_e states' own
    first-order model, whose power reaches DC: the platform's zero-DC acceleration
    (``budget_ext_acc_g``, ``budget_ext_acc_hz``; sim_suite.PLATFORM_MOTION) puts it in."""
    from triax.services.evaluate.consistency import from_sim, suite_consistency

    sims = S.load_suite_with_truth(64, seed=0, directory=tmp_path)
    res = suite_consistency(["ekf_dcm_ext"], [from_sim(s, datasheet=True) for s in sims],
                            jobs=2, groups=True)["ekf_dcm_ext"]
    by = {c["check"]: c for c in res["all"]}
    for check in ("tilt", "heading"):
        assert by[check]["runs"] == 64 and by[check]["grid"] >= 50
        lo, hi = by[check]["band"]
        assert lo <= by[check]["mean_anees"] <= hi, (check, by[check]["mean_anees"], (lo, hi))
    assert max(v for _, v in by["tilt"]["worst"]) <= 5.0, by["tilt"]["worst"]
    assert sorted(v for _, v in by["tilt"]["worst"])[-2] <= 3.5, by["tilt"]["worst"]
    profiles = [g for g in res if g.startswith("motion:")]
    assert len(profiles) == 4
    for g in profiles:
        tilt = next(c for c in res[g] if c["check"] == "tilt")
        assert tilt["mean_anees"] <= tilt["band"][1], (g, tilt["mean_anees"], tilt["band"])


def test_evaluate_nees_runs_with_the_mag_delay_the_scored_run_has(tmp_path, monkeypatch):
    """``--nees --mag-delay-s S``: the filter whose claim is checked compensates the same
    delay as the one scored — the NEES is that of the variant on ``mag_delay_s = S``, not of
    the variant on its defaults."""
    import json

    from triax.services.evaluate.consistency import from_sim, suite_consistency

    from triax.cli import main

    monkeypatch.setenv("TRIAX_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "r.json"
    assert main(["evaluate", "--sim-suite", "1", "--filters", "ekf_dcm", "--nees",
                 "--mag-delay-s", "0.05", "--quiet", "--json", str(out)]) == 0
    got = {c["check"]: c["mean_anees"]
           for c in json.loads(out.read_text())["consistency"]["ekf_dcm"]["all"]}
    runs = [from_sim(s) for s in S.load_suite_with_truth(1, seed=0)]

    def anees(params):
        res = suite_consistency(["ekf_dcm"], runs, params, groups=False)
        return {c["check"]: c["mean_anees"] for c in res["ekf_dcm"]["all"]}

    delayed, plain = anees({"ekf_dcm": {"mag_delay_s": 0.05}}), anees(None)
    assert got["heading"] != pytest.approx(plain["heading"], rel=1e-6)
    for check in ("tilt", "heading"):
        assert got[check] == pytest.approx(delayed[check], rel=1e-9)
