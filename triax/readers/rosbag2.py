"""ROS 2 bags, read with ``rosbags`` (both storage plugins: sqlite3 ``.db3`` and ``.mcap``).

- IMU: a ``sensor_msgs/msg/Imu`` topic (``--imu-topic``; default the bag's only one):
  ``angular_velocity`` rad/s, ``linear_acceleration`` m/s², in the message's frame — FLU body
  axes (REP-103), turned into ours (FRD) by :func:`triax.conventions.ros_vector_to_frd`. Its
  ``orientation`` is not read.
- Magnetometer: a ``sensor_msgs/msg/MagneticField`` topic (``--mag-topic``, tesla → µT,
  FLU → FRD), held onto the IMU stamps (the latest at or before each); none: 6D.
- Reference (``--reference-topic``): the orientation of a ``geometry_msgs/msg/PoseStamped``,
  ``QuaternionStamped`` or ``TransformStamped``, a ``nav_msgs/msg/Odometry`` or the transforms
  of a ``tf2_msgs/msg/TFMessage`` to one child frame (``--reference-frame``). A ROS orientation
  is FLU body → ENU world (REP-103/105); :func:`triax.conventions.ros_quat_to_enu` makes it
  FRD body → ENU, the trial's frame.
- Time: the header stamps (``--stamps receive``: the bag's receive times), integer ns.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from triax.conventions import ros_quat_to_enu, ros_vector_to_frd
from triax.datasets import DatasetError, Trial

from .streams import build_trial

SUFFIXES = (".mcap", ".db3")
IMU = "sensor_msgs/msg/Imu"
MAG = "sensor_msgs/msg/MagneticField"
POSE = "geometry_msgs/msg/PoseStamped"
TRANSFORM = "geometry_msgs/msg/TransformStamped"
QUATERNION = "geometry_msgs/msg/QuaternionStamped"
TF = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
REFERENCE_TYPES = (POSE, TRANSFORM, QUATERNION, TF, ODOMETRY)
TESLA_TO_UT = 1e6


def trial_name(path: Path) -> str:
    return path.stem if path.is_file() else path.name


def find(path: Path) -> list[Path]:
    if path.is_file():
        if path.suffix.lower() not in SUFFIXES:
            raise DatasetError(f"{path}: a ROS 2 bag file ends in {' or '.join(SUFFIXES)}")
        return [path]
    if (path / "metadata.yaml").is_file():
        return [path]
    bags = sorted(p for p in path.iterdir()
                  if (p.is_dir() and (p / "metadata.yaml").is_file())
                  or (p.is_file() and p.suffix.lower() in SUFFIXES))
    if not bags:
        raise DatasetError(f"{path}: not a ROS 2 bag (no metadata.yaml, .mcap or .db3 file), "
                           "nor a directory of bags")
    return bags


class _Bag:
    """An open bag: its topics (name → type, message count) and messages."""

    def __init__(self, path: Path):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        try:
            self.reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self.reader.open()
        except Exception as exc:  # rosbags and its storage back ends raise several types
            raise DatasetError(f"{path}: not a readable ROS 2 bag ({exc})") from exc
        self.topics: dict[str, tuple[str, int]] = {}
        for c in self.reader.connections:
            typ, n = self.topics.get(c.topic, (c.msgtype, 0))
            self.topics[c.topic] = (typ, n + int(c.msgcount or 0))

    def close(self) -> None:
        self.reader.close()

    def listing(self) -> str:
        return "; ".join(f"{t} ({typ}, {n} messages)" for t, (typ, n) in sorted(
            self.topics.items())) or "no topics"

    def of_type(self, types: tuple[str, ...]) -> list[str]:
        return sorted(t for t, (typ, _) in self.topics.items() if typ in types)

    def topic(self, given: str | None, option: str, types: tuple[str, ...]) -> str:
        """The topic ``given`` for ``option``, checked: it exists, has a type of ``types``."""
        name = given if given in self.topics else f"/{given}" if f"/{given}" in self.topics \
            else None
        if name is None:
            raise DatasetError(f"{self.path}: no topic {given!r} ({option}); the bag holds: "
                               f"{self.listing()}")
        typ = self.topics[name][0]
        if typ not in types:
            raise DatasetError(f"{self.path}: {name} is {typ}; {option} needs "
                               f"{' or '.join(types)}")
        return name

    def messages(self, topic: str, stamps: str):
        """(stamp_ns, message) of a topic; a message that does not decode is counted."""
        cons = [c for c in self.reader.connections if c.topic == topic]
        self.undecodable = 0
        for con, t_recv, raw in self.reader.messages(connections=cons):
            try:
                msg = self.reader.deserialize(raw, con.msgtype)
            except Exception:  # a damaged message: counted, never fatal
                self.undecodable += 1
                continue
            yield (int(t_recv) if stamps == "receive" else None), msg


def _stamp(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _vec(v) -> tuple[float, float, float]:
    return (v.x, v.y, v.z)


def _quat(q) -> tuple[float, float, float, float]:
    return (q.w, q.x, q.y, q.z)


def _reference_samples(typ: str, msg):
    """(header, child frame or None, orientation) of one reference message."""
    if typ == POSE:
        yield msg.header, None, msg.pose.orientation
    elif typ == QUATERNION:
        yield msg.header, None, msg.quaternion
    elif typ == TRANSFORM:
        yield msg.header, msg.child_frame_id, msg.transform.rotation
    elif typ == ODOMETRY:
        yield msg.header, msg.child_frame_id, msg.pose.pose.orientation
    else:  # TF
        for tr in msg.transforms:
            yield tr.header, tr.child_frame_id, tr.transform.rotation


def _empty(bag: _Bag, topic: str) -> DatasetError:
    return DatasetError(f"{bag.path}: {topic} ({bag.topics[topic][0]}) holds no messages; the "
                        f"bag holds: {bag.listing()}")


def _read_imu(bag: _Bag, topic: str, stamps: str, notes: list[str]):
    t, gyr, acc, frame = [], [], [], None
    for recv, m in bag.messages(topic, stamps):
        t.append(_stamp(m.header) if recv is None else recv)
        gyr.append(_vec(m.angular_velocity))
        acc.append(_vec(m.linear_acceleration))
        frame = frame if frame is not None else m.header.frame_id
    _count_undecodable(bag, topic, notes)
    if not t:
        raise _empty(bag, topic)
    return (np.array(t, dtype=np.int64), ros_vector_to_frd(np.array(gyr)),
            ros_vector_to_frd(np.array(acc)), frame)


def _read_mag(bag: _Bag, topic: str, stamps: str, notes: list[str]):
    t, mag, frame = [], [], None
    for recv, m in bag.messages(topic, stamps):
        t.append(_stamp(m.header) if recv is None else recv)
        mag.append(_vec(m.magnetic_field))
        frame = frame if frame is not None else m.header.frame_id
    _count_undecodable(bag, topic, notes)
    if not t:
        raise _empty(bag, topic)
    return np.array(t, dtype=np.int64), ros_vector_to_frd(np.array(mag)) * TESLA_TO_UT, frame


def _read_reference(bag: _Bag, topic: str, child: str | None, stamps: str, notes: list[str]):
    typ = bag.topics[topic][0]
    rows: dict[str | None, list] = {}
    parents: set[str] = set()
    for recv, m in bag.messages(topic, stamps):
        for header, frame, q in _reference_samples(typ, m):
            rows.setdefault(frame, []).append((_stamp(header) if recv is None else recv,
                                               _quat(q)))
            parents.add(header.frame_id)
    _count_undecodable(bag, topic, notes)
    if not rows:
        raise _empty(bag, topic)
    frames = sorted(f for f in rows if f is not None)
    if child is not None and frames:
        if child not in rows:
            raise DatasetError(f"{bag.path}: {topic} has no transform to {child!r} "
                               f"(--reference-frame); its child frames: {', '.join(frames)}")
    elif len(rows) > 1:
        raise DatasetError(f"{bag.path}: {topic} carries transforms to several frames "
                           f"({', '.join(frames)}): choose one with --reference-frame")
    else:
        child = next(iter(rows))
    picked = rows[child]
    t = np.array([r[0] for r in picked], dtype=np.int64)
    q = ros_quat_to_enu(np.array([r[1] for r in picked], dtype=float))
    return t, q, child, sorted(parents)


def _count_undecodable(bag: _Bag, topic: str, notes: list[str]) -> None:
    if bag.undecodable:
        notes.append(f"{topic}: {bag.undecodable} messages that do not decode skipped")


def load(path: Path, options) -> Trial:
    bag = _Bag(path)
    try:
        return _load(bag, options)
    finally:
        bag.close()


def _load(bag: _Bag, options) -> Trial:
    notes: list[str] = []
    if options.imu_topic is None:
        imus = bag.of_type((IMU,))
        if len(imus) != 1:
            raise DatasetError(f"{bag.path}: {'no' if not imus else 'several'} {IMU} topics: "
                               f"give --imu-topic; the bag holds: {bag.listing()}")
        imu_topic = imus[0]
        notes.append(f"IMU: {imu_topic}, the bag's only {IMU} topic")
    else:
        imu_topic = bag.topic(options.imu_topic, "--imu-topic", (IMU,))
    mag_topic = bag.topic(options.mag_topic, "--mag-topic", (MAG,)) if options.mag_topic \
        else None
    ref_topic = bag.topic(options.reference_topic, "--reference-topic", REFERENCE_TYPES) \
        if options.reference_topic else None
    t_imu, gyr, acc, imu_frame = _read_imu(bag, imu_topic, options.stamps, notes)
    mag = t_mag = None
    if mag_topic:
        t_mag, mag, mag_frame = _read_mag(bag, mag_topic, options.stamps, notes)
        if mag_frame != imu_frame:
            notes.append(f"{mag_topic} is in frame {mag_frame!r}, {imu_topic} in {imu_frame!r}: "
                         "taken as the same axes (/tf_static is not read)")
    else:
        others = bag.of_type((MAG,))
        notes.append("no magnetometer: every filter runs 6D" + (
            f" (the bag has {', '.join(others)}: --mag-topic uses it)" if others else ""))
    t_ref = q_ref = None
    if ref_topic:
        t_ref, q_ref, child, parents = _read_reference(bag, ref_topic, options.reference_frame,
                                                       options.stamps, notes)
        body = "" if child == imu_frame else \
            f", and a body other than the IMU's axes ({imu_frame!r}) a constant mounting error"
        notes.append(f"reference {ref_topic}: the orientation of {child or 'its body'!r} in "
                     f"{' / '.join(map(repr, parents))}, taken as ENU (REP-103): a world frame "
                     f"whose x is not east shows as a constant heading error{body}; --align "
                     "removes them")
    else:
        notes.append(f"no reference (--reference-topic); the bag holds: {bag.listing()}")
    hint = " (try --stamps receive)" if options.stamps == "header" else ""
    return build_trial(trial_name(bag.path), t_imu_ns=t_imu, gyr=gyr, acc=acc, mag=mag,
                       t_mag_ns=t_mag, t_ref_ns=t_ref, q_ref_enu=q_ref,
                       tolerance_s=options.reference_tolerance_s, source=str(bag.path),
                       notes=notes, stamp_hint=hint)
