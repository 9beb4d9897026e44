"""The offline evaluator and ``triax evaluate`` end to end, on real BROAD trials and filters."""

from __future__ import annotations

import importlib.util
import json
import sys

import numpy as np
import pytest
from triax.services.evaluate.datasets import Trial, load_broad_dir
from triax.services.evaluate.metrics import METRIC_KEYS
from triax.services.evaluate.offline import evaluate, format_report, resolve_filters, to_jsonable

from triax.cli import main
from triax.conventions import quat_from_axis_angle, quat_multiply

TRIAL = "01_undisturbed_slow_rotation_A"  # a .mat trial
TRIAL2 = "24_disturbed_tapping_A"  # an .hdf5 trial


def _fake_trials():
    rng = np.random.default_rng(0)
    out = []
    for name, groups in [("a", ["all_trials", "undisturbed"]), ("b", ["all_trials", "disturbed"])]:
        n = 400
        q = rng.standard_normal((n, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        out.append(Trial(name, 100.0, np.zeros((n, 3)), np.zeros((n, 3)), None, q,
                         np.ones(n, bool), groups))
    return out


def _offset_runner(deg):
    """A stand-in filter: the reference with a heading error of ``deg``."""
    q_err = quat_from_axis_angle([0, 0, 1], np.radians(deg))

    def run(name, trial, params):
        return quat_multiply(q_err, trial.quat_ref_enu)

    return run


def _check_contract(res, filters, trials, groups_expected=()):
    assert res["filters"] == filters
    assert list(res["trials"]) == trials
    for per in res["trials"].values():
        assert list(per) == filters
        for m in per.values():
            assert tuple(m) == METRIC_KEYS
    for g in groups_expected:
        assert g in res["groups"]
    for per in res["groups"].values():
        assert list(per) == filters and all(tuple(m) == METRIC_KEYS for m in per.values())
    assert list(res["mean"]) == filters
    assert all(tuple(m) == METRIC_KEYS for m in res["mean"].values())


def test_contract_and_alignment_with_stand_in_filter():
    trials = _fake_trials()
    res = evaluate(trials, ["x"], runner=_offset_runner(7.0), log=None)
    _check_contract(res, ["x"], ["a", "b"], ("all_trials", "undisturbed", "disturbed"))
    assert res["mean"]["x"]["heading_rmse_deg"] == pytest.approx(7.0)
    assert res["groups"]["disturbed"]["x"]["total_rmse_deg"] == pytest.approx(7.0)
    assert res["mean"]["x"]["samples"] == 800
    assert "alignment" not in res
    # with alignment the constant heading offset is found and removed
    res = evaluate(trials, ["x"], runner=_offset_runner(7.0), align=True, log=None)
    al = res["alignment"]["a"]["x"]
    assert al["q_E_angle_deg"] == pytest.approx(7.0, abs=1e-6)
    assert al["q_S_angle_deg"] == pytest.approx(0.0, abs=1e-6)
    assert res["mean"]["x"]["total_rmse_deg"] == pytest.approx(0.0, abs=1e-5)
    text = format_report(res)
    assert "Per trial" in text and "Per group" in text and "Mean over 2 trials" in text
    json.dumps(to_jsonable(res), allow_nan=False)


def test_resolve_filters():
    names = resolve_filters("all")
    assert "madgwick" in names and "vqf" not in names
    assert resolve_filters("madgwick,madgwick") == ["madgwick"]
    assert resolve_filters("peers") == ["vqf", "fusion", "ahrs_madgwick"]
    with pytest.raises(KeyError, match="unknown filter"):
        resolve_filters("madgwick,kalman9000")


@pytest.fixture(scope="module")
def two_trials(broad_dir):
    return load_broad_dir(broad_dir, names=[TRIAL, TRIAL2])


def test_madgwick_on_broad(two_trials):
    res = evaluate(two_trials, ["madgwick"], log=None)
    _check_contract(res, ["madgwick"], [TRIAL, TRIAL2], ("all_trials", "undisturbed", "disturbed"))
    for t in (TRIAL, TRIAL2):
        m = res["trials"][t]["madgwick"]
        assert 0.1 < m["total_rmse_deg"] < 10.0
        assert m["inclination_rmse_deg"] <= m["total_rmse_deg"] + 1e-9
        assert m["heading_rmse_deg"] <= m["total_rmse_deg"] + 1e-9
        assert m["nan_outputs"] == 0
    # movement samples with a reference gap (trial 01 has some) are not scored
    t = two_trials[0]
    scored = t.movement & np.isfinite(t.quat_ref_enu).all(1)
    assert res["trials"][TRIAL]["madgwick"]["samples"] == scored.sum() < t.movement.sum()


def test_vqf_on_one_trial(two_trials):
    if importlib.util.find_spec("vqf") is None:
        pytest.skip("vqf needs the extra: pip install 'triax[peers]'")
    res = evaluate(two_trials[:1], ["vqf"], log=None)
    m = res["trials"][TRIAL]["vqf"]
    # VQF is among the best on BROAD: about 2° total on this trial (anchors: 2.36° over 15)
    assert 1.0 < m["total_rmse_deg"] < 3.0
    assert m["inclination_rmse_deg"] < 1.0


def test_cli_end_to_end(broad_dir, tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(["evaluate", str(broad_dir), "--filters", "madgwick", "--trials",
               f"{TRIAL},{TRIAL2}", "--json", str(out), "--quiet"])
    assert rc == 0
    cap = capsys.readouterr()
    assert "Per trial" in cap.out and "Mean over 2 trials" in cap.out
    assert TRIAL in cap.err  # a line per trial
    res = json.loads(out.read_text())
    _check_contract(res, ["madgwick"], [TRIAL, TRIAL2], ("all_trials", "undisturbed", "disturbed"))
    rc = main(["evaluate", str(broad_dir), "--filters", "madgwick", "--trials", TRIAL,
               "--align", "--wrap-rule", "zero", "--json", str(out), "--quiet"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert set(res["alignment"][TRIAL]["madgwick"]) == {
        "q_E", "q_S", "q_E_angle_deg", "q_S_angle_deg", "residual_deg"}
    assert res["settings"]["wrap_rule"] == "zero"


def test_cli_errors(tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "nope")]) == 2
    assert "data directory not found" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path), "--filters", "kalman9000"]) == 2
    err = capsys.readouterr().err
    assert "unknown filter 'kalman9000'" in err and "Traceback" not in err
    assert main(["evaluate", str(tmp_path), "--filters", "madgwick"]) == 2
    assert "no BROAD trial files" in capsys.readouterr().err


def test_cli_missing_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "vqf", None)  # as if the extra were not installed
    assert main(["evaluate", str(tmp_path), "--filters", "madgwick,vqf"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'triax[peers]'" in err and "Traceback" not in err


def test_cli_help(capsys):
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    text = capsys.readouterr().out
    assert "inclination" in text and "triax[peers]" in text and "repoimu" in text
