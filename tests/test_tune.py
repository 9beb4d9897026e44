"""``triax tune``: folds, the search, cross-validation without leakage, the params file."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from triax.services.evaluate import tune as T
from triax.services.ingest.sim import simulate

from triax.cli import main
from triax.conventions import ned_to_enu, quat_from_rotvec, quat_multiply
from triax.datasets import Trial, broad_dir_from_env, family_of


@pytest.fixture
def broad_trials_json():
    p = broad_dir_from_env() / "trials.json"
    if not p.is_file():
        pytest.skip(f"no BROAD trials.json at {p}")
    return p


def _trial(name, groups, n=50):
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    z = np.zeros((n, 3))
    return Trial(name=name, rate_hz=100.0, gyr=z, acc=z, mag=z, quat_ref_enu=q,
                 movement=np.ones(n, bool), groups=["all_trials", *groups])


def _trials(n_undisturbed=9, n_disturbed=6):
    return ([_trial(f"u{i:02d}", ["undisturbed"]) for i in range(n_undisturbed)]
            + [_trial(f"d{i:02d}", ["disturbed", "magnet"]) for i in range(n_disturbed)])


# ---------------------------------------------------------------------------------------------
# folds


@pytest.mark.parametrize("k", [2, 3, 5, 15])
@pytest.mark.parametrize("seed", [0, 1, 7])
def test_folds_never_share_a_trial(k, seed):
    trials = _trials()
    folds = T.make_folds(trials, k, seed)
    flat = [i for f in folds for i in f]
    assert len(folds) == k
    assert sorted(flat) == list(range(len(trials)))  # every trial exactly once
    for a in range(k):
        for b in range(a + 1, k):
            assert not set(folds[a]) & set(folds[b])
    sizes = [len(f) for f in folds]
    assert max(sizes) - min(sizes) <= 1
    # disturbed trials spread evenly over the folds
    dist = [sum("disturbed" in trials[i].groups for i in f) for f in folds]
    assert max(dist) - min(dist) <= 1


def test_folds_deterministic_and_seeded():
    trials = _trials()
    assert T.make_folds(trials, 5, 3) == T.make_folds(trials, 5, 3)
    assert T.make_folds(trials, 5, 3) != T.make_folds(trials, 5, 4)


def test_folds_bad_k():
    with pytest.raises(ValueError):
        T.make_folds(_trials(2, 1), 4)
    with pytest.raises(ValueError):
        T.make_folds(_trials(), 1)


#: BROAD's group lists (as trials.json gives them) of six families, two trials of some
_BROAD_LIKE = {
    "01_slow_rot_A": ["undisturbed", "rotation", "slow", "no_breaks"],
    "02_slow_rot_B": ["undisturbed", "rotation", "slow", "no_breaks"],
    "04_slow_rot_breaks_A": ["undisturbed", "rotation", "slow", "with_breaks"],
    "15_fast_trans_A": ["undisturbed", "translation", "fast", "no_breaks"],
    "18_fast_trans_breaks_B": ["undisturbed", "translation", "fast", "with_breaks"],
    "24_tapping_A": ["disturbed", "tapping"],
    "28_stat_magnet_A": ["disturbed", "stationary_magnet"],
    "30_stat_magnet_C": ["disturbed", "stationary_magnet"],
    "32_att_magnet_1cm": ["disturbed", "attached_magnet"],
}


def test_family_folds_never_split_a_family():
    trials = [_trial(n, g) for n, g in _BROAD_LIKE.items()]
    folds = T.make_family_folds(trials)
    fams = [{family_of(trials[i]) for i in f} for f in folds]
    assert all(len(f) == 1 for f in fams)  # one family per fold…
    assert len({next(iter(f)) for f in fams}) == len(folds)  # …and each family in one fold
    assert sorted(i for f in folds for i in f) == list(range(len(trials)))
    assert len(folds) == 7
    by_name = {trials[i].name: k for k, f in enumerate(folds) for i in f}
    assert by_name["01_slow_rot_A"] == by_name["02_slow_rot_B"]
    assert by_name["01_slow_rot_A"] != by_name["04_slow_rot_breaks_A"]  # breaks: a family
    assert by_name["28_stat_magnet_A"] == by_name["30_stat_magnet_C"]
    # an explicit family wins over the groups
    trials[0].family = trials[3].family = "mine"
    folds = T.make_family_folds(trials)
    assert any({0, 3} <= set(f) for f in folds)
    with pytest.raises(ValueError, match="two families"):
        T.make_family_folds([_trial("a", ["slow"]), _trial("b", ["slow"])])


def test_family_folds_of_the_broad_trials_here(broad_trials_json):
    """The trials of ../shared/data/broad: their families from trials.json, none split."""
    meta = json.loads(broad_trials_json.read_text())["trials"]
    here = sorted(p.stem for p in broad_trials_json.parent.iterdir() if p.stem in meta)
    trials = [_trial(n, meta[n]["groups"]) for n in here]
    folds = T.make_family_folds(trials)
    for f in folds:
        assert len({family_of(trials[i]) for i in f}) == 1
    fam = {family_of(t) for t in trials}
    assert len(folds) == len(fam)
    for i, t in enumerate(trials):  # a trial's family-mates are exactly those with its groups
        mates = {j for f in folds if i in f for j in f}
        assert mates == {j for j, u in enumerate(trials) if set(u.groups) == set(t.groups)}


def test_parse_folds():
    assert T.parse_folds("5") == [5]
    assert T.parse_folds("family") == ["family"]
    assert T.parse_folds("5,family") == [5, "family"]
    assert T.parse_folds("0") == []
    with pytest.raises(ValueError):
        T.parse_folds("fam")


# ---------------------------------------------------------------------------------------------
# the search


def test_dim_maps_both_ways():
    d = T.Dim("x", 1e-3, 10.0)
    for v in (1e-3, 0.02, 3.0, 10.0):
        assert d.value(d.coord(v)) == pytest.approx(v)
    assert d.value(0.5) == pytest.approx(math.sqrt(1e-3 * 10.0))
    lin = T.Dim("y", -1.0, 3.0, log=False)
    assert lin.value(0.25) == pytest.approx(0.0)
    assert lin.coord(5.0) == 1.0  # clipped into the range


def test_pattern_search_finds_minimum_deterministically():
    dims = (T.Dim("a", 1e-3, 1e3), T.Dim("b", -5.0, 5.0, log=False))

    def f(p):
        return (math.log10(p["a"]) - 1.3) ** 2 + (p["b"] + 2.2) ** 2

    r1 = T.pattern_search(f, dims, {"a": 1.0, "b": 0.0}, budget=300, seed=1)
    r2 = T.pattern_search(f, dims, {"a": 1.0, "b": 0.0}, budget=300, seed=1)
    assert r1.params == r2.params
    assert math.log10(r1.params["a"]) == pytest.approx(1.3, abs=0.05)
    assert r1.params["b"] == pytest.approx(-2.2, abs=0.1)
    assert r1.evaluations <= 300
    assert [h[1] for h in r1.history] == sorted((h[1] for h in r1.history), reverse=True)


def test_pattern_search_respects_budget():
    calls = []

    def f(p):
        calls.append(p)
        return p["a"]

    T.pattern_search(f, (T.Dim("a", 1.0, 2.0),), {"a": 1.5}, budget=4)
    assert len(calls) <= 4


# ---------------------------------------------------------------------------------------------
# cross-validation with a runner whose error is known


def _fake_runner(optimum_of):
    """A 'filter' whose estimate is off by |log10(β/β*)| degrees about x, β* per trial."""

    def run(name, trial, params):
        err = abs(math.log10(params["beta_rad_s"] / optimum_of(trial)))
        rot = quat_from_rotvec(np.array([math.radians(err), 0.0, 0.0]))
        return quat_multiply(trial.quat_ref_enu, np.tile(rot, (len(trial), 1)))

    return run


def test_cross_validation_scores_each_trial_without_it():
    """All trials want β = 0.01 except one outlier that wants 1.0. In-sample the fit is 0.01;
    the outlier's cross-validated score is its error at the others' optimum (2°), and the other
    trials' are ~0 — so nothing of a trial leaked into the parameters that scored it."""
    trials = _trials()
    outlier = trials[4].name

    def optimum(t):
        return 1.0 if t.name == outlier else 0.01

    rep = T.tune("madgwick", trials, folds=5, budget=60, runner=_fake_runner(optimum))
    assert rep["params"]["beta_rad_s"] == pytest.approx(0.01, rel=0.05)
    cv = rep["cross_validated"]["per_trial"]
    assert cv[outlier]["total_rmse_deg"] == pytest.approx(2.0, abs=0.03)
    others = [m["total_rmse_deg"] for n, m in cv.items() if n != outlier]
    assert max(others) < 0.03
    held = [n for f in rep["cross_validated"]["folds"] for n in f["held_out"]]
    assert sorted(held) == sorted(t.name for t in trials)
    insample = rep["in_sample"]["mean"]["total_rmse_deg"]
    assert rep["cross_validated"]["mean"]["total_rmse_deg"] >= insample - 1e-9
    assert rep["defaults"]["mean"]["total_rmse_deg"] > insample


def test_family_cross_validation_holds_out_a_whole_family():
    """One family wants β = 1, the rest 0.01: held out together, the family's trials are scored
    at the others' optimum (2° each); in K-fold its mate in the training folds pulls the fit."""
    trials = [_trial(n, g) for n, g in _BROAD_LIKE.items()]

    def optimum(t):
        return 1.0 if "stationary_magnet" in t.groups else 0.01

    rep = T.tune("madgwick", trials, folds="family", budget=60, runner=_fake_runner(optimum))
    cv = rep["cross_validations"]["family"]
    assert cv["label"] == "family-CV (7 families)"
    for name in ("28_stat_magnet_A", "30_stat_magnet_C"):
        assert cv["per_trial"][name]["total_rmse_deg"] == pytest.approx(2.0, abs=0.03)
    fold = next(f for f in cv["folds"] if f["family"] == "stationary_magnet")
    assert sorted(fold["held_out"]) == ["28_stat_magnet_A", "30_stat_magnet_C"]
    both = T.tune("madgwick", trials, folds=[3, "family"], budget=60,
                  runner=_fake_runner(optimum))
    assert list(both["cross_validations"]) == ["3", "family"]
    assert both["cross_validated"] is both["cross_validations"]["3"]
    text = T.format_report(both)
    assert "cross-validated (3 folds)" in text and "family-CV (7 families)" in text


def test_overfitting_shows():
    """Each trial wants its own β: in-sample fits a compromise, cross-validation is worse."""
    trials = _trials()
    opt = {t.name: 10 ** (-3 + 0.2 * i) for i, t in enumerate(trials)}
    rep = T.tune("madgwick", trials, folds=3, budget=60,
                 runner=_fake_runner(lambda t: opt[t.name]))
    assert (rep["cross_validated"]["mean"]["total_rmse_deg"]
            > rep["in_sample"]["mean"]["total_rmse_deg"] + 0.01)
    fits = {round(f["params"]["beta_rad_s"], 9) for f in rep["cross_validated"]["folds"]}
    assert len(fits) > 1  # the folds found different optima


def test_a_fit_on_an_end_of_its_range_is_said():
    """Every trial wants β = 5 rad/s, beyond madgwick's range (up to 1): the fit stops at the
    top, and the report says so; a fit inside the range says nothing."""
    trials = _trials()
    rep = T.tune("madgwick", trials, folds=0, budget=40, runner=_fake_runner(lambda t: 5.0))
    assert rep["params"]["beta_rad_s"] == pytest.approx(1.0)
    assert rep["search"]["at_bounds"] == {"beta_rad_s": "high"}
    assert "beta_rad_s = 1  (at the top of its range 0.001–1: the best may lie beyond)" in \
        T.format_report(rep)
    inside = T.tune("madgwick", trials, folds=0, budget=40, runner=_fake_runner(lambda t: 0.01))
    assert inside["search"]["at_bounds"] == {}
    assert "range" not in T.format_report(inside)
    dims = (T.Dim("a", 1e-3, 1.0), T.Dim("b", -1.0, 1.0, log=False))
    assert T.at_bounds(dims, {"a": 1e-3, "b": 0.2}) == {"a": "low"}


# ---------------------------------------------------------------------------------------------
# the verb, on small BROAD-format files written here


@pytest.fixture(scope="module")
def broad_dir(tmp_path_factory):
    h5py = pytest.importorskip("h5py")
    d = tmp_path_factory.mktemp("broad")
    for i, scn in enumerate(("TN2-XYZ", "TN2-AX", "TN2-AY", "TN2-M")):
        r = simulate(scn, 100.0, 12.0, seed=i)
        with h5py.File(d / f"{i:02d}_sim_{scn}.hdf5", "w") as f:
            f["imu_gyr"], f["imu_acc"], f["imu_mag"] = r.gyr, r.acc, r.mag
            f["opt_quat"] = ned_to_enu(r.quat_true_ned)
            f["movement"] = r.t_s > 2.5
            f.attrs["sampling_rate"] = 100.0
    return d


def test_cli_tune_writes_params_that_evaluate_and_estimate_read(broad_dir, tmp_path, capsys):
    from triax.services.estimate.service import load_params

    out = tmp_path / "madgwick.json"
    report = tmp_path / "report.json"
    rc = main(["tune", "--filter", "madgwick", str(broad_dir), "--folds", "2", "--budget", "4",
               "--jobs", "2", "-o", str(out), "--json", str(report), "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "cross-validated (2 folds)" in text and "in-sample" in text
    doc = json.loads(out.read_text())
    assert set(doc) == {"madgwick", "tune"}
    beta = doc["madgwick"]["beta_rad_s"]
    assert doc["tune"]["searched"] == ["beta_rad_s"]
    assert doc["tune"]["at_bounds"] == json.loads(report.read_text())["search"]["at_bounds"]
    assert json.loads(report.read_text())["params"]["beta_rad_s"] == pytest.approx(beta)
    # evaluate takes the file and really uses it
    js = tmp_path / "eval.json"
    assert main(["evaluate", str(broad_dir), "--filters", "madgwick", "--params", str(out),
                 "--json", str(js), "--quiet"]) == 0
    res = json.loads(js.read_text())
    assert res["settings"]["params"]["madgwick"]["beta_rad_s"] == pytest.approx(beta)
    assert res["mean"]["madgwick"]["total_rmse_deg"] == pytest.approx(
        doc["tune"]["in_sample_total_deg"], rel=1e-9)
    # and so does the estimator service's loader
    assert load_params("madgwick", str(out), None)["beta_rad_s"] == pytest.approx(beta)
    with pytest.raises(ValueError, match="not for ekf_dcm"):
        load_params("ekf_dcm", str(out), None)


@pytest.mark.parametrize("content, message", [
    ({"madgwick": {"beta_rad_s": -1.0}}, "beta_rad_s"),
    ({"madgwick": {"no_such_field": 1.0}}, "no_such_field"),
    ({"not_a_filter": {}}, "not a filter name"),
    ([1, 2], "expected a table"),
])
def test_evaluate_rejects_bad_params_file(broad_dir, tmp_path, capsys, content, message):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(content))
    assert main(["evaluate", str(broad_dir), "--filters", "madgwick", "--params", str(bad),
                 "--quiet"]) == 2
    assert message in capsys.readouterr().err


def test_cli_tune_errors(broad_dir, capsys):
    assert main(["tune", "--filter", "nope", str(broad_dir)]) == 2
    assert "unknown variant" in capsys.readouterr().err
    assert main(["tune", "--filter", "madgwick", str(broad_dir), "--folds", "9"]) == 2
    assert "--folds" in capsys.readouterr().err
    assert main(["tune", "--filter", "madgwick", "/no/such/dir"]) == 2
    assert "not found" in capsys.readouterr().err


def test_cli_tune_holds_fixed_fields_at_their_start(broad_dir, tmp_path, capsys):
    """--fix: the named fields stay at --params' values through the fit and every fold, and
    are not searched; the rest are."""
    start = tmp_path / "start.toml"
    start.write_text("[ekf_dcm]\nacc_noise_g = 0.3333\nmag_noise = 0.4444\n")
    out = tmp_path / "ekf_dcm.json"
    report = tmp_path / "report.json"
    rc = main(["tune", "--filter", "ekf_dcm", str(broad_dir), "--folds", "2", "--budget", "6",
               "--params", str(start), "--fix", "acc_noise_g,mag_noise", "-o", str(out),
               "--json", str(report), "--quiet"])
    assert rc == 0
    assert "acc_noise_g = 0.3333  (fixed, not searched)" in capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["ekf_dcm"]["acc_noise_g"] == 0.3333 and doc["ekf_dcm"]["mag_noise"] == 0.4444
    assert doc["tune"]["fixed"] == {"acc_noise_g": 0.3333, "mag_noise": 0.4444}
    assert "acc_noise_g" not in doc["tune"]["searched"] and "ang_acc_psd" in doc["tune"]["searched"]
    rep = json.loads(report.read_text())
    assert all("acc_noise_g" not in f["params"] for f in rep["cross_validated"]["folds"])


def test_cli_tune_fix_errors(broad_dir, capsys):
    assert main(["tune", "--filter", "ekf_dcm", str(broad_dir), "--fix", "nope"]) == 2
    err = capsys.readouterr().err
    assert "cannot fix nope" in err and "searched: gyro_noise_rad_s" in err
    assert main(["tune", "--filter", "madgwick", str(broad_dir), "--fix", "beta_rad_s"]) == 2
    assert "nothing to tune" in capsys.readouterr().err


def test_the_objective_scores_the_dcm_cascades_without_their_error_budget(broad_dir):
    """The budget changes only the covariance a filter reports: the objective turns it off (it
    triples ekf_dcm_ext's cost), the score is the same as with it on, and the params the tune
    writes are the caller's."""
    from triax.services.evaluate.offline import run_filter, score_trial

    from triax.datasets import load_broad_dir

    trials = load_broad_dir(broad_dir)[:2]
    on = {"budget_gyro_bias_rad_s": 1e-3, "budget_acc_bias_g": 0.05}
    obj = T.Objective("ekf_dcm_ext", trials, base=on)
    assert obj.base["budget_gyro_bias_rad_s"] == 0.0 and obj.base["budget_acc_bias_g"] == 0.0
    assert obj.base["budget_mag_err"] == 0.0 and "budget_mag_err_angle_rad" not in obj.base

    def score_with(params):
        return [score_trial(run_filter("ekf_dcm_ext", t, params), t)[0]["total_rmse_deg"]
                for t in trials]

    assert np.mean(score_with(on)) == obj({})
    assert T.Objective("madgwick", trials).base == {}
