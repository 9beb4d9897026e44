"""triax.conventions against independent definitions (explicit matrices, the thesis's R_BE)."""

from __future__ import annotations

import numpy as np
import pytest

from triax import conventions as C

RNG_SEED = 20240611


def _random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _same_rotation(p, q, atol=1e-12):
    """q and −q are one rotation: compare |p·q| with 1."""
    dot = np.abs(np.sum(np.asarray(p) * np.asarray(q), axis=-1))
    return np.allclose(dot, 1.0, atol=atol)


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _thesis_rbe(roll, pitch, yaw):
    """R_BE exactly as written in the thesis notes."""
    cf, sf = np.cos(roll), np.sin(roll)
    ct, st = np.cos(pitch), np.sin(pitch)
    cp, sp = np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cp * ct, sf * st * cp - cf * sp, sf * sp + cf * cp * st],
            [sp * ct, sf * st * sp + cf * cp, cf * st * sp - cp * sf],
            [-st, ct * sf, cf * ct],
        ]
    )


def _random_euler(rng, n):
    roll = rng.uniform(-np.pi, np.pi, n)
    pitch = rng.uniform(np.radians(-89), np.radians(89), n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    return np.stack([roll, pitch, yaw], axis=1)


def test_quat_multiply_associative():
    rng = np.random.default_rng(RNG_SEED)
    p, q, r = (_random_quats(rng, 50) for _ in range(3))
    lhs = C.quat_multiply(C.quat_multiply(p, q), r)
    rhs = C.quat_multiply(p, C.quat_multiply(q, r))
    np.testing.assert_allclose(lhs, rhs, atol=1e-14)


def test_quat_multiply_inverse_and_identity():
    rng = np.random.default_rng(RNG_SEED + 1)
    q = _random_quats(rng, 50)
    ident = np.tile([1.0, 0, 0, 0], (50, 1))
    np.testing.assert_allclose(C.quat_multiply(q, C.quat_conj(q)), ident, atol=1e-14)
    np.testing.assert_allclose(C.quat_multiply(C.quat_conj(q), q), ident, atol=1e-14)
    np.testing.assert_allclose(C.quat_multiply(ident, q), q, atol=1e-15)
    np.testing.assert_allclose(C.quat_multiply(q, ident), q, atol=1e-15)


def test_quat_multiply_is_matrix_product():
    """R(p ⊗ q) = R(p)·R(q): the Hamilton product composes body→earth rotations."""
    rng = np.random.default_rng(RNG_SEED + 2)
    p, q = _random_quats(rng, 30), _random_quats(rng, 30)
    np.testing.assert_allclose(
        C.quat_to_matrix(C.quat_multiply(p, q)),
        C.quat_to_matrix(p) @ C.quat_to_matrix(q),
        atol=1e-14,
    )


def test_quat_rotate_matches_matrix_and_sandwich():
    rng = np.random.default_rng(RNG_SEED + 3)
    q = _random_quats(rng, 30)
    v = rng.normal(size=(30, 3))
    via_matrix = np.einsum("nij,nj->ni", C.quat_to_matrix(q), v)
    np.testing.assert_allclose(C.quat_rotate(q, v), via_matrix, atol=1e-13)
    vq = np.concatenate([np.zeros((30, 1)), v], axis=1)
    sandwich = C.quat_multiply(C.quat_multiply(q, vq), C.quat_conj(q))
    np.testing.assert_allclose(sandwich[:, 0], 0.0, atol=1e-13)
    np.testing.assert_allclose(sandwich[:, 1:], via_matrix, atol=1e-13)


def test_basic_axis_rotation_is_right_handed():
    """+90° about z takes body x to earth y (x north → east in NED)."""
    q = C.quat_from_axis_angle([0, 0, 1], np.pi / 2)
    np.testing.assert_allclose(C.quat_rotate(q, [1.0, 0, 0]), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(C.quat_to_matrix(q), _rz(np.pi / 2), atol=1e-15)


def test_euler_round_trip():
    rng = np.random.default_rng(RNG_SEED + 4)
    e = _random_euler(rng, 500)
    back = C.quat_to_euler(C.euler_to_quat(e))
    np.testing.assert_allclose(C.wrap_pi(back - e), 0.0, atol=1e-9)


def test_quat_euler_quat_round_trip():
    rng = np.random.default_rng(RNG_SEED + 5)
    q = _random_quats(rng, 500)
    assert _same_rotation(C.euler_to_quat(C.quat_to_euler(q)), q, atol=1e-9)


def test_matrix_quat_round_trip():
    rng = np.random.default_rng(RNG_SEED + 6)
    q = _random_quats(rng, 500)
    # include the branches of Shepperd's method: rotations by ~180° about each axis
    extra = np.array(
        [[0.0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0.01, 0.99, 0.1, 0], [0.01, 0, 0.2, 0.98]]
    )
    q = np.concatenate([q, C.quat_normalize(extra)])
    back = C.matrix_to_quat(C.quat_to_matrix(q))
    np.testing.assert_allclose(back, C.quat_canonical(q), atol=1e-12)
    assert np.all(back[:, 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), 1.0, atol=1e-14)
    m = C.quat_to_matrix(q)
    np.testing.assert_allclose(C.quat_to_matrix(C.matrix_to_quat(m)), m, atol=1e-12)


def test_quat_to_matrix_orthonormal():
    rng = np.random.default_rng(RNG_SEED + 7)
    m = C.quat_to_matrix(_random_quats(rng, 100))
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape),
                               atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-13)


def test_euler_is_zyx_and_matches_thesis_matrix():
    rng = np.random.default_rng(RNG_SEED + 8)
    for roll, pitch, yaw in _random_euler(rng, 100):
        r_q = C.quat_to_matrix(C.euler_to_quat([roll, pitch, yaw]))
        r_zyx = _rz(yaw) @ _ry(pitch) @ _rx(roll)
        np.testing.assert_allclose(r_q, r_zyx, atol=1e-13)
        np.testing.assert_allclose(r_q, _thesis_rbe(roll, pitch, yaw), atol=1e-13)


def test_euler_extraction_formulas():
    """roll = atan2(R32, R33), pitch = −asin(R31), yaw = atan2(R21, R11) of quat_to_matrix."""
    rng = np.random.default_rng(RNG_SEED + 9)
    q = _random_quats(rng, 200)
    r = C.quat_to_matrix(q)
    expected = np.stack(
        [np.arctan2(r[:, 2, 1], r[:, 2, 2]), -np.arcsin(r[:, 2, 0]),
         np.arctan2(r[:, 1, 0], r[:, 0, 0])],
        axis=1,
    )
    np.testing.assert_allclose(C.quat_to_euler(q), expected, atol=1e-12)


def test_euler_sign_examples():
    """Positive roll lowers the right wing: body y (right) gets a positive down component.
    Positive pitch raises the nose: body x gets a negative down component (NED)."""
    q_roll = C.euler_to_quat([np.radians(30), 0.0, 0.0])
    assert C.quat_rotate(q_roll, [0.0, 1.0, 0.0])[2] == pytest.approx(np.sin(np.radians(30)))
    q_pitch = C.euler_to_quat([0.0, np.radians(30), 0.0])
    assert C.quat_rotate(q_pitch, [1.0, 0.0, 0.0])[2] == pytest.approx(-np.sin(np.radians(30)))
    q_yaw = C.euler_to_quat([0.0, 0.0, np.radians(90)])
    np.testing.assert_allclose(C.quat_rotate(q_yaw, [1.0, 0, 0]), [0, 1, 0], atol=1e-15)


def test_quat_from_rotvec_and_axis_angle():
    rng = np.random.default_rng(RNG_SEED + 10)
    axis = rng.normal(size=(50, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0, np.pi, 50)
    q1 = C.quat_from_axis_angle(axis, angle)
    q2 = C.quat_from_rotvec(axis * angle[:, None])
    np.testing.assert_allclose(q1, q2, atol=1e-14)
    np.testing.assert_allclose(C.quat_angle(q1), angle, atol=1e-12)
    np.testing.assert_allclose(C.quat_from_rotvec(np.zeros(3)), [1, 0, 0, 0])
    # the rotation fixes its axis
    np.testing.assert_allclose(C.quat_rotate(q1, axis), axis, atol=1e-13)


def test_ned_enu_inverse_of_each_other():
    rng = np.random.default_rng(RNG_SEED + 11)
    q = _random_quats(rng, 100)
    assert _same_rotation(C.enu_to_ned(C.ned_to_enu(q)), q)
    assert _same_rotation(C.ned_to_enu(C.enu_to_ned(q)), q)


def test_ned_to_enu_axes():
    """Body x pointing north in NED points along +y (north) in ENU; down → −z (up)."""
    ident = np.array([1.0, 0, 0, 0])
    q_enu = C.ned_to_enu(ident)
    np.testing.assert_allclose(C.quat_rotate(q_enu, [1.0, 0, 0]), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(C.quat_rotate(q_enu, [0, 1.0, 0]), [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(C.quat_rotate(q_enu, [0, 0, 1.0]), [0, 0, -1], atol=1e-15)
    # a general attitude: the earth-frame image of every body vector is swapped x↔y, z negated
    rng = np.random.default_rng(RNG_SEED + 12)
    q = _random_quats(rng, 20)
    v = rng.normal(size=(20, 3))
    ned = C.quat_rotate(q, v)
    enu = C.quat_rotate(C.ned_to_enu(q), v)
    np.testing.assert_allclose(enu, np.stack([ned[:, 1], ned[:, 0], -ned[:, 2]], 1), atol=1e-13)


def test_wrap_pi_range():
    a = np.linspace(-20, 20, 4001)
    w = C.wrap_pi(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    k = (a - w) / (2 * np.pi)
    np.testing.assert_allclose(k, np.round(k), atol=1e-12)
    assert C.wrap_pi(np.pi) == pytest.approx(-np.pi)
    assert C.wrap_pi(0.5) == pytest.approx(0.5)


# -- ROS (REP-103/105: ENU earth, FLU body) → ours (NED, FRD) ------------------------------------


def test_ros_identity_faces_east_level():
    """A ROS body at the identity has x forward pointing east and z up: in ours it is level,
    heading 90° (east), and its FRD right axis points south."""
    q = C.ros_quat_to_ned(np.array([1.0, 0, 0, 0]))
    np.testing.assert_allclose(np.degrees(C.quat_to_euler(q)), [0, 0, 90], atol=1e-12)
    np.testing.assert_allclose(C.quat_rotate(q, [0, 1.0, 0]), [-1, 0, 0], atol=1e-15)  # south
    np.testing.assert_allclose(C.quat_rotate(q, [0, 0, 1.0]), [0, 0, 1], atol=1e-15)  # down


def test_ros_yaw_pitch_roll_signs():
    """REP-103's yaw is counter-clockwise from east seen from above, ours clockwise from north;
    its pitch about the left axis puts the nose down, ours about the right axis up."""
    yaw90 = C.quat_from_axis_angle([0, 0, 1.0], np.pi / 2)  # ROS: faces north
    np.testing.assert_allclose(np.degrees(C.quat_to_euler(C.ros_quat_to_ned(yaw90))), [0, 0, 0],
                               atol=1e-12)
    nose_down = C.quat_from_axis_angle([0, 1.0, 0], np.radians(20))  # ROS: +20° about y (left)
    np.testing.assert_allclose(np.degrees(C.quat_to_euler(C.ros_quat_to_ned(nose_down))),
                               [0, -20, 90], atol=1e-12)
    right_down = C.quat_from_axis_angle([1.0, 0, 0], np.radians(15))  # ROS: left side up
    np.testing.assert_allclose(np.degrees(C.quat_to_euler(C.ros_quat_to_ned(right_down))),
                               [15, 0, 90], atol=1e-12)


def test_ros_gravity_reading_is_ours():
    """REP-145: a level IMU at rest reads +9.81 on its z (up) axis; ours reads −9.81 on z
    (down): the accelerometer measures specific force, upwards."""
    np.testing.assert_allclose(C.ros_vector_to_frd([0.0, 0, 9.81]), [0, 0, -9.81])
    np.testing.assert_allclose(C.ros_vector_to_frd(C.ros_vector_to_frd([1.0, 2, 3])), [1, 2, 3])


def test_ros_mapping_keeps_every_world_vector():
    """For any attitude and body vector: the ROS earth image (ENU) of the FLU vector equals ours
    (NED) of the FRD vector, axes swapped; and back with quat_to_ros."""
    rng = np.random.default_rng(RNG_SEED + 13)
    q_ros = _random_quats(rng, 50)
    v_flu = rng.normal(size=(50, 3))
    enu = C.quat_rotate(q_ros, v_flu)
    ned = C.quat_rotate(C.ros_quat_to_ned(q_ros), C.ros_vector_to_frd(v_flu))
    np.testing.assert_allclose(ned, np.stack([enu[:, 1], enu[:, 0], -enu[:, 2]], 1), atol=1e-13)
    np.testing.assert_allclose(C.quat_rotate(C.ros_quat_to_enu(q_ros), C.ros_vector_to_frd(v_flu)),
                               enu, atol=1e-13)
    assert _same_rotation(C.quat_to_ros(C.ros_quat_to_ned(q_ros)), q_ros)
    assert _same_rotation(C.quat_to_ros(C.ros_quat_to_enu(q_ros), earth="ENU"), q_ros)
    with pytest.raises(ValueError, match="earth"):
        C.quat_to_ros(q_ros, earth="NWU")
