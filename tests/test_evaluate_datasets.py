"""Loaders: BROAD .hdf5 and .mat (real files, skipped when absent), RepoIMU CSV (written here)."""

from __future__ import annotations

import numpy as np
import pytest

from triax.datasets import (
    DatasetError,
    load_broad,
    load_broad_dir,
    load_dir,
    load_repoimu,
    load_repoimu_dir,
)


def _check_broad(t):
    n = len(t)
    assert n > 10000
    assert t.gyr.shape == t.acc.shape == t.mag.shape == (n, 3)
    assert t.quat_ref_enu.shape == (n, 4) and t.movement.shape == (n,)
    assert t.movement.dtype == bool and 0 < t.movement.sum() < n
    assert t.rate_hz == pytest.approx(285.714, abs=0.01)
    # at the start the IMU rests: the accelerometer reads ~g, upwards in the reference's ENU frame
    assert np.linalg.norm(t.acc[:100].mean(0)) == pytest.approx(9.81, abs=0.3)
    ok = np.isfinite(t.quat_ref_enu).all(1)
    np.testing.assert_allclose(np.linalg.norm(t.quat_ref_enu[ok], axis=1), 1.0, atol=1e-6)
    assert t.reference_frame_known and t.gyr.flags.c_contiguous


def test_load_broad_hdf5_and_mat(broad_dir):
    h5 = sorted(broad_dir.glob("*.hdf5"))[0]
    mat = sorted(broad_dir.glob("*.mat"))[0]
    for path in (h5, mat):
        t = load_broad(path)
        _check_broad(t)
        assert t.name == path.stem and t.source == str(path)


def test_load_broad_dir_groups(broad_dir):
    trials = load_broad_dir(broad_dir, names=["01_undisturbed_slow_rotation_A",
                                              "24_disturbed_tapping_A"])
    assert [t.name for t in trials] == ["01_undisturbed_slow_rotation_A", "24_disturbed_tapping_A"]
    assert {"all_trials", "undisturbed", "rotation", "slow"} <= set(trials[0].groups)
    assert {"all_trials", "disturbed", "tapping"} <= set(trials[1].groups)
    with pytest.raises(DatasetError, match="no trial named"):
        load_broad_dir(broad_dir, names=["99_nope"])


def test_broad_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_broad(tmp_path / "missing.hdf5")
    with pytest.raises(FileNotFoundError, match="data directory not found"):
        load_broad_dir(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match=r"no BROAD trial files.*\.hdf5"):
        load_broad_dir(tmp_path)
    import h5py

    with h5py.File(tmp_path / "x.hdf5", "w") as f:
        f["imu_gyr"] = np.zeros((5, 3))
    with pytest.raises(DatasetError, match="missing datasets"):
        load_broad(tmp_path / "x.hdf5")
    (tmp_path / "y.txt").write_text("x")
    with pytest.raises(DatasetError, match="expected a BROAD"):
        load_broad(tmp_path / "y.txt")
    with pytest.raises(DatasetError, match="unknown format"):
        load_dir(tmp_path, "csv")


def _write_repoimu(path, n=50):
    t = np.arange(n) / 100.0
    rows = []
    for i in range(n):
        q = [np.cos(0.01 * i), 0.0, 0.0, np.sin(0.01 * i)]
        rows.append([t[i], *q, 0.1, 0.2, 9.8, 0.01, 0.02, 0.03, 20.0, 1.0, 40.0])
    lines = ["Time;Vicon;;;;Acc;;;Gyro;;;Mag;;", "s;w;x;y;z;x;y;z;x;y;z;x;y;z"]
    lines += [";".join(f"{v:.6f}" for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return np.array(rows)


def test_load_repoimu(tmp_path):
    rows = _write_repoimu(tmp_path / "TStick_Test02_Trial1.csv")
    _write_repoimu(tmp_path / "Pendulum_Test01_Trial2.csv", n=30)
    t = load_repoimu(tmp_path / "TStick_Test02_Trial1.csv")
    assert len(t) == 50 and t.rate_hz == 100.0
    np.testing.assert_allclose(t.quat_ref_enu, rows[:, 1:5], atol=1e-6)
    np.testing.assert_allclose(t.acc[0], [0.1, 0.2, 9.8])
    np.testing.assert_allclose(t.gyr[0], [0.01, 0.02, 0.03])
    np.testing.assert_allclose(t.mag[0], [20.0, 1.0, 40.0])
    np.testing.assert_allclose(t.timestamps_s, rows[:, 0], atol=1e-9)
    assert t.movement.all() and t.groups == ["all_trials", "TStick"]
    assert not t.reference_frame_known
    trials = load_repoimu_dir(tmp_path)
    assert [x.name for x in trials] == ["Pendulum_Test01_Trial2", "TStick_Test02_Trial1"]
    assert trials[0].groups == ["all_trials", "Pendulum"]


def test_repoimu_errors(tmp_path):
    (tmp_path / "bad.csv").write_text("a;b\nc;d\n1;2\n3;4\n")
    with pytest.raises(DatasetError, match="expected 14"):
        load_repoimu(tmp_path / "bad.csv")
    (tmp_path / "text.csv").write_text("h1\nh2\n" + ";".join(["1"] * 13 + ["x"]) + "\n")
    with pytest.raises(DatasetError, match=r"columns \[14\] hold no numbers"):
        load_repoimu(tmp_path / "text.csv")
    (tmp_path / "empty.csv").write_text("h1\nh2\n")
    with pytest.raises(DatasetError, match="no data rows"):
        load_repoimu(tmp_path / "empty.csv")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(DatasetError, match=r"no RepoIMU \.csv files"):
        load_repoimu_dir(tmp_path / "empty_dir")
    with pytest.raises(FileNotFoundError, match="RepoIMU"):
        load_repoimu(tmp_path / "missing.csv")


def test_the_default_broad_dir_is_beside_the_repository(monkeypatch):
    """Without TRIAX_BROAD_DIR the benches and verbs look in <repo>/../shared/data/broad, where
    the tests look (it once resolved to /shared/data/broad)."""
    from pathlib import Path

    from triax import datasets

    monkeypatch.delenv("TRIAX_BROAD_DIR", raising=False)
    repo = Path(__file__).resolve().parents[1]
    assert datasets.broad_dir_from_env() == repo.parent / "shared" / "data" / "broad"
