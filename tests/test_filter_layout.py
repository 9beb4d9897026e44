"""The one declaration per variant: its parameters reach the kernels under their names, the
layout is generated from it, and every variant is found from its module alone."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest
from test_filters import RATE, TRUTH_EULER, euler_to_quat, random_motion, sensors
from triax.services.estimate import (
    PEERS,
    VARIANTS,
    Variant,
    error_budget,
    filter_class,
    make_filter,
)
from triax.services.estimate import kernels as K
from triax.services.estimate.jit import kernel
from triax.services.estimate.layout import Derived, Layout, Var

NAMES = list(VARIANTS)


def _perturbed(params, field: str):
    """A valid different value of ``field``."""
    value = getattr(params, field)
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    for new in (value * 0.5, value * 1.7 + 0.003, value + 0.01):
        if new == value:
            continue
        try:
            type(params)(**{field: new})
            return new
        except pydantic.ValidationError:
            continue
    raise AssertionError(f"no valid perturbation of {field}")


@pytest.mark.parametrize("name", NAMES)
def test_every_parameter_reaches_the_kernel_by_name(name):
    """Perturb each Params field: the kernel record shows the new value under the field's
    name, only the derived entries that depend on it change with it, and a compiled kernel
    reading the record by that name sees it."""
    base = make_filter(name, RATE)
    kp0 = base.kernel_params()
    params = base.params
    for field in type(params).model_fields:
        assert kp0[field] == pytest.approx(getattr(params, field)), field
        new = _perturbed(params, field)
        f = make_filter(name, RATE, {field: new})
        kp = f.kernel_params()
        assert kp[field] == pytest.approx(new), field
        changed = {k for k in kp if kp[k] != kp0[k]}
        derived = {d.name for d in VARIANTS[name].layout.derived}
        assert field in changed and changed - {field} <= derived, (field, changed)
        assert _read_param(f._buf, field) == pytest.approx(float(new))


_READERS = {}


def _read_param(buf, field):
    """A compiled function reading ``p.<field>`` (one per field; how a kernel reads it)."""
    if field not in _READERS:
        ns = {"kernel": kernel}
        exec(f"@kernel\ndef read(buf):\n    return buf[0].p.{field} * 1.0\n", ns)  # noqa: S102
        _READERS[field] = ns["read"]
    return _READERS[field](buf)


#: synthetic data on which every parameter has an effect: a rest (bias, rest thresholds), then
#: motion with external-acceleration bursts and a magnetic disturbance
def _rich_data(n=1600):
    rng = np.random.default_rng(51)
    _, gyr, acc, mag, q = random_motion(n, rng)
    gyr, acc, mag = gyr.copy(), acc.copy(), mag.copy()
    n_rest = 300
    q0 = euler_to_quat(TRUTH_EULER)
    a0, m0 = sensors(np.tile(q0, (n_rest, 1)), rng, 0.02, 0.002)
    gyr[:n_rest] = rng.normal(scale=0.002, size=(n_rest, 3)) + [0.01, -0.005, 0.004]
    acc[:n_rest], mag[:n_rest] = a0, m0
    acc[700:760] += [3.0, -2.0, 4.0]  # external acceleration
    mag[1000:1200] += [0.15, -0.1, 0.2]  # a magnet nearby
    t = np.arange(n) / RATE
    t[1400:] += 2.0  # a time jump
    return t, gyr, acc, mag


#: parameters whose effect needs a particular setting of another one
_NEEDS = {
    "acc_dynamic_noise_g": {"acc_threshold": 0.05},
    "mag_disturbed_noise": {"mag_disturbed_noise": 3.0},
    # (the dip/norm tests decide the magnetometer's weight only when the disturbed noise differs
    # from mag_noise: it does by default, 30 against 3)
    "acc_adaptive_tau_s": {"acc_adaptive_gain": 100.0},
    # eskf: the adaptive tilt trust's averaging time acts only with the adaptation on
    "tilt_adapt_tau_s": {"tilt_adapt_gain": 1.0},
    "rest_max_s": {"rest_max_s": 0.6},
    "rest_min_s": {"rest_min_s": 0.5},
    "mag_delay_s": {},
    # the magnetometer error's decorrelation matters when there is such an error (ekf_dcm: off)
    "budget_mag_err_angle_rad": {"budget_mag_err": 0.1},
    # and the platform acceleration's correlation when there is one (off by default)
    "budget_platform_acc_tau_s": {"budget_platform_acc_g": 0.05},
    # negative is off (ekf_dcm's default): from one white part to another
    "budget_ang_acc_psd": {"budget_ang_acc_psd": 10.0},
    # and the zero-DC platform acceleration's peak when it is on (ekf_dcm_ext: off)
    "budget_ext_acc_hz": {"budget_ext_acc_g": 0.05},
    # eskf: the initial bias std matters when no rest calibration has narrowed it
    "gyro_bias_std_rad_s": {"gyro_bias_from_rest": False},
    # its own rest detection works after the initial rest (without it, during that rest, which
    # is 1.5 s long)
    **{f"rest_{k}": {"gyro_bias_from_rest": False, "rest_detect_min_s": 0.5} for k in (
        "detect_tau_s", "detect_fast_tau_s", "detect_gyr_rad_s", "detect_acc_m_s2",
        "bias_noise_factor")},
    "rest_detect_min_s": {"gyro_bias_from_rest": False},
    # a low-pass so fast that it follows the noise detects rest where a threshold at the
    # noise's level does not
    "rest_detect_tau_s": {"gyro_bias_from_rest": False, "rest_detect_min_s": 0.5,
                          "rest_detect_gyr_rad_s": 0.004},
    # its magnet handling: the 2 s magnet of the data outlasts a short rejection, or is
    # accepted as a new field
    "mag_reject_factor": {"mag_max_reject_s": 0.2},
    "mag_new_field_s": {"mag_new_min_rate_rad_s": 0.0},
    "mag_new_min_rate_rad_s": {"mag_new_field_s": 0.5},
    # eskf: gravity only sets the shock gate's centre, which a tight gate makes matter here
    "gravity_m_s2": {"acc_shock_m_s2": 0.15},
}
_VALUES = {"rest_max_s": 0.8, "rest_min_s": 5.0, "mag_delay_s": 0.02, "max_dt_s": 5.0,
           "gravity_m_s2": 9.6, "rest_gyr_max_rad_s": 0.005, "rest_gyr_tol_rad_s": 0.001,
           "rest_acc_tol_m_s2": 0.004, "acc_threshold": 0.02, "mag_dip_tol_deg": 0.5,
           "mag_norm_tol": 0.01, "rate_tau_s": 0.01, "gyro_bias_clip_rad_s": 1e-4,
           "mag_delay_max_s": 1e-4, "mag_ref_tau_s": 0.05, "mag_max_reject_s": 0.5,
           "mag_new_field_s": 0.5, "mag_new_min_rate_rad_s": 100.0,
           "rest_detect_tau_s": 0.001, "rest_detect_gyr_rad_s": 0.003,
           "rest_detect_acc_m_s2": 0.01, "acc_shock_m_s2": 0.5, "rest_detect_fast_tau_s": 0.3,
           "budget_ext_acc_g": 0.05}


#: common parameters a variant does not use (it normalises the accelerometer): asserted to
#: have no effect, so that this list stays true
_UNUSED = {"gravity_m_s2": {"gauss_newton", "madgwick", "ekf_quaternion"}}


@pytest.mark.parametrize("name", NAMES)
def test_every_parameter_changes_the_output(name):
    t, gyr, acc, mag = _rich_data()
    cls = VARIANTS[name].Params
    for field in cls.model_fields:
        setup = {k: v for k, v in _NEEDS.get(field, {}).items() if k in cls.model_fields}
        f0 = make_filter(name, RATE, setup)
        base = f0.run(gyr, acc, mag, timestamps_s=t)
        value = _VALUES.get(field, _perturbed(cls(**setup), field))
        if field in setup and setup[field] == value:
            value = _perturbed(cls(**setup), field)
        f1 = make_filter(name, RATE, {**setup, field: value})
        out = f1.run(gyr, acc, mag, timestamps_s=t)
        if field in error_budget.FIELDS:  # the reported covariance, and nothing estimated
            np.testing.assert_array_equal(out.quat, base.quat)
            s0, s1 = f0.state(), f1.state()
            assert not (np.array_equal(s0.E_tilt, s1.E_tilt)
                        and np.array_equal(s0.E_head, s1.E_head)), field
        elif name in _UNUSED.get(field, ()):
            np.testing.assert_array_equal(out.quat, base.quat)
        else:
            assert np.abs(out.quat - base.quat).max() > 1e-9, field


def test_layout_from_declaration():
    class P(pydantic.BaseModel):
        a_s: float = 2.0
        n: int = 3
        on: bool = True

    lay = Layout([Var("x", 4, "a vector"), Var("M", (2, 3), "a matrix")], [Var("tmp", 2)], P,
                 [Derived("a2", lambda p: p.a_s ** 2, "square")])
    buf = lay.new_buffer(P())
    assert buf.dtype.names == ("s", "p", "w")
    assert buf["s"]["M"].shape == (1, 2, 3) and buf["s"]["x"].shape == (1, 4)
    assert lay.unpack_params(buf) == {"a_s": 2.0, "n": 3, "on": True, "a2": 4.0}
    assert buf["p"]["n"].dtype == np.int64 and buf["p"]["on"].dtype == np.bool_
    with pytest.raises(ValueError, match="duplicate"):
        Layout([Var("x", 1), Var("x", 2)], [], P)


def test_variants_and_peers_found_from_their_modules():
    assert list(VARIANTS)[:5] == ["gauss_newton", "madgwick", "ekf_quaternion", "ekf_dcm",
                                  "ekf_dcm_ext"]
    assert all(isinstance(v, Variant) and v.name == n for n, v in VARIANTS.items())
    assert {"vqf", "fusion", "ahrs_madgwick"} <= set(PEERS)
    assert filter_class("madgwick") is VARIANTS["madgwick"]
    with pytest.raises(KeyError, match="unknown filter"):
        filter_class("no_such")
    # every variant's own state is declared, after the driver's
    driver = [v.name for v in K.DRIVER_STATE]
    for v in VARIANTS.values():
        assert [x.name for x in v.layout.state_vars[:len(driver)]] == driver


def test_a_new_variant_is_one_declaration():
    """A variant written in a few lines (a gyro-only integrator) runs behind the interface."""

    @kernel
    def init(s, p, w, q, acc_mean, mag_mean, has_mag):
        s.q[:] = q

    @kernel
    def update(s, p, w, gyr, acc, mag, use_mag, dt):
        K.quat_integrate(s.q, gyr[0], gyr[1], gyr[2], dt)
        return 0

    from triax.services.estimate import CommonParams

    v = Variant("gyro_only_test", CommonParams, init, update)
    n = 200
    gyr = np.tile([0.0, 0.0, 0.5], (n, 1))
    acc, mag = sensors(np.tile([1.0, 0, 0, 0], (n, 1)))
    res = v(100.0, {"gyro_bias_from_rest": False}).run(gyr, acc, mag)
    yaw = res.euler_rad[-1, 2]
    assert yaw == pytest.approx(0.5 * (n - 1) / 100.0, rel=1e-9)
