"""The DCM cascades' error budget (services/estimate/error_budget.py): the covariance of the error
that sensor errors the filter does not model cause.

Checked three ways: each kernel against the augmented covariance formed densely; a whole run
against finite differences (the same data run again with one sensor error added: the change of
the estimate is that error's sensitivity, and ``E`` must equal the sum of their outer products);
and the filter's estimate and own covariance, which the budget must not touch."""

from __future__ import annotations

import math

import numpy as np
import pydantic
import pytest
from test_covariance_longrun import fast_motion
from test_jacobians import _q_dense
from triax.services.estimate import claimed, dcm_rows, filter_class, make_filter
from triax.services.estimate import error_budget as B
from triax.services.estimate.variants.ekf_dcm_ext import DcmExtParams

from triax.conventions import GRAVITY_M_S2

OFF = B.off(DcmExtParams)
#: the sensors' noise (a consumer chip's: 0.01 °/s/√Hz, 0.3 mg/√Hz, 4 mG per sample), off by
#: default
NOISE = {"budget_gyro_noise_rad_s_rthz": 1.745e-4, "budget_acc_noise_g_rthz": 3e-4,
         "budget_mag_noise_gauss": 4e-3}
#: ekf_dcm_ext's defaults (ekf_dcm's are OFF), with the noise and a rigid body's motion
ON = {**{k: DcmExtParams.model_fields[k].default for k in OFF}, **NOISE,
      "budget_ang_acc_psd": 0.0, "budget_platform_acc_g": 0.05, "budget_ext_acc_g": 0.05}


def _spd(rng, n):
    a = rng.normal(size=(n, n))
    return a @ a.T / n + np.eye(n) * 0.1


@pytest.mark.parametrize("dq", [0.0, -40.0])
@pytest.mark.parametrize("n", [6, 9])
def test_predict_is_phi_e_phi_t_and_phi_d_lambda(n, dq):
    """``dq``: the motion's white angular acceleration less the filter's, added as the process
    noise it makes over the step (test_jacobians writes Q out independently)."""
    rng = np.random.default_rng(n)
    x = rng.normal(size=n)
    x[0:3] /= np.linalg.norm(x[0:3])
    dt, tau, d_mag, d_plat = 0.01, 0.1, 0.97, 0.99
    E, D, X = _spd(rng, n), rng.normal(size=(n, B.NP)), rng.normal(size=(n, 6))
    phi = dcm_rows.row_jacobian(x, dt, tau if n > 6 else math.inf)
    lam = np.ones(B.NP)
    lam[B.MAG_ERR:B.MAG_ERR + 3] = d_mag
    lam[B.PLATFORM:B.PLATFORM + 3] = d_plat
    want_e = phi @ E @ phi.T + _q_dense(x, dq, 0.0, dt)
    want_d, want_x = phi @ D * lam, phi @ X
    decay = math.exp(-dt / tau) if n > 6 else 1.0
    dcm_rows.budget_predict(x, E, D, X, np.zeros((3, 9)), dt, decay, d_mag, d_plat, dq)
    np.testing.assert_allclose(E, want_e, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(D, want_d, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(X, want_x, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dr", [0.0, -0.3])
@pytest.mark.parametrize("j, c1", [(-1, -1), (7, -1), (-1, B.DELAY), (8, B.GYRO_SCALE + 1)])
def test_scalar_update_is_the_augmented_covariance_through_the_gain(j, c1, dr):
    """``z = hᵀx + g0·p[c0] + g1·p[c1] + v`` fused with any gain w: the augmented error
    ``[x̃, p]`` goes through ``[[I − w hᵀ, −w gᵀ], [0, I]]``; E is its x block less the filter's
    own Joseph-form P, D its cross block. ``dr``: the noise v's variance is r + dr, while the
    filter's P takes r."""
    rng = np.random.default_rng(3 + j + c1)
    n, i, c0 = 9, 1, B.MAG_ERR + 1
    P, E, D = _spd(rng, n), 0.3 * _spd(rng, n), 0.2 * rng.normal(size=(n, B.NP))
    var = rng.uniform(0.5, 2.0, size=B.NP)
    g = np.zeros(B.NP)
    g[c0] = 1.3
    if c1 >= 0:
        g[c1] = -0.7
    h = np.zeros(n)
    h[i] = 1.0
    if j >= 0:
        h[j] = 1.0
    w, r = rng.normal(size=n) * 0.3, 0.4
    sigma = np.diag(var)
    # the whole error's covariance, formed densely
    ya = np.block([[P + E, D], [D.T, sigma]])
    t = np.block([[np.eye(n) - np.outer(w, h), -np.outer(w, g)],
                  [np.zeros((B.NP, n)), np.eye(B.NP)]])
    wa = np.concatenate([w, np.zeros(B.NP)])
    ya = t @ ya @ t.T + (r + dr) * np.outer(wa, wa)
    a = np.eye(n) - np.outer(w, h)
    p_after = a @ P @ a.T + r * np.outer(w, w)
    V = np.zeros((5, B.NP))
    B.budget_scalar(E, D, V, w, i, j, c0, g[c0], var[c0], c1, g[c1] if c1 >= 0 else 0.0,
                    var[c1] if c1 >= 0 else 0.0, False, dr)
    np.testing.assert_allclose(E, ya[:n, :n] - p_after, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(D, ya[:n, n:], rtol=1e-10, atol=1e-12)


def _joint(rng, n_self, n_other, other_sees_mag=True):
    """A valid joint covariance of [this filter's error, p, the other's error], split into
    (own P, E, D, Σ, X = cov(self, other), other's P + E, other's D); Σ diagonal, one variance
    per source (the three axes of a sensor alike, as the kernels take them). Not
    ``other_sees_mag``: the other is KF1, whose error the magnetometer's do not reach."""
    m = n_self + B.NP + n_other
    a = rng.normal(size=(m, m))
    Y = a @ a.T / m
    ps = slice(n_self, n_self + B.NP)
    Y[ps, ps] = 0.0
    if not other_sees_mag:
        Y[n_self + B.MAG_ERR:n_self + B.NP, n_self + B.NP:] = 0.0
        Y[n_self + B.NP:, n_self + B.MAG_ERR:n_self + B.NP] = 0.0
    Y += 2.0 * np.eye(m)
    Y[ps, ps] = np.diag(np.repeat(rng.uniform(2.0, 3.0, 6), [3, 3, 3, 3, 3, 1]))
    assert np.linalg.eigvalsh(Y).min() > 0.05
    s, o = slice(0, n_self), slice(n_self + B.NP, m)
    P = 0.5 * Y[s, s]
    return Y, P, Y[s, s] - P, Y[s, ps], Y[ps, ps], Y[s, o], Y[o, o], Y[o, ps]


def _through(Y, n_self, Wrows, hs, gs, gam=None, r=0.4):
    """Y after this filter's scalar updates (rows of W, h, g over p, and γ over the other's
    first three errors), each ``x̃ ← (I − w hᵀ) x̃ − w (gᵀp + γᵀy[0:3] + v)``, var(v) = r."""
    m = Y.shape[0]
    for t, (w, h, g) in enumerate(zip(Wrows, hs, gs, strict=True)):
        T = np.eye(m)
        T[:n_self, :n_self] -= np.outer(w, h)
        T[:n_self, n_self:n_self + B.NP] = -np.outer(w, g)
        if gam is not None:
            T[:n_self, n_self + B.NP:n_self + B.NP + 3] = -np.outer(w, gam[t])
        wa = np.zeros(m)
        wa[:n_self] = w
        Y = T @ Y @ T.T + r * np.outer(wa, wa)
    return Y


def _own_p(P, Wrows, hs):
    for w, h in zip(Wrows, hs, strict=True):
        a = np.eye(len(w)) - np.outer(w, h)
        P = a @ P @ a.T + 0.4 * np.outer(w, w)
    return P


@pytest.mark.parametrize("dr, platform", [(0.0, False), (-0.25, False), (0.0, True)])
@pytest.mark.parametrize("ext", [False, True])
def test_the_accelerometer_rows_carry_the_cross_covariance_with_the_heading(ext, dr, platform):
    """KF1's accelerometer rows: [x̃1, p, x̃2] through ``x̃1 ← (I − w hᵀ)x̃1 − w(b_t + a_t +
    v)``; E, D and X = cov(x̃1, x̃2) are its blocks (KF2's D, cov(x̃2, p), is what X changes
    with); the noise v of variance 0.4 + dr where the filter's P takes 0.4; ``platform``: the
    platform's sustained acceleration a_t too (else none: its variance 0)."""
    rng = np.random.default_rng(11 + ext)
    n = 9 if ext else 6
    Y, P, E, D, _, X, _, D2 = _joint(rng, n, 6)
    var = np.diag(Y[n:n + B.NP, n:n + B.NP])
    W = np.zeros((6, 9))
    W[3:6, :n] = 0.3 * rng.normal(size=(3, n))
    hs, gs = [], []
    for t in range(3):
        h = np.zeros(n)
        h[t] = 1.0
        if ext:
            h[6 + t] = 1.0
        g = np.zeros(B.NP)
        g[B.ACC_BIAS + t] = 1.0
        g[B.PLATFORM + t] = 1.0 if platform else 0.0
        hs.append(h)
        gs.append(g)
    want = _through(Y, n, W[3:6, :n], hs, gs, r=0.4 + dr)
    p_after = _own_p(P, W[3:6, :n], hs)
    V = np.zeros((5, B.NP))
    var_platform = var[B.PLATFORM] if platform else 0.0
    B.budget_acc(E, D, V, W, 6 if ext else -1, var[B.ACC_BIAS], var_platform, X, D2.copy(), dr)
    np.testing.assert_allclose(E, want[:n, :n] - p_after, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(D, want[:n, n:n + B.NP], rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(X, want[:n, n + B.NP:], rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("n1, dr", [(6, 0.0), (9, 0.0), (9, -0.25)])
@pytest.mark.parametrize("delay", [False, True])
def test_the_magnetometer_rows_take_the_tilt_error_as_the_measurement_saw_it(n1, delay, dr):
    """KF2's magnetometer rows: [x̃2, p, x̃1] through ``x̃2 ← (I − w hᵀ)x̃2 − w(m_t + g_t·δ +
    Γ[t]·x̃1[0:3] + v)``, with KF1's whole error's covariance, its D and X = cov(x̃2, x̃1);
    ``dr``: v's variance is the filter's plus dr."""
    rng = np.random.default_rng(20 + n1 + delay)
    Y, P, E, D, sigma, X, Y11, D1 = _joint(rng, 6, n1, other_sees_mag=False)
    P1 = 0.6 * Y11
    E1 = Y11 - P1
    var_err = sigma[B.MAG_ERR, B.MAG_ERR]
    var_delay = sigma[B.DELAY, B.DELAY] if delay else 0.0
    W = np.zeros((6, 6))
    W[3:6] = 0.3 * rng.normal(size=(3, 6))
    g_delay = rng.normal(size=3)
    gam = rng.normal(size=(3, 3))
    hs, gs = [], []
    for t in range(3):
        g = np.zeros(B.NP)
        g[B.MAG_ERR + t] = 1.0
        if delay:
            g[B.DELAY] = g_delay[t]
        hs.append(np.eye(6)[t])
        gs.append(g)
    want = _through(Y, 6, W[3:6], hs, gs, gam, r=0.4 + dr)
    V = np.zeros((5, B.NP))
    B.budget_mag(E, D, V, W, var_err, g_delay, var_delay, X, P1, E1, D1[:, :B.MAG_ERR].copy(),
                 gam, dr)
    np.testing.assert_allclose(E, want[:6, :6] - _own_p(P, W[3:6], hs), rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(D, want[:6, 6:6 + B.NP], rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(X, want[:6, 6 + B.NP:], rtol=1e-9, atol=1e-11)


def test_gamma_is_the_measured_rows_derivative_in_the_tilt():
    """Γ against finite differences of ``z(ĉ3) = (ĉ3 × m)/|ĉ3 × m|`` at ĉ3 = c3 − x̃1."""
    rng = np.random.default_rng(2)
    c3 = rng.normal(size=3)
    c3 /= np.linalg.norm(c3)
    mag = rng.normal(size=3) * 40.0

    def z_of(c):
        u = np.cross(c, mag)
        return u / np.linalg.norm(u)

    z = z_of(c3)
    nh = np.linalg.norm(mag - (mag @ c3) * c3)
    gam = np.zeros((3, 3))
    B.budget_gamma(gam, mag, z, nh)
    eps = 1e-7
    fd = np.stack([(z_of(c3 - eps * e) - z_of(c3 + eps * e)) / (2 * eps) for e in np.eye(3)],
                  axis=1)
    np.testing.assert_allclose(gam, fd, rtol=1e-6, atol=1e-8)


RATE, N = 200.0, 6000


@pytest.fixture(scope="module")
def motion():
    gyr, acc, mag, _ = fast_motion(N, RATE, seed=4)
    return gyr, acc, mag


def _run(name, gyr, acc, mag, **params):
    """The run with ``params`` over a budget off; budget fields the variant has not (ekf_dcm:
    the accelerometer's noise density) left out."""
    fields = filter_class(name).Params.model_fields
    f = make_filter(name, RATE, {k: v for k, v in {**OFF, **params}.items()
                                 if k in fields or k not in OFF})
    q = f.run(gyr, acc, mag).quat
    return q, f.state()


#: a small error of each source, and how it is added to the sensors (sensitivity: linear in it)
SOURCES = {
    "gyro bias": ("budget_gyro_bias_rad_s", 2e-4,
                  lambda g, a, m, k, s: (g + s * np.eye(3)[k], a, m)),
    "gyro scale": ("budget_gyro_scale", 1e-3,
                   lambda g, a, m, k, s: (g * (1 + s * np.eye(3)[k]), a, m)),
    "accelerometer bias": ("budget_acc_bias_g", 2e-3,
                           lambda g, a, m, k, s: (g, a - s * GRAVITY_M_S2 * np.eye(3)[k], m)),
}


def _sensitivities(name, motion, source, **params):
    """(E of the run with the source's budget, Σ_k Δx_k Δx_kᵀ of the runs with the error added
    along each axis k), each as (tilt 2×2, heading) along the rows' tangents."""
    field, sigma, add = SOURCES[source]
    gyr, acc, mag = motion
    _, base = _run(name, gyr, acc, mag, **params)
    _, st = _run(name, gyr, acc, mag, **params, **{field: sigma})
    # the budget on also carries KF1's own noise error into KF2 (E_head's tilt term): the
    # same run with the source a thousand times smaller has that term alone
    _, floor = _run(name, gyr, acc, mag, **params, **{field: 1e-3 * sigma})
    c3, c2, c1 = claimed.rows(base)  # the rows the claim reads the errors along
    T = claimed.tangent(c3)
    want_tilt, want_head = np.zeros((2, 2)), 0.0
    for k in range(3):
        _, pert = _run(name, *add(gyr, acc, mag, k, sigma), **params)
        d3 = pert.x_tilt[0:3] / np.linalg.norm(pert.x_tilt[0:3]) - c3
        want_tilt += np.outer(T @ d3, T @ d3)
        want_head += (c1 @ (pert.x_head[0:3] - c2)) ** 2
    got = (T @ (st.E_tilt - floor.E_tilt)[0:3, 0:3] @ T.T,
           c1 @ (st.E_head - floor.E_head)[0:3, 0:3] @ c1)
    return got, (want_tilt, want_head)


@pytest.mark.parametrize("name", ["ekf_dcm", "ekf_dcm_ext"])
@pytest.mark.parametrize("source", list(SOURCES))
def test_the_tilt_budget_matches_finite_differences_of_a_whole_run(motion, name, source):
    """Within 20 %: the EKF's gains depend on its state, so an error's effect on the gain times
    a large innovation (this motion's acceleration bursts) is first order too, and a covariance
    analysis leaves it out — E is 1.07–1.14 × the finite differences here, the same at a tenth
    and ten times the error (so linear: not the step size)."""
    (got, _), (want, _) = _sensitivities(name, motion, source)
    assert np.trace(want) > 1e-12  # the error reaches the tilt at all
    assert 0.95 < np.trace(got) / np.trace(want) < 1.2
    np.testing.assert_allclose(got, want, rtol=0.2, atol=0.05 * np.trace(want))


@pytest.mark.parametrize("name", ["ekf_dcm", "ekf_dcm_ext"])
@pytest.mark.parametrize("source", list(SOURCES))
def test_the_heading_budget_matches_finite_differences_of_a_whole_run(motion, name, source):
    """The heading's E, the sensors' errors reaching it through KF2 and through the tilt KF1
    hands it (the accelerometer's bias only that way): within 35 %, E 1.10–1.27 × the finite
    differences here (before the tilt's path was carried: 0.5–0.8, and 0 for the accelerometer's
    bias). It inherits the tilt's excess (above) through the tilt compensation, and KF2's gains
    depend on its state as KF1's do."""
    (_, got), (_, want) = _sensitivities(name, motion, source)
    assert want > 1e-12
    assert 0.95 < got / want < 1.35


@pytest.mark.parametrize("source", ["gyro bias", "gyro scale"])
def test_the_heading_budget_of_kf2_alone_matches_finite_differences(motion, source):
    """KF2's own path, within 10 %: KF1 held to the accelerometer, where the gyro's errors do
    not reach the tilt."""
    pinned = {"acc_noise_g": 1e-6, "acc_adaptive_gain": 0.0, "acc_threshold": 1e9}
    (_, got), (_, want) = _sensitivities("ekf_dcm", motion, source, **pinned)
    assert want > 1e-12
    assert got == pytest.approx(want, rel=0.1)


@pytest.mark.parametrize("name", ["ekf_dcm", "ekf_dcm_ext"])
def test_the_budget_changes_no_estimate_and_no_own_covariance(motion, name):
    gyr, acc, mag = motion
    q_off, off = _run(name, gyr, acc, mag)
    q_on, on = _run(name, gyr, acc, mag, **ON)
    assert all(ON[k] != OFF[k] for k in OFF)  # every term on
    np.testing.assert_array_equal(q_on, q_off)
    np.testing.assert_array_equal(on.P_tilt, off.P_tilt)
    np.testing.assert_array_equal(on.P_head, off.P_head)
    assert not off.E_tilt.any() and not off.E_head.any()  # off: nothing carried
    assert np.trace(on.E_tilt[0:3, 0:3]) > 0 and np.trace(on.E_head[0:3, 0:3]) > 0
    # E alone may be negative where the sensor is quieter than the filter's variances; the
    # claimed covariance may not
    for P, E in ((on.P_tilt, on.E_tilt), (on.P_head, on.E_head)):
        np.testing.assert_allclose(E, E.T, atol=1e-15)
        assert np.linalg.eigvalsh(P + 0.5 * (E + E.T)).min() > -1e-12


def _matched_noise(d):
    """The densities whose per-sample variance at any rate is what the filter of parameters
    ``d`` fuses with (its gyro_noise_rad_s and acc_noise_g hold at noise_rate_hz, white:
    density² × f/2)."""
    k = math.sqrt(2.0 / d.noise_rate_hz)
    return {"budget_gyro_noise_rad_s_rthz": d.gyro_noise_rad_s * k,
            "budget_acc_noise_g_rthz": d.acc_noise_g * k}


@pytest.mark.parametrize("name", ["ekf_dcm", "ekf_dcm_ext"])
def test_the_sensor_noise_term_is_the_variance_the_filter_did_not_fuse_with(motion, name):
    """The noise densities replace the filter's own noise in the claim: the densities of its own
    variances change nothing (so the density's per-sample variance, its rate scaling and its
    sign are right; the accelerometer's adaptive and switched variances off, so that its
    variance is one number); quieter ones leave P and the estimate alone and shrink P + E — by
    5–10 % here: ekf_dcm's tilt covariance is mostly its accelerometer's (it has no
    accelerometer density: that variance is its external-acceleration model), ekf_dcm_ext's its
    a_e states' (the kernels' algebra: the tests above)."""
    gyr, acc, mag = motion
    plain = {"acc_adaptive_gain": 0.0, "acc_threshold": 1e9}
    d = filter_class(name).Params(**plain)
    own = _matched_noise(d)
    base = {**plain, "budget_gyro_bias_rad_s": 2e-4}  # a budget on, no noise term
    _, ref = _run(name, gyr, acc, mag, **base)
    q_same, same = _run(name, gyr, acc, mag, **base, **own)
    np.testing.assert_allclose(same.E_tilt, ref.E_tilt, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(same.E_head, ref.E_head, rtol=1e-9, atol=1e-14)
    quiet = {k: 0.1 * v for k, v in own.items()}
    q_quiet, st = _run(name, gyr, acc, mag, **base, **quiet)
    np.testing.assert_array_equal(q_quiet, q_same)
    np.testing.assert_array_equal(st.P_tilt, ref.P_tilt)
    ratio = (np.trace(st.P_tilt[0:3, 0:3] + st.E_tilt[0:3, 0:3])
             / np.trace(ref.P_tilt[0:3, 0:3] + ref.E_tilt[0:3, 0:3]))
    assert ratio < 0.97
    assert np.linalg.eigvalsh(st.P_tilt + st.E_tilt).min() > -1e-12


def _claims(st):
    return (np.trace(claimed.tilt_covariance(st)[0:3, 0:3]),
            np.trace(st.P_head[0:3, 0:3] + st.E_head[0:3, 0:3]))


@pytest.mark.parametrize("name", ["ekf_dcm", "ekf_dcm_ext"])
def test_the_magnetometer_noise_term_is_its_noise_over_the_horizontal_field(motion, name):
    """The magnetometer's noise per sample, over the field's horizontal norm, in place of
    mag_noise: the noise that gives mag_noise's variance (this motion's field is 0.201 G
    horizontal, its noise 3 mG, so the per-sample norm moves by ~1.5 %) leaves the claim within
    1 % (the rate or the norm wrong would not); a quieter one shrinks only the heading's."""
    gyr, acc, mag = motion
    d = filter_class(name).Params()
    base = {"budget_gyro_bias_rad_s": 2e-4}
    _, ref = _run(name, gyr, acc, mag, **base)
    matched = d.mag_noise * math.hypot(0.2, 0.02)
    q_same, same = _run(name, gyr, acc, mag, **base, budget_mag_noise_gauss=matched)
    np.testing.assert_allclose(_claims(same), _claims(ref), rtol=0.01)
    q_quiet, quiet = _run(name, gyr, acc, mag, **base, budget_mag_noise_gauss=0.1 * matched)
    np.testing.assert_array_equal(q_quiet, q_same)
    np.testing.assert_array_equal(quiet.P_head, ref.P_head)
    np.testing.assert_array_equal(quiet.E_tilt, ref.E_tilt)  # KF1 never sees the field
    assert _claims(quiet)[1] < 0.9 * _claims(ref)[1]
    assert np.linalg.eigvalsh(quiet.P_head + quiet.E_head).min() > -1e-12


@pytest.mark.parametrize("name", ["ekf_dcm", "ekf_dcm_ext"])
def test_the_motion_term_takes_the_white_angular_acceleration_it_is_given(motion, name):
    """``budget_ang_acc_psd``: the filter's own ang_acc_psd changes nothing; more widens both
    claims, none (a rigid body) narrows them, and nothing the filter estimates moves. NaN and
    infinity are refused (NaN would read as "the filter's own", infinity claim an infinite
    error)."""
    gyr, acc, mag = motion
    cls = filter_class(name).Params
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(pydantic.ValidationError, match="budget_ang_acc_psd"):
            cls(budget_ang_acc_psd=bad)
    d = cls()
    base = {"budget_gyro_bias_rad_s": 2e-4}
    _, ref = _run(name, gyr, acc, mag, **base)
    _, same = _run(name, gyr, acc, mag, **base, budget_ang_acc_psd=d.ang_acc_psd)
    np.testing.assert_array_equal(same.E_tilt, ref.E_tilt)
    np.testing.assert_array_equal(same.E_head, ref.E_head)
    _, more = _run(name, gyr, acc, mag, **base, budget_ang_acc_psd=2 * d.ang_acc_psd)
    q_none, none = _run(name, gyr, acc, mag, **base, budget_ang_acc_psd=0.0)
    q_ref, _ = _run(name, gyr, acc, mag, **base)
    np.testing.assert_array_equal(q_none, q_ref)
    np.testing.assert_array_equal(none.P_tilt, ref.P_tilt)
    for k in range(2):
        assert _claims(none)[k] < _claims(ref)[k] < _claims(more)[k]
    for P, E in ((none.P_tilt, none.E_tilt), (none.P_head, none.E_head)):
        assert np.linalg.eigvalsh(P + 0.5 * (E + E.T)).min() > -1e-12
    # the budget on with this field alone: a rigid body's claim, with no sensor error
    _, alone = _run(name, gyr, acc, mag, budget_ang_acc_psd=0.0)
    assert alone.E_head.any() and _claims(alone)[1] < _claims(none)[1]


@pytest.mark.parametrize("name", ["ekf_dcm", "ekf_dcm_ext"])
def test_a_sustained_platform_acceleration_is_an_accelerometer_bias_while_it_lasts(motion, name):
    """The platform's sustained acceleration reaches the accelerometer as its bias does: with
    a correlation time far beyond the run it is one (the bias's budget, whose finite
    differences the tests above check, to rounding); a shorter one carries less of it (the
    filter's own a_e model, and the rows' gain, average it out), and neither moves the
    estimate."""
    gyr, acc, mag = motion
    s = 0.02
    q_bias, bias = _run(name, gyr, acc, mag, budget_acc_bias_g=s)
    q_long, long = _run(name, gyr, acc, mag, budget_platform_acc_g=s,
                        budget_platform_acc_tau_s=1e12)
    _, short = _run(name, gyr, acc, mag, budget_platform_acc_g=s, budget_platform_acc_tau_s=0.5)
    np.testing.assert_array_equal(q_long, q_bias)
    for a, b in ((long.E_tilt, bias.E_tilt), (long.E_head, bias.E_head)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-12 * np.abs(b).max())
    assert 0 < np.trace(short.E_tilt[0:3, 0:3]) < 0.8 * np.trace(long.E_tilt[0:3, 0:3])


# ---------------------------------------------------------------------------------------------
# the platform's zero-DC external acceleration (budget_ext_acc_g): shaping states, not a column

def _shaping_dense(w0, var_a, dt):
    """F and Q of the critically damped shaping model, from the matrix exponential and the
    stationary covariance's identity (not the kernel's closed form)."""
    from scipy.linalg import expm

    F = expm(np.array([[0.0, 1.0], [-w0 * w0, -2.0 * w0]]) * dt)
    S = np.diag([var_a / w0**2, var_a])
    return F, S - F @ S @ F.T, S


def zero_dc_sequence(n, sigma, f0, rng, rate=RATE, axes=3):
    """``n`` samples (n × axes, g) of the platform's zero-DC acceleration, drawn from the exact
    discrete model of :func:`_shaping_dense` (independent of the kernels), started stationary:
    sample k is ``s_k[1]``, one step of F and Q between samples."""
    F, Q, S = _shaping_dense(2 * np.pi * f0, sigma**2, 1 / rate)
    lq, ls = np.linalg.cholesky(Q), np.linalg.cholesky(S)
    s = ls @ rng.normal(size=(2, axes))
    out = np.empty((n, axes))
    out[0] = s[1]
    for k in range(1, n):
        s = F @ s + lq @ rng.normal(size=(2, axes))
        out[k] = s[1]
    return out


def test_the_shaping_transition_is_the_exponential_and_keeps_the_stationary_covariance():
    w0, var_a, dt = 2 * np.pi * 0.7, 0.01, 0.004
    F, Q = np.zeros((2, 2)), np.zeros((2, 2))
    B.shaping_transition(F, Q, w0, var_a, dt)
    want_f, want_q, _ = _shaping_dense(w0, var_a, dt)
    np.testing.assert_allclose(F, want_f, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Q, want_q, rtol=1e-9, atol=1e-18)
    assert np.linalg.eigvalsh(Q).min() > 0  # a process noise: positive definite


def test_shaping_predict_is_the_augmented_system_with_the_truths_states():
    """``[x̃; s]`` stepped densely: ``x̃' = Φx̃ + G(M s + [0 1]w)``, ``s' = F s + w``; E is the
    joint covariance's x̃ block less what P took (ΦPΦᵀ + q_f on the a_e states), Ds its
    cross block, and X (with KF2's error) gains ``G M Dhᵀ`` while Dh steps to ``Dh Fᵀ``."""
    rng = np.random.default_rng(7)
    n, dt, tau, w0, var_a, var_model = 9, 0.005, 0.1, 2 * np.pi * 0.4, 0.004, 0.02
    x = rng.normal(size=n)
    x[0:3] /= np.linalg.norm(x[0:3])
    phi = dcm_rows.row_jacobian(x, dt, tau)
    decay = math.exp(-dt / tau)
    q_model = var_model * (1 - decay**2)
    E, X = _spd(rng, n), rng.normal(size=(n, 6))
    Ds, Dh = 0.01 * rng.normal(size=(n, 6)), 0.01 * rng.normal(size=(6, 6))
    F, Q, S = _shaping_dense(w0, var_a, dt)
    Fb, Qb, Sb = (np.kron(np.eye(3), m) for m in (F, Q, S))  # s = [u0, a0, u1, a1, u2, a2]
    G = np.zeros((n, 6))
    Mrow = F[1] - decay * np.array([0.0, 1.0])
    for t in range(3):
        G[6 + t, 2 * t:2 * t + 2] = Mrow  # G·M: the a_e rows driven by s
    C = np.zeros((n, 6))
    for t in range(3):
        C[6 + t, 2 * t + 1] = 1.0  # and by w through a
    A = np.block([[phi, G], [np.zeros((6, n)), Fb]])
    N = np.vstack([C, np.eye(6)])
    J = np.block([[E, Ds], [Ds.T, Sb]])
    Jn = A @ J @ A.T + N @ Qb @ N.T
    want_e = Jn[:n, :n].copy()
    want_e[6:9, 6:9] -= q_model * np.eye(3)
    want_x = phi @ X + G @ Dh.T
    got_e, got_ds, got_x, got_dh = phi @ E @ phi.T, phi @ Ds, phi @ X, Dh.copy()
    Fk, Qk = np.zeros((2, 2)), np.zeros((2, 2))
    B.shaping_transition(Fk, Qk, w0, var_a, dt)
    B.shaping_predict(got_e, got_ds, got_x, got_dh, Fk, Qk, 6, decay, w0, var_a, q_model)
    np.testing.assert_allclose(got_e, want_e, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got_ds, Jn[:n, n:], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got_x, want_x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got_dh, Dh @ Fb.T, rtol=1e-9, atol=1e-12)


def _zero_dc_runs(f0, runs, n=4000, sigma=0.005, seed=1):
    """``(claim, Monte Carlo)``, each (tilt 2×2, heading): the claim's share of the platform's
    acceleration (the run with it less the run claiming none: linear) against the spread of
    runs with realisations of it added to the accelerometer (drawn from the exact discrete
    model of :func:`_shaping_dense`, independent of the kernels), about the run without."""
    gyr, acc, mag, _ = fast_motion(n, RATE, seed=4)
    base = {"gyro_bias_from_rest": False, "acc_adaptive_gain": 0.0}  # linear in the error
    on = {**base, "budget_ext_acc_g": sigma, "budget_ext_acc_hz": f0}
    _, st = _run("ekf_dcm_ext", gyr, acc, mag, **on)
    _, none = _run("ekf_dcm_ext", gyr, acc, mag, **{**on, "budget_ext_acc_g": 0.0})
    _, plain = _run("ekf_dcm_ext", gyr, acc, mag, **base)
    c3, c2, c1 = claimed.rows(plain)
    T = claimed.tangent(c3)
    claim = (T @ (st.E_tilt - none.E_tilt)[0:3, 0:3] @ T.T,
             c1 @ (st.E_head - none.E_head)[0:3, 0:3] @ c1)
    rng = np.random.default_rng(seed)
    tilt, head = np.zeros((2, 2)), 0.0
    for _ in range(runs):
        a = zero_dc_sequence(n, sigma, f0, rng)
        a[0] = 0.0  # the first sample initialises the filter, unperturbed
        _, p = _run("ekf_dcm_ext", gyr, acc - GRAVITY_M_S2 * a, mag, **base)
        d3 = p.x_tilt[0:3] / np.linalg.norm(p.x_tilt[0:3]) - c3
        tilt += np.outer(T @ d3, T @ d3) / runs
        head += (c1 @ (p.x_head[0:3] - c2)) ** 2 / runs
    return claim, (tilt, head)


@pytest.mark.parametrize("f0", [0.06, 1.0])
def test_the_zero_dc_acceleration_claim_matches_monte_carlo(f0):
    """A vehicle's slow return to rest (0.06 Hz) and a hand's (1 Hz), 400 realisations: the
    tilt's claim within 12 % of the runs' spread (measured: 0.97–1.02 ×; the sampling error of
    400 runs is ≈ 7 %), the heading's within 35 % (1.23–1.29 ×, as the other sources' heading
    budget against finite differences). Without KF2's covariance with the shaping states the
    heading's came out 1.9–2.9 ×."""
    (tilt, head), (want_tilt, want_head) = _zero_dc_runs(f0, runs=400)
    assert np.trace(want_tilt) > 1e-9
    assert 0.88 < np.trace(tilt) / np.trace(want_tilt) < 1.12
    assert 0.9 < head / want_head < 1.35


def test_a_zero_dc_platform_claims_less_tilt_than_the_first_order_model_of_its_size(motion):
    """The same RMS, without power at DC: the tilt's claim narrows (the filter's own model puts
    that RMS down to DC, where the tilt cannot tell it from gravity), the estimate is
    untouched, and a negative σ (the default) is the filter's own model."""
    gyr, acc, mag = motion
    sigma = DcmExtParams().ext_acc_std_g
    q_own, own = _run("ekf_dcm_ext", gyr, acc, mag)
    q_off, off = _run("ekf_dcm_ext", gyr, acc, mag, budget_ext_acc_g=-1.0, budget_ext_acc_hz=3.0)
    q_zdc, zdc = _run("ekf_dcm_ext", gyr, acc, mag, budget_ext_acc_g=sigma)
    np.testing.assert_array_equal(q_zdc, q_own)
    np.testing.assert_array_equal(off.E_tilt, own.E_tilt)
    tr = [np.trace((s.P_tilt + s.E_tilt)[0:3, 0:3]) for s in (own, zdc)]
    assert tr[1] < 0.7 * tr[0]
    with pytest.raises(pydantic.ValidationError, match="budget_ext_acc_hz"):
        DcmExtParams(budget_ext_acc_hz=0.0)
