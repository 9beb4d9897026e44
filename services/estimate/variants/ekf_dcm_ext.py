"""``ekf_dcm_ext`` — the thesis's final filter (§3.2, "improved EKF-DCM").

KF1 gains three external-acceleration states, ``x = [c3, ω, a_e]``, with the accelerometer model
``−f/g = c3 + a_e`` and ``a_e`` a first-order Gauss–Markov process (the thesis's
``ȧe = −ce·ae``, here ``ce = 1/τ`` in 1/s). KF2 (heading) is unchanged from ``ekf_dcm``.
"""

from __future__ import annotations

from pydantic import Field

from .. import claimed
from ..base import Variant
from ..dcm_rows import DERIVED_EXT, STATE_EXT, WORK, make_cascade
from .ekf_dcm import DcmParams


class DcmExtParams(DcmParams):
    # σ_e and τ are measured, not fitted: the medians over BROAD's 15 trials of the external
    # acceleration read off the reference (`triax evaluate --motion`, docs/accuracy.md); τ by
    # a version of the fit before it was committed — the committed one gives 0.092 s, which
    # scores the same (docs/accuracy.md, 2026-12-24)
    ext_acc_tau_s: float = Field(
        0.098, gt=0, description="Correlation time τ of the external acceleration (s)."
    )
    ext_acc_std_g: float = Field(
        0.158, gt=0, description="Stationary std of the external acceleration (g)."
    )
    acc_noise_g: float = Field(
        0.04902, gt=0, description="Accelerometer std (g) besides the external acceleration."
    )
    acc_adaptive_gain: float = Field(
        30.0, ge=0, description="As in ekf_dcm; on by default here."
    )
    acc_threshold: float = Field(
        1e9, gt=0, description="As in ekf_dcm; the external-acceleration states make the "
        "switch unnecessary, so it is off by default."
    )
    # ekf_dcm's noise fields, tuned for this variant with σ_e and τ held (triax tune --fix;
    # docs/accuracy.md, "How the shipped defaults were made")
    gyro_noise_rad_s: float = Field(0.1, gt=0, description="As in ekf_dcm.")
    ang_acc_psd: float = Field(56.23, gt=0, description="As in ekf_dcm.")
    acc_dynamic_noise_g: float = Field(1.0, gt=0, description="As in ekf_dcm.")
    mag_noise: float = Field(3.0, gt=0, description="As in ekf_dcm.")
    # the error budget on (ekf_dcm's fields): a consumer MEMS IMU's datasheet after the rest
    # calibration (the sim's "consumer" chip: bias instability 0.02 °/s, scale 1 %, zero-g offset
    # 30 mg, magnetometer delay 20 ms) and BROAD's median magnetometer heading error 0.1 rad
    # (docs/accuracy.md, 2026-12-24). Set them from your IMU's datasheet
    budget_gyro_bias_rad_s: float = Field(3.5e-4, ge=0, description="As in ekf_dcm; on here.")
    budget_gyro_scale: float = Field(0.01, ge=0, description="As in ekf_dcm; on here.")
    budget_acc_bias_g: float = Field(0.03, ge=0, description="As in ekf_dcm; on here.")
    budget_mag_err: float = Field(0.1, ge=0, description="As in ekf_dcm; on here.")
    budget_mag_delay_s: float = Field(0.02, ge=0, description="As in ekf_dcm; on here.")
    budget_ang_acc_psd: float = Field(
        0.0, allow_inf_nan=False, description="As in ekf_dcm; here 0, a rigid body's (no "
        "white angular acceleration).")
    budget_acc_noise_g_rthz: float = Field(
        0.0, ge=0, description="The accelerometer's noise density (g/√Hz): as "
        "budget_gyro_noise_rad_s_rthz, for acc_noise_g and its adaptive term — here, where "
        "the a_e states carry the external acceleration. (ekf_dcm has no such field: its "
        "accelerometer variance is its model of the external acceleration, not the sensor's "
        "noise.) 0: the filter's own.")
    budget_ext_acc_g: float = Field(
        -1.0, allow_inf_nan=False, description="The platform's external acceleration as the "
        "reported covariance takes it, RMS per body axis (g), in place of the a_e states' own "
        "model (ext_acc_std_g, ext_acc_tau_s: first order, with power down to DC, where the "
        "tilt cannot tell it from gravity): the acceleration of a velocity that returns to "
        "rest (a hand, a walker, an arm), with no power at DC; its spectrum peaks at "
        "budget_ext_acc_hz. Negative: the filter's own model; finite.")
    budget_ext_acc_hz: float = Field(
        1.0, gt=0, allow_inf_nan=False, description="Where that acceleration's spectrum "
        "peaks (Hz): a critically damped second-order return to rest at this frequency.")
    mag_disturbed_noise: float = Field(
        30.0, gt=0, description="As in ekf_dcm: ten times mag_noise, so a field judged "
        "disturbed (dip/norm) is all but ignored.")


_init, _update = make_cascade(True)
VARIANT = Variant("ekf_dcm_ext", DcmExtParams, _init, _update, state=STATE_EXT, work=WORK,
                  derived=DERIVED_EXT, order=5, claim=claimed.dcm_rows,
                  summary="KF1 with external-acceleration states [c3, ω, a_e], KF2 unchanged")
