"""Foreign-format fixtures, written by independent makers: ROS 2 bags by ``rosbags`` (either
storage plugin), EuRoC folders and CSV files by the ``csv`` module. Never by triax's readers.

Also :func:`attitude` and :func:`readings`: a smooth attitude path (a function of absolute
time) with its exact IMU readings (gyro from the path, accelerometer = gravity, magnetometer =
an earth field), to build fixtures of any rate and offset.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from triax.conventions import GRAVITY_M_S2, quat_conj, quat_from_rotvec, quat_multiply, quat_rotate

#: Earth field in ENU, µT (north and down components: 20, 45).
MAG_ENU_UT = np.array([0.0, 20.0, -45.0])


T0_NS = 1_700_000_000_000_000_000


def stamps(rate_hz: float, duration_s: float, offset_s: float = 0.0) -> np.ndarray:
    """Integer ns stamps from T0_NS + offset at ``rate_hz``."""
    n = int(round(duration_s * rate_hz))
    return T0_NS + np.rint(offset_s * 1e9 + np.arange(n) * (1e9 / rate_hz)).astype(np.int64)


def _rotvec(t):
    return np.stack([0.6 * np.sin(0.7 * t), 0.4 * np.sin(1.1 * t + 1), 1.5 * np.sin(0.3 * t)], 1)


def attitude(t_ns) -> np.ndarray:
    """The path's body→ENU quaternion at the stamps (a function of absolute time)."""
    return quat_from_rotvec(_rotvec((np.asarray(t_ns) - T0_NS) * 1e-9))


def readings(t_ns):
    """Exact (gyro rad/s, acc m/s², mag µT) of the path at the stamps, body axes."""
    t = (np.asarray(t_ns) - T0_NS) * 1e-9
    h = 1e-6
    q0, q1 = quat_from_rotvec(_rotvec(t - h)), quat_from_rotvec(_rotvec(t + h))
    gyr = 2.0 * quat_multiply(quat_conj(q0), q1)[:, 1:] / (2 * h)  # body-frame rate
    qc = quat_conj(quat_from_rotvec(_rotvec(t)))
    n = t.shape[0]
    return (gyr, quat_rotate(qc, np.tile([0.0, 0.0, GRAVITY_M_S2], (n, 1))),
            quat_rotate(qc, np.tile(MAG_ENU_UT, (n, 1))))


# -- ROS 2 bags (rosbags) -------------------------------------------------------------------------


def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _time(ts, ns: int):
    return ts.types["builtin_interfaces/msg/Time"](sec=int(ns // 10**9), nanosec=int(ns % 10**9))


def _header(ts, ns: int, frame: str):
    return ts.types["std_msgs/msg/Header"](stamp=_time(ts, ns), frame_id=frame)


def _v3(ts, v):
    return ts.types["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _q(ts, q_wxyz):
    return ts.types["geometry_msgs/msg/Quaternion"](x=float(q_wxyz[1]), y=float(q_wxyz[2]),
                                                    z=float(q_wxyz[3]), w=float(q_wxyz[0]))


def imu_msg(ts, ns, gyr, acc, frame="imu_link"):
    z9 = np.zeros(9)
    return ts.types["sensor_msgs/msg/Imu"](
        header=_header(ts, ns, frame), orientation=_q(ts, [1.0, 0, 0, 0]),
        orientation_covariance=np.r_[-1.0, np.zeros(8)], angular_velocity=_v3(ts, gyr),
        angular_velocity_covariance=z9, linear_acceleration=_v3(ts, acc),
        linear_acceleration_covariance=z9)


def mag_msg(ts, ns, mag_t, frame="imu_link"):
    return ts.types["sensor_msgs/msg/MagneticField"](
        header=_header(ts, ns, frame), magnetic_field=_v3(ts, mag_t),
        magnetic_field_covariance=np.zeros(9))


def _point(ts):
    return ts.types["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0)


def reference_msgs(ts, typ: str, ns, q_wxyz, child="imu_link", parent="world"):
    """One message of a reference type (short name: pose, transform, tf, odometry, quaternion)."""
    T = ts.types
    h = _header(ts, ns, parent)
    if typ == "pose":
        pose = T["geometry_msgs/msg/Pose"](position=_point(ts), orientation=_q(ts, q_wxyz))
        return T["geometry_msgs/msg/PoseStamped"](header=h, pose=pose)
    if typ == "quaternion":
        return T["geometry_msgs/msg/QuaternionStamped"](header=h, quaternion=_q(ts, q_wxyz))
    tr = T["geometry_msgs/msg/Transform"](translation=_v3(ts, [0, 0, 0]), rotation=_q(ts, q_wxyz))
    stamped = T["geometry_msgs/msg/TransformStamped"](header=h, child_frame_id=child, transform=tr)
    if typ == "transform":
        return stamped
    if typ == "tf":  # the mocap body and an unrelated frame in the same message, as /tf has
        other = T["geometry_msgs/msg/TransformStamped"](
            header=h, child_frame_id="camera", transform=T["geometry_msgs/msg/Transform"](
                translation=_v3(ts, [0, 0, 0]), rotation=_q(ts, [0.0, 1, 0, 0])))
        return T["tf2_msgs/msg/TFMessage"](transforms=[stamped, other])
    if typ == "odometry":
        pose = T["geometry_msgs/msg/Pose"](position=_point(ts), orientation=_q(ts, q_wxyz))
        cov = T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
        tw = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=_v3(ts, [0, 0, 0]),
                                               angular=_v3(ts, [0, 0, 0])),
            covariance=np.zeros(36))
        return T["nav_msgs/msg/Odometry"](header=h, child_frame_id=child, pose=cov, twist=tw)
    raise ValueError(typ)


REF_TYPES = {"pose": "geometry_msgs/msg/PoseStamped",
             "transform": "geometry_msgs/msg/TransformStamped",
             "tf": "tf2_msgs/msg/TFMessage", "odometry": "nav_msgs/msg/Odometry",
             "quaternion": "geometry_msgs/msg/QuaternionStamped"}


def write_bag(path: Path, topics: dict[str, tuple[str, list[tuple[int, object]]]],
              storage: str = "sqlite3") -> Path:
    """``topics``: name → (msgtype, [(receive time ns, message), …]); written in time order."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = typestore()
    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    items = []
    with Writer(path, version=9, storage_plugin=plugin) as w:
        for name, (typ, msgs) in topics.items():
            con = w.add_connection(name, typ, typestore=ts)
            items += [(t, i, con, typ, m) for i, (t, m) in enumerate(msgs)]
        for t, _, con, typ, m in sorted(items, key=lambda x: (x[0], x[1])):
            w.write(con, t, ts.serialize_cdr(m, typ))
    return path


def storage_file(bag: Path) -> Path:
    """The bag folder's one storage file (.db3 or .mcap)."""
    return next(p for p in bag.iterdir() if p.suffix in (".db3", ".mcap"))


# -- EuRoC / ASL folders (csv module) --------------------------------------------------------------


def write_euroc(root: Path, t_imu_ns, gyr, acc, *, t_ref_ns=None, q_ref_wxyz=None,
                reference="state_groundtruth_estimate0", t_bs=None) -> Path:
    """An ASL folder: mav0/imu0/data.csv and, with a reference, mav0/<reference>/data.csv (and
    sensor.yaml with ``t_bs``, a 4×4 matrix, in EuRoC's OpenCV-flavoured YAML)."""
    imu = root / "mav0" / "imu0"
    imu.mkdir(parents=True)
    with open(imu / "data.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["#timestamp [ns]", "w_RS_S_x [rad s^-1]", "w_RS_S_y [rad s^-1]",
                    "w_RS_S_z [rad s^-1]", "a_RS_S_x [m s^-2]", "a_RS_S_y [m s^-2]",
                    "a_RS_S_z [m s^-2]"])
        for t, g, a in zip(t_imu_ns, gyr, acc, strict=True):
            w.writerow([int(t), *map(repr, map(float, g)), *map(repr, map(float, a))])
    _sensor_yaml(imu, np.eye(4))
    if t_ref_ns is not None:
        ref = root / "mav0" / reference
        ref.mkdir(parents=True)
        with open(ref / "data.csv", "w", newline="") as f:
            w = csv.writer(f)
            head = ["#timestamp", "p_RS_R_x [m]", "p_RS_R_y [m]", "p_RS_R_z [m]"]
            if reference != "leica0":
                head += ["q_RS_w []", "q_RS_x []", "q_RS_y []", "q_RS_z []"]
            if reference == "state_groundtruth_estimate0":
                head += [f"{k}_{a} []" for k in ("v_RS_R", "b_w_RS_S", "b_a_RS_S") for a in "xyz"]
            w.writerow(head)
            for i, t in enumerate(t_ref_ns):
                row = [int(t), 1.0, 2.0, 3.0]
                if reference != "leica0":
                    row += list(map(repr, map(float, q_ref_wxyz[i])))
                if reference == "state_groundtruth_estimate0":
                    row += [0.0] * 9
                w.writerow(row)
        if t_bs is not None:
            _sensor_yaml(ref, t_bs)
    return root


def _sensor_yaml(folder: Path, t_bs) -> None:
    rows = ",\n         ".join(", ".join(repr(float(v)) for v in r) for r in np.asarray(t_bs))
    (folder / "sensor.yaml").write_text(
        "%YAML:1.0\n# Sensor extrinsics wrt. the body-frame.\nsensor_type: imu\n"
        f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{rows}]\nrate_hz: 200\n")


# -- CSV (csv module) ------------------------------------------------------------------------------


def write_csv(path: Path, header: list[str] | None, rows, *, delimiter=",", before=(),
              garbled_every: int = 0) -> Path:
    """Rows of numbers (None or NaN cells are written empty); ``before``: lines ahead of the
    header (a banner); ``garbled_every``: a broken line after every that many rows."""
    with open(path, "w", newline="") as f:
        for line in before:
            f.write(line + "\n")
        w = csv.writer(f, delimiter=delimiter)
        if header:
            w.writerow(header)
        for i, r in enumerate(rows):
            w.writerow(["" if v is None or np.isnan(v) else repr(float(v))
                        for v in r])
            if garbled_every and (i + 1) % garbled_every == 0:
                f.write("0.1,0.2,garbage,,\n" if i % 2 else "\x00\x17\xff~~\n")
    return path
