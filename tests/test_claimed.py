"""What a Kalman variant's covariance claims of its attitude error (services/estimate/claimed.py):
the error read off the truth as the claim defines it, ``f.state()``'s σ, and how the claim
moves with what the filter knows."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_covariance_longrun import fast_motion
from triax.services.estimate import VARIANTS, make_filter
from triax.services.estimate import error_budget as B
from triax.services.estimate.variants.ekf_dcm_ext import DcmExtParams

from triax.conventions import quat_from_axis_angle, quat_multiply

RATE, N = 200.0, 2000
CLAIMING = ("eskf", "ekf_dcm", "ekf_dcm_ext")


@pytest.fixture(scope="module")
def motion():
    gyr, acc, mag, _ = fast_motion(N, RATE, seed=2)
    return gyr, acc, mag


def test_only_the_kalman_variants_claim_a_covariance():
    assert {n for n, v in VARIANTS.items() if v.claim is not None} == set(CLAIMING)
    st = make_filter("madgwick", RATE).state()
    assert "tilt_std_rad" not in st and "heading_std_rad" not in st


@pytest.mark.parametrize("name", CLAIMING)
def test_the_claims_error_is_a_tilt_for_a_horizontal_turn_and_a_heading_for_a_vertical_one(
        motion, name):
    """The truth turned from the estimate by δ about an earth axis: about north or east the
    tilt error is δ and the heading's 0, about down the heading's is ±δ and the tilt's 0."""
    f = make_filter(name, RATE)
    f.run(*motion)
    st = f.state()
    claim = VARIANTS[name].claim(st)
    q = np.asarray(st.quat)
    assert np.linalg.norm(claim.tilt_error(q)) < 1e-9 and abs(claim.heading_error(q)) < 1e-9
    d = 0.01
    for axis in ([1.0, 0, 0], [0, 1.0, 0]):
        qt = quat_multiply(quat_from_axis_angle(axis, d), q)
        assert np.linalg.norm(claim.tilt_error(qt)) == pytest.approx(d, rel=0.02)
        assert abs(claim.heading_error(qt)) < 0.02 * d
    qt = quat_multiply(quat_from_axis_angle([0, 0, 1.0], d), q)
    assert np.linalg.norm(claim.tilt_error(qt)) < 0.02 * d
    assert abs(claim.heading_error(qt)) == pytest.approx(d, rel=0.02)


@pytest.mark.parametrize("name", CLAIMING)
def test_the_state_gives_the_claims_sigma(motion, name):
    f = make_filter(name, RATE)
    f.run(*motion)
    st = f.state()
    claim = VARIANTS[name].claim(st)
    assert st.tilt_std_rad == pytest.approx(math.sqrt(np.trace(claim.tilt)))
    assert st.heading_std_rad == pytest.approx(math.sqrt(claim.heading))
    assert 0 < st.tilt_std_rad < 0.2 and 0 < st.heading_std_rad < 0.5


@pytest.mark.parametrize("name", CLAIMING)
def test_without_a_magnetometer_the_claimed_heading_stays_unknown(motion, name):
    """No magnetometer: the heading is unknown from the start (σ of a radian or more) and
    stays so (the DCM cascades' grows with the gyro's noise); with one it is a fraction of
    that."""
    gyr, acc, _ = motion
    f = make_filter(name, RATE)
    f.run(gyr[:400], acc[:400])
    early = f.state().heading_std_rad
    f.run(gyr[400:], acc[400:])
    late = f.state()
    assert early > 0.9 and late.heading_std_rad > 0.9
    if name != "eskf":  # eskf's starts at π and moves both ways (3.1 → 2.3 rad here)
        assert late.heading_std_rad > early
    g = make_filter(name, RATE)
    g.run(*motion)
    assert g.state().heading_std_rad < 0.5 * min(early, late.heading_std_rad)


def test_the_error_budget_widens_the_claim(motion):
    """ekf_dcm_ext's budget against none: the claim is P + E, and the sensors' errors widen it;
    the default's motion term (a rigid body's: no white angular acceleration, in place of
    ang_acc_psd's random walk) narrows that again."""
    runs = {}
    for key, params in (("on", {}), ("errors", {"budget_ang_acc_psd": -1.0}),
                        ("off", B.off(DcmExtParams))):
        f = make_filter("ekf_dcm_ext", RATE, params)
        f.run(*motion)
        runs[key] = f.state()
    for std in ("tilt_std_rad", "heading_std_rad"):
        on, errors, off = (getattr(runs[k], std) for k in ("on", "errors", "off"))
        assert errors > 1.2 * off and on < 0.97 * errors, std


@pytest.mark.parametrize("name", CLAIMING)
def test_no_claim_before_the_initial_rest_is_over(name):
    """Before running the state has no covariance worth reading (the DCM rows are zero, eskf's
    P unset): the σ is NaN, not a number computed from it."""
    st = make_filter(name, RATE).state()
    assert st.phase != "running"
    assert math.isnan(st.tilt_std_rad) and math.isnan(st.heading_std_rad)


def test_filter_state_carries_a_claim_only_within_its_bound():
    """What the schema cannot carry (NaN, or beyond STD_MAX_RAD: an unknown heading) goes out
    as None, so publishing never fails on it; a claim within the bound goes out as it is."""
    from triax.schemas.filter_state import STD_MAX_RAD
    from triax.services.estimate.service import _claimed

    assert _claimed(None) is None and _claimed(math.nan) is None
    assert _claimed(math.inf) is None and _claimed(1.01 * STD_MAX_RAD) is None
    assert _claimed(0.25) == 0.25 and _claimed(STD_MAX_RAD) == STD_MAX_RAD
