"""``ekf_dcm`` — two cascaded Kalman filters on rows 3 and 2 of the DCM (thesis §3 "DCM").

KF1 ``[c3, ω]`` fuses gyro and accelerometer; its accelerometer variance is switched up while
``|‖a/g‖² − 1|`` exceeds a threshold (acceleration present). KF2 ``[c2, ω]`` fuses gyro and the
tilt-compensated magnetometer, so magnetic disturbances cannot reach roll and pitch. The maths
lives in :mod:`..dcm_rows`.
"""

from __future__ import annotations

from pydantic import Field

from .. import claimed
from ..base import CommonParams, Variant
from ..dcm_rows import DERIVED, STATE, WORK, make_cascade


class DcmParams(CommonParams):
    """Noise model of the row filters. Variances of unit vectors are dimensionless."""

    gyro_noise_rad_s: float = Field(
        0.06668, gt=0, description="Gyro white-noise std per sample at noise_rate_hz (rad/s)."
    )
    ang_acc_psd: float = Field(
        56.23, gt=0, description="Spectral density of the angular acceleration driving ω, "
        "(rad/s²)²/Hz; large values let ω follow the gyro."
    )
    acc_noise_g: float = Field(
        0.7314, gt=0, description="Accelerometer std (g) outside detected acceleration, per sample "
        "at noise_rate_hz: sensor noise plus the unmodelled motion acceleration."
    )
    acc_dynamic_noise_g: float = Field(
        1.075, gt=0, description="Accelerometer std used while acceleration is detected (g)."
    )
    acc_threshold: float = Field(
        0.01, gt=0, description="Acceleration detected when |‖a/g‖² − 1| exceeds this."
    )
    mag_noise: float = Field(
        3.0, gt=0, description="Std of the measured DCM row 2 from the magnetometer (unit "
        "vector; ≈ heading noise in rad)."
    )
    mag_disturbed_noise: float = Field(
        30.0, gt=0, description="Std of that row while the field looks disturbed."
    )
    mag_dip_tol_deg: float = Field(
        5.0, gt=0, description="Disturbed when the field's dip differs this much from start (°)."
    )
    mag_norm_tol: float = Field(
        0.1, gt=0, description="Disturbed when |‖m‖/‖m₀‖ − 1| exceeds this."
    )
    acc_adaptive_gain: float = Field(
        0.0, ge=0, description="Adds gain·(‖a/g‖ − 1)² (low-passed) to the accelerometer "
        "variance: the norm deviation as a measure of external acceleration. 0 = off."
    )
    acc_adaptive_tau_s: float = Field(
        0.5, gt=0, description="Time constant of that low-pass (s)."
    )
    acc_nis_gate: float = Field(
        0.0, ge=0, description="Innovation gate on the accelerometer: a triple whose "
        "normalised innovation squared νᵀS⁻¹ν (χ² of 3 degrees of freedom when the model "
        "holds; state acc_nis) exceeds this is not fused (flag ACC_REJECTED); e.g. 11.34 "
        "rejects 1 % of consistent triples. 0 = off, the default: with the shipped "
        "variances the mean NIS is ≈ 0.05, so it never fires, and without the adaptive "
        "variance it does not make up for it (docs/accuracy.md, 2026-12-23). Not in the "
        "firmware's C port.")
    noise_rate_hz: float = Field(
        2000.0 / 7.0, ge=0, description="The sampling rate (Hz) at which the std's above "
        "hold: BROAD's 285.7 Hz, where they were tuned. At another rate the gyro's and the "
        "accelerometer's variances (gyro_noise_rad_s, acc_noise_g: white sensor noise, whose "
        "per-sample variance is density² × rate) are scaled by rate / noise_rate_hz, so the "
        "filter's confidence does not grow with its rate; the terms that stand for coloured "
        "errors (acc_dynamic_noise_g, the adaptive variance, mag_noise, "
        "mag_disturbed_noise) are per sample at any rate. 0: every std per sample.")
    # the error budget: the sensors' errors the filter does not model, which widen the covariance
    # it reports (P + E, services/estimate/error_budget.py) and change nothing else. Off here
    # (it makes the cost per sample about 4 ×); ekf_dcm_ext has it on
    budget_gyro_bias_rad_s: float = Field(
        0.0, ge=0, description="Std of the gyro bias left after the rest "
        "calibration (rad/s): the datasheet's bias instability. Reported covariance only.")
    budget_gyro_noise_rad_s_rthz: float = Field(
        0.0, ge=0, description="The gyro's noise density (rad/s/√Hz, the datasheet's): the "
        "reported covariance takes it as the noise the filter's gains met, not "
        "gyro_noise_rad_s (a tuning that stands for more). 0: the filter's own.")
    budget_gyro_scale: float = Field(
        0.0, ge=0, description="Std of the gyro's scale-factor error (fraction). "
        "Reported covariance only.")
    budget_acc_bias_g: float = Field(
        0.0, ge=0, description="Std of the accelerometer's bias (g): the "
        "datasheet's zero-g offset. Reported covariance only.")
    budget_platform_acc_g: float = Field(
        0.0, ge=0, description="Std of the platform's sustained acceleration per body axis "
        "(g): what lasts longer than the external-acceleration model's correlation (a "
        "vehicle's seconds of accelerating, braking, turning; 0 for a hand or a turntable). "
        "Reported covariance only.")
    budget_platform_acc_tau_s: float = Field(
        4.0, gt=0, description="Its correlation time (s): how long such a phase lasts.")
    budget_mag_err: float = Field(
        0.0, ge=0, description="Std of the error of the magnetometer's measured "
        "row 2 (≈ rad of heading): hard/soft-iron residuals. Reported covariance only.")
    budget_ang_acc_psd: float = Field(
        -1.0, allow_inf_nan=False, description="The white part of the body's angular "
        "acceleration that the reported covariance takes ((rad/s²)²/Hz), in place of "
        "ang_acc_psd (a tuning that lets ω follow the gyro): 0 for a rigid body, whose angular "
        "velocity is continuous, so "
        "that the row's error does not take ω's lag behind the gyro for a random walk. "
        "Negative: the filter's own; finite.")
    budget_mag_noise_gauss: float = Field(
        0.0, ge=0, description="The magnetometer's white noise, std per sample (gauss, the "
        "datasheet's RMS noise at its output rate): the reported covariance takes it as the "
        "noise of the measured row 2 (this over the field's horizontal norm), not mag_noise (a "
        "tuning that stands for the field's errors too). 0: the filter's own.")
    budget_mag_err_angle_rad: float = Field(
        1.0, ge=0, description="The rotation over which that error decorrelates "
        "(rad): a body-fixed error seen in the earth frame changes as the body turns. 0: "
        "constant.")
    budget_mag_delay_s: float = Field(
        0.0, ge=0, description="The magnetometer's latency behind the gyro, at "
        "most (s): the field seen is the body's that long ago. Reported covariance only.")
    init_tilt_std: float = Field(0.05, gt=0, description="Initial std of row 3 (≈ rad).")
    init_heading_std: float = Field(0.2, gt=0, description="Initial std of row 2 (≈ rad).")


_init, _update = make_cascade(False)
VARIANT = Variant("ekf_dcm", DcmParams, _init, _update, state=STATE, work=WORK,
                  derived=DERIVED, order=4, claim=claimed.dcm_rows,
                  summary="two cascaded KFs on DCM rows 3 (tilt, [c3, ω]) and 2 (heading, "
                  "[c2, ω]); accel variance switched up when |‖a/g‖² − 1| exceeds a threshold")
