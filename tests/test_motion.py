"""`triax evaluate --motion`: a recording's external acceleration, read off its reference, and
the Gauss–Markov σ_e and τ of it — checked on recordings whose external acceleration is a known
Gauss–Markov process; the same for its magnetometer's heading error, on recordings whose field
turns by a known Gauss–Markov angle."""

from __future__ import annotations

import numpy as np
import pytest
from triax.services.evaluate.motion import gauss_markov, magnetic_heading_error_rad, trial_motion

from triax.conventions import GRAVITY_M_S2, euler_to_quat, quat_conj, quat_rotate
from triax.datasets import Trial

RATE = 200.0


def _gm(n, sigma, tau, rng, axes=3):
    """A first-order Gauss–Markov sequence, exactly discretised, started stationary."""
    phi = np.exp(-1.0 / (RATE * tau))
    w = rng.normal(scale=sigma * np.sqrt(1 - phi * phi), size=(n, axes))
    x = np.empty((n, axes))
    x[0] = rng.normal(scale=sigma, size=axes)
    for k in range(1, n):
        x[k] = phi * x[k - 1] + w[k]
    return x


def _zero_dc(n, sigma, f0, rng):
    """The critically damped return to rest (error_budget's shaping model), exactly
    discretised, started stationary."""
    from test_error_budget import zero_dc_sequence

    return zero_dc_sequence(n, sigma, f0, rng, rate=RATE)


def _trial(sigma_g, tau_s, seconds=600.0, seed=1, noise_g=0.01, process=None):
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    t = np.arange(n) / RATE
    euler = np.stack([0.3 * np.sin(0.2 * t), 0.2 * np.sin(0.13 * t), 0.1 * t], axis=1)
    q = euler_to_quat(euler)  # body→ENU, turning slowly
    a_body = (process or _gm)(n, sigma_g, tau_s, rng)
    world = quat_rotate(q, a_body) * GRAVITY_M_S2
    acc = quat_rotate(quat_conj(q), world + [0.0, 0.0, GRAVITY_M_S2])
    acc += rng.normal(scale=noise_g * GRAVITY_M_S2, size=acc.shape)  # white: lag 0 only
    return Trial("gm", RATE, np.zeros((n, 3)), acc, None, q, np.ones(n, dtype=bool)), a_body


@pytest.mark.parametrize(("sigma", "tau"), [(0.05, 0.1), (0.3, 0.4), (1.0, 0.03)])
def test_the_fit_recovers_a_known_gauss_markov_process(sigma, tau):
    trial, _ = _trial(sigma, tau)
    got = trial_motion(trial)
    assert got["sigma_g"] == pytest.approx(sigma, rel=0.1)
    assert got["tau_s"] == pytest.approx(tau, rel=0.2)
    assert got["rms_g"] == pytest.approx(np.sqrt(sigma**2 + 0.01**2), rel=0.1)
    assert got["samples"] == len(trial.acc)


@pytest.mark.parametrize(("sigma", "f0"), [(0.02, 0.1), (0.15, 0.3), (0.1, 1.0)])
def test_the_zero_dc_moments_recover_a_known_return_to_rest(sigma, f0):
    """σ and f₀ = σ/(2π·RMS of the velocity) of the model the claim may take, with a body-fixed
    accelerometer bias (a ramp once integrated: detrended) and white noise on top (0.01 g a
    sample, whose random walk in u is taken out). Not above ≈ 1 Hz at this rate: the model is
    rough at the sample's scale, and the samples' sum then walks away from u (at 1.6 Hz and
    200 Hz it reads f₀ 10 % low)."""
    trial, _ = _trial(sigma, f0, seconds=600.0, seed=3, process=_zero_dc)
    trial.acc = trial.acc + [0.3, -0.2, 0.1]  # 30 mg of bias
    got = trial_motion(trial)
    assert got["zdc_sigma_g"] == pytest.approx(sigma, rel=0.1)
    assert got["zdc_hz"] == pytest.approx(f0, rel=0.15)


def test_a_first_order_process_reads_as_a_return_far_slower_than_its_correlation():
    """The first-order model has power at DC: its velocity wanders, so its f₀ is well below
    1/(2πτ), where a return to rest with the same correlation would sit."""
    trial, _ = _trial(0.1, 0.1, seconds=300.0, seed=5, noise_g=0.0)
    got = trial_motion(trial)
    assert got["zdc_hz"] < 0.5 / (2 * np.pi * 0.1)


def test_breaks_in_the_scored_samples_are_not_bridged():
    """Scored stretches with unscored breaks between them: lags that would cross a break are
    left out, so the fit on the stretches is the fit of the same process."""
    trial, a_body = _trial(0.3, 0.2, seconds=300.0, seed=4)
    n = len(trial.acc)
    move = (np.arange(n) // int(5 * RATE)) % 2 == 0  # 5 s scored, 5 s not, …
    trial.movement = move
    # the breaks hold something else entirely: a constant 1 g that must not leak in
    trial.acc[~move] += 10.0
    got = trial_motion(trial)
    assert got["samples"] == int(move.sum())
    assert got["sigma_g"] == pytest.approx(0.3, rel=0.15)
    assert got["tau_s"] == pytest.approx(0.2, rel=0.25)


def test_white_noise_has_no_correlation_time():
    rng = np.random.default_rng(2)
    x = rng.normal(size=20000)
    sigma, tau = gauss_markov(x, np.ones(len(x), dtype=bool), RATE)
    assert tau <= 2 / RATE


def test_evaluate_prints_the_motion_table(tmp_path, capsys, monkeypatch):
    from triax.cli import main

    monkeypatch.setenv("TRIAX_CACHE_DIR", str(tmp_path))
    rc = main(["evaluate", "--sim-suite", "1", "--filters", "madgwick", "--motion", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0
    head, _, table = out.partition("External acceleration per trial")
    assert "σ_e g" in table and "1 trials: σ_e" in table
    assert "σ_m rad" in table and "1 trials: σ_m" in table
    assert "zero-DC σ g" in table and "The zero-DC model per motion group" in table


def test_a_trial_without_a_usable_reference_has_no_motion_figures():
    """No finite reference on a scored sample: nothing to read the acceleration off — NaN
    figures and 0 samples, not a number made up from zeros."""
    trial, _ = _trial(0.3, 0.2, seconds=20.0)
    trial.quat_ref_enu[:] = np.nan
    got = trial_motion(trial)
    assert got["samples"] == 0
    assert all(np.isnan(got[k]) for k in ("rms_g", "mean_g", "sigma_g", "tau_s"))


def _mag_trial(sigma_rad, tau_s, seconds=600.0, seed=3, offset_rad=2.5):
    """The earth field (ENU, dip 60°) turned about the vertical by a constant (the reference's
    yaw zero, unknowable) plus a Gauss–Markov angle, seen from a body turning all the while."""
    trial, _ = _trial(0.05, 0.1, seconds=seconds, seed=seed)
    n = len(trial.acc)
    angle = offset_rad + _gm(n, sigma_rad, tau_s, np.random.default_rng(seed + 1), axes=1)[:, 0]
    horizontal, down = np.cos(np.radians(60.0)), -np.sin(np.radians(60.0))
    field = np.stack([horizontal * np.sin(angle), horizontal * np.cos(angle),
                      np.full(n, down)], axis=1) * 48.0
    trial.mag = quat_rotate(quat_conj(trial.quat_ref_enu), field)
    return trial, angle - offset_rad


@pytest.mark.parametrize(("sigma", "tau"), [(0.05, 0.2), (0.3, 2.0)])
def test_the_magnetometer_fit_recovers_a_known_turning_of_the_field(sigma, tau):
    trial, angle = _mag_trial(sigma, tau)
    got = trial_motion(trial)
    assert got["mag_sigma_rad"] == pytest.approx(sigma, rel=0.15)
    assert got["mag_tau_s"] == pytest.approx(tau, rel=0.25)
    rms = np.degrees(np.sqrt(np.mean((angle - angle.mean()) ** 2)))
    assert got["mag_rms_deg"] == pytest.approx(rms, rel=0.02)


def test_the_heading_error_is_the_turn_of_the_field_about_its_mean_across_the_wrap():
    """The constant part (offset 179°, so the azimuth wraps at ±180° as it turns) is removed; what
    is left is the turning itself, sample by sample, whatever the body does."""
    trial, angle = _mag_trial(0.1, 1.0, seconds=60.0, offset_rad=np.radians(179.0))
    e, valid = magnetic_heading_error_rad(trial)
    assert valid.all()
    turn = angle - np.angle(np.exp(1j * angle).mean())
    assert np.abs(e - turn).max() < 1e-3


def test_a_trial_without_a_magnetometer_has_no_magnetometer_figures():
    trial, _ = _trial(0.3, 0.2, seconds=20.0)
    got = trial_motion(trial)
    assert got["samples"] == len(trial.acc)
    assert all(np.isnan(got[k]) for k in ("mag_rms_deg", "mag_sigma_rad", "mag_tau_s"))
