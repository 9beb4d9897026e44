"""The offline evaluator and ``triax evaluate`` end to end, on real BROAD trials and filters."""

from __future__ import annotations

import importlib.util
import json
import re
import sys

import numpy as np
import pytest
from triax.services.evaluate.metrics import METRIC_KEYS
from triax.services.evaluate.offline import (
    evaluate,
    format_report,
    resolve_filters,
    run_filter,
    to_jsonable,
)

from triax.cli import main
from triax.conventions import quat_from_axis_angle, quat_multiply
from triax.datasets import Trial, load_broad_dir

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


def test_cli_repoimu_with_alignment(tmp_path, capsys):
    """A synthetic RepoIMU trial whose reference is in a rotated frame, on a rotated mount."""
    from triax.conventions import (
        euler_to_quat,
        ned_to_enu,
        quat_conj,
        quat_rotate,
    )

    rate, n = 100.0, 4000
    t = np.arange(n) / rate
    s = np.clip(t - 5.0, 0.0, None)  # 5 s at rest, then moving
    euler = np.stack([0.4 * np.sin(0.9 * s), 0.3 * np.sin(0.6 * s + 0.3), 0.4 * s], axis=1)
    q_ned = euler_to_quat(euler)
    dq = quat_multiply(quat_conj(q_ned[:-1]), q_ned[1:])
    w = 2.0 * dq[:, 1:] * rate
    gyr = np.vstack([w, w[-1:]])
    acc = quat_rotate(quat_conj(q_ned), [0.0, 0.0, -9.81])
    mag = quat_rotate(quat_conj(q_ned), [20.0, 0.0, 40.0])
    q_E = quat_from_axis_angle([0.2, 0.3, 1.0], np.radians(40.0))
    q_S = quat_from_axis_angle([1.0, 0.0, 0.2], np.radians(25.0))
    ref = quat_multiply(quat_multiply(q_E, ned_to_enu(q_ned)), q_S)
    rows = np.column_stack([t, ref, acc, gyr, mag])
    lines = ["h1", "h2"] + [";".join(f"{v:.9g}" for v in r) for r in rows]
    d = tmp_path / "repo"
    d.mkdir()
    (d / "TStick_Test01_Trial1.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "r.json"
    rc = main(["evaluate", str(d), "--format", "repoimu", "--filters", "madgwick", "--align",
               "--json", str(out), "--quiet"])
    assert rc == 0
    res = json.loads(out.read_text())
    m = res["trials"]["TStick_Test01_Trial1"]["madgwick"]
    al = res["alignment"]["TStick_Test01_Trial1"]["madgwick"]
    assert set(res["groups"]) == {"all_trials", "TStick"}
    assert m["samples"] == n and m["total_rmse_deg"] < 2.0
    assert al["q_E_angle_deg"] == pytest.approx(40.0, abs=2.0)
    assert al["q_S_angle_deg"] == pytest.approx(25.0, abs=2.0)
    # without alignment the frames differ by tens of degrees
    assert main(["evaluate", str(d), "--format", "repoimu", "--filters", "madgwick",
                 "--json", str(out), "--quiet"]) == 0
    assert "use --align" in capsys.readouterr().err
    res = json.loads(out.read_text())
    assert res["trials"]["TStick_Test01_Trial1"]["madgwick"]["total_rmse_deg"] > 20.0


def _write_broad_h5(path, n: int = 3000, seed: int = 0) -> None:
    """A small BROAD-format trial (gzip datasets, as BROAD's own): at rest, then turning."""
    import h5py

    from triax.conventions import quat_from_axis_angle

    rng = np.random.default_rng(seed)
    rate = 100.0
    w = np.zeros((n, 3))
    w[n // 3:, 2] = 0.5  # yaw rate after a rest
    angle = np.cumsum(w[:, 2]) / rate
    q = np.array([quat_from_axis_angle([0, 0, 1], a) for a in angle])
    acc = np.tile([0.0, 0.0, 9.81], (n, 1)) + rng.normal(0, 0.02, (n, 3))
    mag = np.column_stack([20 * np.cos(-angle), 20 * np.sin(-angle), np.full(n, -40.0)])
    with h5py.File(path, "w") as f:
        f.attrs["sampling_rate"] = rate
        for k, v in (("imu_gyr", w + rng.normal(0, 0.002, (n, 3))), ("imu_acc", acc),
                     ("imu_mag", mag), ("opt_quat", q), ("movement", np.arange(n) >= n // 3)):
            f.create_dataset(k, data=v, compression="gzip")


def test_cli_a_damaged_trial_is_skipped_and_listed_the_rest_scored(tmp_path, capsys):
    for i, name in enumerate(("t1", "t2", "t3")):
        _write_broad_h5(tmp_path / f"{name}.hdf5", seed=i)
    bad = tmp_path / "t2.hdf5"
    data = bytearray(bad.read_bytes())
    for k in range(len(data) // 2, len(data) // 2 + 64):  # inside the compressed data
        data[k] ^= 0xFF
    bad.write_bytes(bytes(data))
    out = tmp_path / "r.json"
    rc = main(["evaluate", str(tmp_path), "--filters", "madgwick", "--quiet", "--json",
               str(out)])
    cap = capsys.readouterr()
    assert rc == 1
    assert "Traceback" not in cap.err and "skipping a trial" in cap.err and "t2.hdf5" in cap.err
    assert "1 of 3 trials could not be read" in cap.err
    assert "Not scored: 1 trial could not be read" in cap.out
    res = json.loads(out.read_text())
    assert sorted(res["trials"]) == ["t1", "t3"] and list(res["skipped_trials"]) == ["t2"]
    assert all(np.isfinite(res["trials"][t]["madgwick"]["total_rmse_deg"]) for t in ("t1", "t3"))
    # every trial damaged: an error, not an empty table
    for name in ("t1", "t3"):
        (tmp_path / f"{name}.hdf5").write_bytes(bytes(data))
    assert main(["evaluate", str(tmp_path), "--filters", "madgwick", "--quiet"]) == 2
    assert "none of the 3 trials" in capsys.readouterr().err


def test_cli_a_file_instead_of_the_directory_says_so(tmp_path, capsys):
    _write_broad_h5(tmp_path / "t1.hdf5")
    assert main(["evaluate", str(tmp_path / "t1.hdf5"), "--filters", "madgwick"]) == 2
    err = capsys.readouterr().err
    assert "is a file; DATA_DIR is the directory of trials" in err
    assert f"triax evaluate {tmp_path} --trials t1" in err


def test_mag_delay_reaches_variants_and_peers():
    """--mag-delay-s: our variants get the parameter, a peer the compensated magnetometer."""
    pytest.importorskip("vqf")
    from test_driver import _turning
    from triax.services.estimate import make_filter
    from triax.services.estimate.kernels import compensate_mag_delay

    from triax.conventions import ned_to_enu

    rate, d = 285.714, 4
    t, gyr, acc, delayed, _, q = _turning(1500, rate, d)
    trial = Trial("turning", rate, gyr, acc, delayed, ned_to_enu(q), np.ones(len(t), bool))
    delay = d / rate
    ours = run_filter("madgwick", trial, mag_delay_s=delay)
    want = make_filter("madgwick", rate, {"mag_delay_s": delay}, frame="ENU").run(
        gyr, acc, delayed).quat
    np.testing.assert_array_equal(ours, want)
    peer = run_filter("vqf", trial, mag_delay_s=delay)
    comp = compensate_mag_delay(gyr, delayed, np.full(len(t), 1 / rate), delay)
    np.testing.assert_array_equal(peer, make_filter("vqf", rate, frame="ENU").run(
        gyr, acc, comp).quat)
    assert np.abs(peer - run_filter("vqf", trial)).max() > 1e-6
    res = evaluate([trial], ["madgwick", "vqf"], log=None, mag_delay_s=delay)
    assert res["settings"]["mag_delay_s"] == delay
def test_the_report_fits_a_100_column_terminal_and_json_keeps_everything(tmp_path):
    """Every filter there is (ours and the peers), trials with BROAD's long names: no line
    over 100 characters (it was 353 with six filters); the JSON has every metric."""
    import io

    filters = ["gauss_newton", "madgwick", "ekf_quaternion", "ekf_dcm", "ekf_dcm_ext", "vqf",
               "fusion", "ahrs_madgwick", "x"]
    trials = _fake_trials()
    for t, name in zip(trials, ("09_undisturbed_fast_rotation_with_breaks_B",
                                "34_disturbed_attached_magnet_3cm"), strict=True):
        t.name = name
    log = io.StringIO()
    res = evaluate(trials, filters, runner=_offset_runner(3.0), log=log)
    text = format_report(res) + log.getvalue()
    assert max(len(line) for line in text.splitlines()) <= 100
    for name in filters:  # each filter's row with all six metrics
        assert re.search(rf"\n  {name} +(\d+\.\d\d +){{5}}\d+\.\d\d\n", text), name
    doc = json.loads(json.dumps(to_jsonable(res)))
    assert set(doc["trials"]["34_disturbed_attached_magnet_3cm"]["fusion"]) == set(METRIC_KEYS)
