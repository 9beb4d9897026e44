"""Alignment recovers known reference-frame and mounting rotations."""

from __future__ import annotations

import numpy as np
import pytest
from triax.services.evaluate.align import align, quat_average

from triax.conventions import (
    quat_angle,
    quat_conj,
    quat_from_axis_angle,
    quat_from_rotvec,
    quat_multiply,
    quat_normalize,
)


def _angle_deg(p, q):
    return float(np.degrees(quat_angle(quat_multiply(quat_conj(p), q))))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_q_E_and_q_S(seed):
    rng = np.random.default_rng(seed)
    n = 3000
    q_est = quat_normalize(rng.standard_normal((n, 4)))
    q_E = quat_from_axis_angle(rng.standard_normal(3), rng.uniform(0.2, 3.0))
    q_S = quat_from_axis_angle(rng.standard_normal(3), rng.uniform(0.2, 3.0))
    noise = quat_from_rotvec(np.radians(0.5) * rng.standard_normal((n, 3)))
    q_ref = quat_multiply(quat_multiply(quat_multiply(q_E, q_est), q_S), noise)
    a = align(q_est, q_ref)
    assert _angle_deg(a.q_E, q_E) < 0.1
    assert _angle_deg(a.q_S, q_S) < 0.1
    assert a.residual_deg == pytest.approx(0.5 * np.sqrt(3), rel=0.1)
    assert a.samples == 3000 and a.iterations >= 1
    np.testing.assert_allclose(quat_angle(quat_multiply(quat_conj(a.apply(q_est)), q_ref)).max(),
                               quat_angle(noise).max(), atol=np.radians(0.2))
    d = a.as_dict()
    assert set(d) == {"q_E", "q_S", "q_E_angle_deg", "q_S_angle_deg", "residual_deg"}


def test_subsampling_mask_and_nan():
    rng = np.random.default_rng(5)
    n = 20000
    q_est = quat_normalize(rng.standard_normal((n, 4)))
    q_E = quat_from_axis_angle([0, 0, 1], 0.7)
    q_S = quat_from_axis_angle([1, 0, 0], -0.4)
    q_ref = quat_multiply(quat_multiply(q_E, q_est), q_S)
    q_ref[::7] = np.nan
    mask = np.arange(n) % 3 != 0
    q_est_bad = q_est.copy()
    q_est_bad[~mask] = quat_normalize(rng.standard_normal((int((~mask).sum()), 4)))  # outliers
    a = align(q_est_bad, q_ref, mask, max_samples=2000)
    assert a.samples == 2000
    assert _angle_deg(a.q_E, q_E) < 1e-6 and _angle_deg(a.q_S, q_S) < 1e-6
    with pytest.raises(ValueError, match="at least 3"):
        align(q_est[:2], q_ref[:2])


def test_quat_average_sign_invariant():
    q = quat_from_axis_angle([0, 1, 0], np.radians([9.0, 10.0, 11.0]))
    q[1] *= -1
    np.testing.assert_allclose(quat_average(q), quat_from_axis_angle([0, 1, 0], np.radians(10.0)),
                               atol=1e-4)
