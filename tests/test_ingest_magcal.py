"""Magnetometer ellipsoid fit and `triax calibrate mag`."""

from __future__ import annotations

import numpy as np
import pytest
from triax.services.ingest.magcal import MagCalibration, fit
from triax.services.ingest.sim import simulate

from triax.cli import main


def _ellipsoid_points(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    field = 0.45 * u
    a = rng.normal(size=(3, 3)) * 0.05
    soft = np.eye(3) + 0.5 * (a + a.T)
    hard = np.array([0.025, -0.03, 0.01])
    raw = field @ soft.T + hard + rng.normal(size=(n, 3)) * 1e-3
    return raw, field, soft, hard


def test_ellipsoid_fit_recovers_hard_and_soft_iron():
    raw, field, soft, hard = _ellipsoid_points()
    cal = fit(raw, field_gauss=0.45)
    assert cal.offset_gauss == pytest.approx(hard, abs=1e-3)
    corrected = cal.apply(raw)
    assert np.std(np.linalg.norm(corrected, axis=1)) < 2e-3
    # up to a rotation (the fit is symmetric), A ≈ S⁻¹
    assert np.abs(corrected - field).max() < 0.02
    offsets = fit(raw, offsets_only=True)
    assert offsets.offset_gauss == pytest.approx(hard, abs=5e-3)
    assert offsets.rms_residual_gauss > cal.rms_residual_gauss


def test_fit_rejects_too_few_or_degenerate_points():
    with pytest.raises(ValueError):
        fit(np.zeros((5, 3)))


def test_calibration_file_round_trip(tmp_path):
    raw, *_ = _ellipsoid_points(500)
    cal = fit(raw)
    path = tmp_path / "mag.json"
    cal.save(path)
    back = MagCalibration.load(path)
    assert np.allclose(back.apply(raw), cal.apply(raw))
    (tmp_path / "bad.json").write_text('{"kind": "other"}')
    with pytest.raises(ValueError):
        MagCalibration.load(tmp_path / "bad.json")


def test_cli_calibrate_mag_from_a_sim_recording(tmp_path):
    r = simulate("TN2-AXYZ", 50, 60, seed=3)
    rec = tmp_path / "rec.npz"
    r.save(rec)
    out = tmp_path / "cal.json"
    assert main(["calibrate", "mag", "--input", str(rec), "--out", str(out)]) == 0
    cal = MagCalibration.load(out)
    before = np.std(np.linalg.norm(r.mag, axis=1))
    after = np.std(np.linalg.norm(cal.apply(r.mag), axis=1))
    assert after < 0.5 * before
    assert main(["calibrate", "mag", "--input", str(tmp_path / "missing.npz"),
                 "--out", str(out)]) == 2
