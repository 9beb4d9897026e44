"""What a Kalman variant claims about its attitude error: the covariance of its tilt (2 degrees of
freedom) and of its heading (1), and how that error is read off the truth.

The one place that reads it from a variant's state: the NEES check
(services/evaluate/consistency.py) compares it with the real error, and ``f.state()`` gives
its 1-σ as ``tilt_std_rad`` and ``heading_std_rad`` (published in FilterState). A variant
declares its claim with ``Variant(..., claim=...)``; one without (no covariance) claims
nothing.

- ``eskf``: the error ``δθ`` of ``q_true ⊗ q̂⁻¹`` (earth frame): tilt ``δθx, δθy`` against
  ``P[0:2, 0:2]``, heading ``δθz`` against ``P[2, 2]``;
- the DCM cascades (``ekf_dcm``, ``ekf_dcm_ext``): the error of row 3 (gravity in the body),
  ``c3_true − ĉ3``, projected on the plane normal to ĉ3 (its component along ĉ3 is second
  order), against ``P_tilt + E_tilt`` projected the same way; heading: the error of row 2
  along row 1 (a heading error turns row 2 towards row 1) against ``P_head + E_head``'s. ``E``
  is the error budget (services/estimate/error_budget.py), zero when it is off.

``tilt_std_rad`` is ``√trace`` of the tilt's 2×2 (the RMS tilt angle claimed), ``heading_std_rad``
``√`` of the heading's variance.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from triax.conventions import quat_conj, quat_multiply, quat_to_matrix, quat_to_rotvec


class AttitudeClaim(NamedTuple):
    #: (2, 2) covariance of the tilt error (rad²)
    tilt: np.ndarray
    #: variance of the heading error (rad²)
    heading: float
    #: q_true (body→earth, the variant's frame) → the tilt error (2,), rad, in the claim's basis
    tilt_error: Callable[[np.ndarray], np.ndarray]
    #: q_true → the heading error, rad
    heading_error: Callable[[np.ndarray], float]

    @property
    def tilt_std_rad(self) -> float:
        return math.sqrt(max(float(np.trace(self.tilt)), 0.0))

    @property
    def heading_std_rad(self) -> float:
        return math.sqrt(max(float(self.heading), 0.0))


def tangent(c) -> np.ndarray:
    """Two unit vectors normal to the unit vector c (and to each other), (2, 3)."""
    a = np.array([1.0, 0.0, 0.0]) if abs(c[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(c, a)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(c, u)])


def eskf(st) -> AttitudeClaim:
    P, q = st.P, np.asarray(st.quat, dtype=float)

    def err(q_true):
        return quat_to_rotvec(quat_multiply(np.asarray(q_true, dtype=float), quat_conj(q)))

    return AttitudeClaim(P[0:2, 0:2].copy(), float(P[2, 2]), lambda qt: err(qt)[0:2],
                         lambda qt: float(err(qt)[2]))


def rows(st) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A DCM cascade's estimated rows 3 (unit), 2, and 1 (unit, ``c2 × c3``): the tilt's error
    is read normal to the first, the heading's along the last."""
    c3 = st.x_tilt[0:3] / np.linalg.norm(st.x_tilt[0:3])
    c2 = np.array(st.x_head[0:3])
    c1 = np.cross(c2, c3)
    return c3, c2, c1 / np.linalg.norm(c1)


def tilt_covariance(st) -> np.ndarray:
    """KF1's whole claimed covariance (every state, the a_e states' too): its own and its
    error budget's."""
    return st.P_tilt + st.E_tilt


def dcm_rows(st) -> AttitudeClaim:
    P = tilt_covariance(st)
    P_head = st.P_head + st.E_head
    c3, c2, c1 = rows(st)
    T = tangent(c3)
    return AttitudeClaim(T @ P[0:3, 0:3] @ T.T, float(c1 @ P_head[0:3, 0:3] @ c1),
                         lambda qt: T @ (quat_to_matrix(qt)[2] - c3),
                         lambda qt: float(c1 @ (quat_to_matrix(qt)[1] - c2)))
