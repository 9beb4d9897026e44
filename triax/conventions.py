"""The project's conventions, defined once.

- Quaternions are scalar-first ``[w, x, y, z]`` and rotate body vectors into the earth frame
  (body→earth): ``v_earth = q ⊗ v_body ⊗ q*``.
- The earth frame is NED (x north, y east, z down) unless a name says ENU.
- Euler angles are the Z-Y-X sequence of the thesis: ``R_BE = Rz(yaw)·Ry(pitch)·Rx(roll)``, with
  roll = atan2(R32, R33), pitch = −asin(R31), yaw = atan2(R21, R11), in radians.
- SI units everywhere: rad/s, m/s², seconds. Magnetometers are used for their direction only.
- The accelerometer measures specific force: a sensor at rest reads +9.81 m/s² *upwards*.
- Body axes are the sensor's own; where a source names its body frame, ours is FRD (x forward,
  y right, z down). ROS (REP-103/105) uses ENU earth and FLU body (x forward, y left, z up):
  the ``ros_*`` functions below are the only place that mapping is made.

All functions accept a single quaternion ``(4,)`` or a batch ``(N, 4)``.
"""

from __future__ import annotations

import numpy as np

GRAVITY_M_S2 = 9.80665

_S = np.sqrt(0.5)
#: Rotation from NED to ENU coordinates (and its own inverse): x_E = y_N, y_E = x_N, z_E = −z_N.
Q_ENU_FROM_NED = np.array([0.0, _S, _S, 0.0])


# The Hamilton product as out[k] = Σ_m sign[k, m] · p[left[k, m]] · q[right[k, m]], the terms
# in the order of the written-out product (so the same sums, bit for bit): a few whole-array
# operations instead of sixteen products of views (the live evaluator multiplies small batches).
_QM_LEFT = np.array([[0, 1, 2, 3], [0, 1, 2, 3], [0, 1, 2, 3], [0, 1, 2, 3]])
_QM_RIGHT = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_QM_SIGN = np.array([[1.0, -1.0, -1.0, -1.0], [1.0, 1.0, 1.0, -1.0], [1.0, -1.0, 1.0, 1.0],
                     [1.0, 1.0, -1.0, 1.0]])


def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p ⊗ q``."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    return (p[..., _QM_LEFT] * q[..., _QM_RIGHT] * _QM_SIGN).sum(axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_canonical(q: np.ndarray) -> np.ndarray:
    """The same rotation with ``w ≥ 0`` (q and −q are one rotation)."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_average(q: np.ndarray, weights=None) -> np.ndarray:
    """Markley's average of the k quaternions of ``q`` (..., k, 4) → (..., 4), for many sets at
    once: the principal eigenvector of ``Σ wᵢ qᵢ qᵢᵀ`` (sign-invariant), w ≥ 0 (..., k)."""
    q = np.asarray(q, dtype=float)
    wq = q if weights is None else q * np.asarray(weights, float)[..., None]
    _, vecs = np.linalg.eigh(np.einsum("...ki,...kj->...ij", wq, q))
    return quat_canonical(vecs[..., :, -1])


def quat_from_axis_angle(axis, angle_rad) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle_rad, dtype=float)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def quat_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    rotvec = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(θ/2)/θ, with its limit 1/2 at θ → 0
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([np.cos(half), k * rotvec], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """The rotation vector (axis × angle, rad, angle in [0, π]) of unit quaternions (…, 4)."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = 2 * np.arctan2(s, q[..., :1])
    return np.where(s > 1e-15, ang / np.where(s > 1e-15, s, 1.0), 2.0) * v


def quat_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in radians, in [0, π]."""
    q = np.asarray(q, dtype=float)
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``q ⊗ v ⊗ q*``: a body vector into the earth frame."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Body→earth rotation matrix ``R`` (``v_earth = R @ v_body``)."""
    q = quat_normalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Rotation matrix → quaternion (Shepperd's method, w ≥ 0)."""
    m = np.asarray(m, dtype=float)
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, r in enumerate(flat):
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        if tr > 0:
            s = 2.0 * np.sqrt(1.0 + tr)
            out[i] = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s,
                      (r[1, 0] - r[0, 1]) / s]
        elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
            s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            out[i] = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s,
                      (r[0, 2] + r[2, 0]) / s]
        elif r[1, 1] > r[2, 2]:
            s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            out[i] = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s,
                      (r[1, 2] + r[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            out[i] = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s,
                      (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    out = quat_canonical(quat_normalize(out))
    return out.reshape(m.shape[:-2] + (4,))


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Z-Y-X Euler angles ``[roll, pitch, yaw]`` in radians (thesis §2)."""
    q = quat_normalize(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r31 = 2 * (x * z - w * y)
    r32 = 2 * (y * z + w * x)
    r33 = 1 - 2 * (x * x + y * y)
    r21 = 2 * (x * y + w * z)
    r11 = 1 - 2 * (y * y + z * z)
    out = np.empty(q.shape[:-1] + (3,))
    out[..., 0] = np.arctan2(r32, r33)
    out[..., 1] = -np.arcsin(np.clip(r31, -1.0, 1.0))
    out[..., 2] = np.arctan2(r21, r11)
    return out


def euler_to_quat(euler_rad: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quat_to_euler`: ``q = qz(yaw) ⊗ qy(pitch) ⊗ qx(roll)``."""
    e = np.asarray(euler_rad, dtype=float)
    cr, sr = np.cos(e[..., 0] / 2), np.sin(e[..., 0] / 2)
    cp, sp = np.cos(e[..., 1] / 2), np.sin(e[..., 1] / 2)
    cy, sy = np.cos(e[..., 2] / 2), np.sin(e[..., 2] / 2)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def ned_to_enu(q_ned: np.ndarray) -> np.ndarray:
    """Body→NED quaternion → body→ENU quaternion (the body frame is unchanged)."""
    return quat_multiply(Q_ENU_FROM_NED, q_ned)


def enu_to_ned(q_enu: np.ndarray) -> np.ndarray:
    """Body→ENU quaternion → body→NED quaternion (the body frame is unchanged)."""
    return quat_multiply(Q_ENU_FROM_NED, q_enu)


#: π about x: FRD body axes ↔ FLU body axes (y and z flip sign); the same rotation both ways.
Q_FLU_FROM_FRD = np.array([0.0, 1.0, 0.0, 0.0])
_FLU_FRD_SIGNS = np.array([1.0, -1.0, -1.0])


def ros_vector_to_frd(v_flu: np.ndarray) -> np.ndarray:
    """A body vector in ROS's FLU axes (an ``Imu``'s rates and accelerations, a
    ``MagneticField``) in FRD axes: ``(x, −y, −z)``. Its own inverse."""
    return np.asarray(v_flu, dtype=float) * _FLU_FRD_SIGNS


def ros_quat_to_enu(q_enu_flu: np.ndarray) -> np.ndarray:
    """A ROS orientation (FLU body → ENU, ``[w, x, y, z]``) as FRD body → ENU:
    ``q ⊗ Q_FLU_FROM_FRD`` (an FRD vector is first put in FLU axes, then rotated into ENU)."""
    return quat_multiply(q_enu_flu, Q_FLU_FROM_FRD)


def ros_quat_to_ned(q_enu_flu: np.ndarray) -> np.ndarray:
    """A ROS orientation (FLU body → ENU) as ours: FRD body → NED."""
    return enu_to_ned(ros_quat_to_enu(q_enu_flu))


def quat_to_ros(q: np.ndarray, earth: str = "NED") -> np.ndarray:
    """Inverse of :func:`ros_quat_to_ned` (``earth="NED"``) or :func:`ros_quat_to_enu`
    (``earth="ENU"``): an FRD body → earth quaternion as ROS's FLU body → ENU."""
    if earth not in ("NED", "ENU"):
        raise ValueError(f"earth must be 'NED' or 'ENU', got {earth!r}")
    q_enu = ned_to_enu(q) if earth == "NED" else np.asarray(q, dtype=float)
    return quat_multiply(q_enu, Q_FLU_FROM_FRD)  # Q_FLU_FROM_FRD is a half turn: its inverse ≡ it


def wrap_pi(angle_rad: np.ndarray) -> np.ndarray:
    """Wrap angles into [−π, π)."""
    return (np.asarray(angle_rad, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def wrap_deg(angle_deg):
    """Wrap angles in degrees into [−180°, 180°) (the one wrap of displayed errors)."""
    return (np.asarray(angle_deg, dtype=float) + 180.0) % 360.0 - 180.0
