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


# ---- self-calibration (AutoCalibrator): pure, samples in, calibrations out ---------------------
from triax.services.ingest.magcal import (  # noqa: E402
    AutoCalibrator,
    AutoCalSettings,
    direction_cell,
    offset_uncertainty,
)

HARD = np.array([0.025, 0.025, 0.01])


def _feed(auto: AutoCalibrator, raw, rate_hz: float = 100.0) -> list[int]:
    """Every sample at ``rate_hz``; the indices at which a calibration was accepted."""
    accepted = []
    for i, m in enumerate(raw):
        if auto.add(m, int(i * 1e9 / rate_hz)):
            accepted.append(i)
    return accepted


FIELD = np.array([0.22, 0.0, 0.381])  # 0.44 G, 60° dip (NED)


def _turning(n: int, seed: int = 0, soft_sigma: float = 0.02, dirs=None, disturbance=None):
    """Raw samples of the earth field seen by a sensor turning through every orientation
    (``dirs``: the field's body directions instead); ``disturbance(i)``: an earth-frame field
    added at sample i (a magnet near the rig)."""
    from triax.conventions import quat_conj, quat_normalize, quat_rotate

    rng = np.random.default_rng(seed)
    q = quat_normalize(rng.normal(size=(n, 4)))
    a = rng.normal(size=(3, 3)) * soft_sigma
    soft = np.eye(3) + 0.5 * (a + a.T)
    earth = np.tile(FIELD, (n, 1))
    if disturbance is not None:
        earth = earth + np.array([disturbance(i) for i in range(n)])
    body = quat_rotate(quat_conj(q), earth)
    if dirs is not None:
        body = 0.44 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    return body @ soft.T + HARD + rng.normal(size=(n, 3)) * 1.25e-3, soft


def test_cells_tile_the_sphere_evenly():
    rng = np.random.default_rng(1)
    u = rng.normal(size=(60_000, 3))
    cells = np.bincount([direction_cell(v, 4) for v in u], minlength=96)
    assert len(cells) == 96 and cells.min() > 0.5 * cells.mean()
    assert direction_cell((0, 0, 1), 4) != direction_cell((0, 0, -1), 4)


def test_a_turning_sensor_is_calibrated_and_refined():
    raw, soft = _turning(6000)
    auto = AutoCalibrator()
    m = raw[0]
    assert auto.apply(m) is m  # raw until a calibration is accepted
    accepted = _feed(auto, raw)
    assert accepted and accepted[0] < 1000  # all orientations: accepted within seconds
    cal = auto.calibration
    assert cal.offset_gauss == pytest.approx(HARD, abs=1e-3)
    norms = np.linalg.norm(auto.apply(raw), axis=1)
    assert np.std(norms) < 1.5e-3 < np.std(np.linalg.norm(raw, axis=1))
    assert auto.coverage > 0.9 and auto.n_points <= 96 * auto.s.max_points_per_cell
    # refits only replace it by a better-determined one
    assert auto.fits >= 1 and auto.offset_sd.max() <= 0.003 * cal.field_gauss


def test_a_sensor_turned_about_one_axis_is_never_calibrated():
    t = np.linspace(0, 60 * 2 * np.pi * 0.05, 6000)  # level, turning about the vertical
    dirs = np.column_stack([np.cos(0.9) * np.cos(t), np.cos(0.9) * np.sin(t),
                            np.full_like(t, np.sin(0.9))])
    raw, _ = _turning(6000, dirs=dirs)
    auto = AutoCalibrator()
    assert _feed(auto, raw) == [] and auto.calibration is None
    assert auto.coverage < auto.s.min_coverage  # a ring: too little of the sphere to try
    # even told to try at that coverage, the fit is refused: nothing determines it
    eager = AutoCalibrator(AutoCalSettings(min_coverage=0.01))
    assert _feed(eager, raw) == [] and eager.calibration is None
    assert eager.refusals > 0 and "determine" in eager.last_refusal


def test_a_field_disturbance_while_collecting_is_refused_and_collection_starts_afresh():
    # a magnet near the rig for 1.5 s while collecting: 18 % of the field (a constant one
    # all along would just be another earth field — the calibration would be right anyway)
    magnet = np.array([0.06, -0.05, 0.0])
    raw, _ = _turning(4000, seed=3,
                      disturbance=lambda i: magnet if 100 <= i < 250 else np.zeros(3))
    auto = AutoCalibrator(AutoCalSettings(min_coverage=0.6))
    accepted = _feed(auto, raw[:800])
    assert accepted == [] and auto.calibration is None
    assert auto.refusals >= 1 and ("disturbed" in auto.last_refusal
                                   or "scatters" in auto.last_refusal)
    # the disturbed samples are gone; clean ones then give a calibration
    accepted = _feed(auto, raw[800:])
    assert auto.calibration is not None
    assert auto.calibration.offset_gauss == pytest.approx(HARD, abs=2e-3)


def test_samples_far_off_the_field_are_not_collected():
    raw, _ = _turning(3000, seed=4)
    raw[1000:1100] *= 1.6  # a strong magnet passing by
    auto = AutoCalibrator()
    _feed(auto, raw)
    assert auto.disturbed == 100
    assert auto.calibration.offset_gauss == pytest.approx(HARD, abs=1.5e-3)


def test_implausible_soft_iron_is_refused():
    rng = np.random.default_rng(5)
    u = rng.normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    raw = 0.44 * u * np.array([1.0, 1.0, 0.45]) + HARD  # flattened by half: not a sensor's
    auto = AutoCalibrator(AutoCalSettings(disturbance_gate=1.0))
    assert _feed(auto, raw) == [] and auto.calibration is None
    assert "soft iron" in auto.last_refusal


def test_offset_uncertainty_follows_coverage():
    raw, _ = _turning(4000, seed=6)
    cal = fit(raw)
    full = offset_uncertainty(cal, raw)
    cap = raw[(raw - HARD)[:, 2] > 0.3]  # only where the field points well "down"
    partial = offset_uncertainty(fit(cap), cap)
    assert full.max() < 0.3e-3 and partial.max() > 3 * full.max()


@pytest.mark.slow
def test_the_simulated_turntable_calibrates_itself():
    """TN2-XYZ (the default demo): accepted once its rotations have covered enough directions;
    offsets within 2 mG of the simulated hard iron. TN2-M (static, a magnet): never."""
    r = simulate("TN2-XYZ", 100, 90, seed=0)
    auto = AutoCalibrator()
    accepted = _feed(auto, r.mag)
    assert accepted and 20 < r.t_s[accepted[0]] < 60
    assert auto.calibration.offset_gauss == pytest.approx(r.hard_iron, abs=2e-3)
    auto = AutoCalibrator()
    r = simulate("TN2-M", 100, 60, seed=0)
    assert _feed(auto, r.mag) == [] and auto.calibration is None


def test_a_restarted_ingest_resumes_the_runs_saved_fit(tmp_path, monkeypatch):
    """Issue 20: a restarted ingest refitted from scratch although the recorder had saved the
    run's fit; now it starts from it (and only from its own run's)."""
    import argparse
    import json

    from triax.schemas.magcal import calibration_file
    from triax.services.ingest.cli import _load_mag_cal
    from triax.services.ingest.service import IngestCore

    def save(name: str, run_id: str, offset_x: float) -> None:
        doc = calibration_file((offset_x, 0.02, 0.01), ((1.0, 0, 0), (0, 1.0, 0), (0, 0, 1.0)),
                               0.44, 0.001, 2000, "ellipsoid")
        (tmp_path / name).write_text(json.dumps({**doc, "run_id": run_id}))

    save("triax_20260101T000000_magcal_r9.json", "other-run", 0.5)
    save("triax_20260101T000100_magcal_r9.json", "run-9", 0.03)
    monkeypatch.setenv("TRIAX_MAGCAL_DIR", str(tmp_path))
    monkeypatch.setenv("TRIAX_RUN_ID", "run-9")
    auto = _load_mag_cal(argparse.Namespace(mag_cal="auto", rig="r9", run_id=None))
    assert auto.resumed and auto.calibration.offset_gauss[0] == pytest.approx(0.03)
    core = IngestCore("r9", auto)
    assert core.applied_from_seq == 0  # calibrated from the first sample on
    monkeypatch.setenv("TRIAX_RUN_ID", "a-new-run")  # another run's fit is not ours
    fresh = _load_mag_cal(argparse.Namespace(mag_cal="auto", rig="r9", run_id=None))
    assert not fresh.resumed and fresh.calibration is None
