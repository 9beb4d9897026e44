"""ROS 2 bags written by ``rosbags`` (sqlite3 and mcap storage) read as trials: every reference
type, the ROS frames made ours, and bad input (a missing topic, a wrong type, an empty topic,
stamps that go back)."""

from __future__ import annotations

import numpy as np
import pytest
from recording_fixtures import (
    REF_TYPES,
    attitude,
    imu_msg,
    mag_msg,
    readings,
    reference_msgs,
    stamps,
    storage_file,
    typestore,
    write_bag,
)
from triax.services.evaluate.cli import unscorable

from triax.cli import main
from triax.conventions import (
    quat_angle,
    quat_conj,
    quat_multiply,
    quat_to_euler,
    quat_to_ros,
    ros_quat_to_ned,
    ros_vector_to_frd,
)
from triax.datasets import DatasetError
from triax.readers import RecordingOptions, load_recordings

IMU_RATE, REF_RATE, DURATION = 100.0, 50.0, 6.0


def _angle_deg(a, b):
    return np.degrees(quat_angle(quat_multiply(quat_conj(a), b)))


def _bag_topics(ref_type="pose", imu_t=None, with_mag=True, ref_offset_s=0.003):
    """The path's IMU (FRD readings put in ROS's FLU axes), magnetometer (tesla) and reference
    (FRD→ENU made FLU→ENU) as ROS messages."""
    ts = typestore()
    recv = stamps(IMU_RATE, DURATION)  # the bag's receive times: in order
    t = recv if imu_t is None else imu_t  # the header stamps
    gyr, acc, mag = readings(t)
    topics = {"/imu/data": ("sensor_msgs/msg/Imu", [
        (int(r), imu_msg(ts, ti, ros_vector_to_frd(g), ros_vector_to_frd(a)))
        for r, ti, g, a in zip(recv, t, gyr, acc, strict=True)])}
    if with_mag:
        topics["/imu/mag"] = ("sensor_msgs/msg/MagneticField", [
            (int(r), mag_msg(ts, ti, ros_vector_to_frd(m) * 1e-6))
            for r, ti, m in zip(recv, t, mag, strict=True)])
    tr = stamps(REF_RATE, DURATION, ref_offset_s)
    q_ros = quat_to_ros(attitude(tr), earth="ENU")
    topics["/mocap/imu"] = (REF_TYPES[ref_type], [
        (int(ti), reference_msgs(ts, ref_type, ti, qi)) for ti, qi in zip(tr, q_ros, strict=True)])
    topics["/camera/info"] = ("std_msgs/msg/String", [])
    return topics, t


def _load(path, **opts):
    base = dict(imu_topic="/imu/data", mag_topic="/imu/mag", reference_topic="/mocap/imu")
    return load_recordings("rosbag2", path, RecordingOptions(**{**base, **opts}))


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("ref_type", sorted(REF_TYPES))
def test_every_reference_type_in_both_storages(tmp_path, storage, ref_type):
    topics, t = _bag_topics(ref_type)
    bag = write_bag(tmp_path / "bag", topics, storage)
    frame = {"reference_frame": "imu_link"} if ref_type == "tf" else {}
    for path in (bag, storage_file(bag)):  # the bag folder and its storage file alone
        (trial,) = _load(path, **frame)
        gyr, acc, mag = readings(t)
        np.testing.assert_allclose(trial.gyr, gyr, rtol=0, atol=1e-15)  # FLU → FRD: the path's
        np.testing.assert_allclose(trial.acc, acc, rtol=0, atol=1e-15)
        np.testing.assert_allclose(trial.mag, mag, rtol=1e-12)  # tesla → µT
        np.testing.assert_allclose(trial.timestamps_s, (t - t[0]) * 1e-9, atol=1e-12)
        assert trial.rate_hz == pytest.approx(IMU_RATE) and trial.t0_ns == t[0]
        p = trial.pairing
        assert p.reference_samples == int(REF_RATE * DURATION) and p.exact == 0
        assert p.paired == len(t) - 2 and p.outside == 2  # the first and last are outside it
        err = _angle_deg(trial.quat_ref_enu[trial.movement], attitude(t[trial.movement]))
        assert err.max() < 0.05, err.max()  # slerp over 20 ms of a smooth path
        assert trial.name == ("bag" if path == bag else path.stem)


def test_ros_frames_of_a_level_imu_facing_east(tmp_path):
    """Stated as ROS would, independently of our conversion: a level IMU at rest reads +9.81 on
    z (up), its pose the identity (x forward = east): ours reads −9.81 on z (down) and yaw 90°."""
    ts = typestore()
    t = stamps(100.0, 1.0)
    bag = write_bag(tmp_path / "b", {
        "/imu": ("sensor_msgs/msg/Imu", [(int(ti), imu_msg(ts, ti, [0.01, 0.02, 0.03],
                                                           [0.0, 0.0, 9.81])) for ti in t]),
        "/pose": ("geometry_msgs/msg/PoseStamped", [
            (int(ti), reference_msgs(ts, "pose", ti, [1.0, 0, 0, 0])) for ti in t])})
    (trial,) = load_recordings("rosbag2", bag, RecordingOptions(reference_topic="/pose"))
    np.testing.assert_allclose(trial.acc[0], [0, 0, -9.81])
    np.testing.assert_allclose(trial.gyr[0], [0.01, -0.02, -0.03])
    from triax.conventions import enu_to_ned

    euler = np.degrees(quat_to_euler(enu_to_ned(trial.quat_ref_enu[0])))
    np.testing.assert_allclose(euler, [0, 0, 90], atol=1e-9)
    np.testing.assert_allclose(enu_to_ned(trial.quat_ref_enu[0]),
                               ros_quat_to_ned(np.array([1.0, 0, 0, 0])), atol=1e-15)
    assert trial.mag is None and any("6D" in n for n in trial.notes)
    assert trial.pairing.exact == len(t)  # same stamps: no interpolation


def test_a_missing_topic_lists_what_the_bag_holds(tmp_path):
    topics, _ = _bag_topics()
    bag = write_bag(tmp_path / "bag", topics)
    with pytest.raises(DatasetError) as e:
        _load(bag, reference_topic="/vicon/pose")
    msg = str(e.value)
    assert "no topic '/vicon/pose' (--reference-topic)" in msg
    for name, typ in (("/imu/data", "sensor_msgs/msg/Imu"), ("/imu/mag",
                      "sensor_msgs/msg/MagneticField"), ("/mocap/imu",
                      "geometry_msgs/msg/PoseStamped"), ("/camera/info", "std_msgs/msg/String")):
        assert f"{name} ({typ}," in msg
    # without --reference-topic: read, but evaluate cannot score it, and says what there is
    (trial,) = _load(bag, reference_topic=None)
    why = unscorable(trial)
    assert "cannot score, no reference" in why and "/mocap/imu (geometry_msgs/msg/PoseStamped"\
        in why and "triax import still converts it" in why


def test_a_topic_of_the_wrong_type_is_refused(tmp_path):
    topics, _ = _bag_topics()
    bag = write_bag(tmp_path / "bag", topics)
    with pytest.raises(DatasetError, match=r"/imu/mag is sensor_msgs/msg/MagneticField; "
                       r"--imu-topic needs sensor_msgs/msg/Imu"):
        _load(bag, imu_topic="/imu/mag")
    with pytest.raises(DatasetError, match=r"/imu/data is sensor_msgs/msg/Imu; --reference-topic"
                       r" needs geometry_msgs/msg/PoseStamped or .*nav_msgs/msg/Odometry"):
        _load(bag, reference_topic="imu/data")  # also without its leading slash


def test_an_empty_topic_is_an_error_naming_it(tmp_path):
    topics, _ = _bag_topics()
    topics["/imu/mag"] = ("sensor_msgs/msg/MagneticField", [])
    bag = write_bag(tmp_path / "bag", topics, "mcap")
    with pytest.raises(DatasetError, match=r"/imu/mag \(sensor_msgs/msg/MagneticField\) holds no "
                       r"messages; the bag holds: .*/imu/data \(sensor_msgs/msg/Imu, 600"):
        _load(bag)


def test_tf_with_several_children_needs_the_frame(tmp_path):
    topics, _ = _bag_topics("tf")
    bag = write_bag(tmp_path / "bag", topics)
    with pytest.raises(DatasetError, match=r"several frames \(camera, imu_link\): choose one "
                       "with --reference-frame"):
        _load(bag)
    with pytest.raises(DatasetError, match=r"no transform to 'base' \(--reference-frame\); its "
                       "child frames: camera, imu_link"):
        _load(bag, reference_frame="base")


def test_stamps_that_go_back_are_skipped_and_counted(tmp_path):
    t = stamps(IMU_RATE, DURATION)
    t[200] = t[150]  # a header stamp 0.5 s back (a driver's clock step)
    topics, _ = _bag_topics(imu_t=t)
    bag = write_bag(tmp_path / "bag", topics)
    (trial,) = _load(bag)
    assert len(trial) == len(t) - 1 and np.all(np.diff(trial.timestamps_s) > 0)
    assert any("IMU: 1 sample with a stamp not later than the one before skipped (the first at "
               "sample 200)" in n for n in trial.notes)
    # the bag's receive times instead: in order, nothing skipped
    (trial,) = _load(bag, stamps="receive")
    assert len(trial) == len(t) and not any("not later" in n for n in trial.notes), trial.notes


def test_an_undecodable_message_is_counted(tmp_path):
    from rosbags.rosbag2 import Writer

    topics, _ = _bag_topics()
    bag = write_bag(tmp_path / "bag", topics)
    # a second bag whose IMU topic has one truncated message among good ones
    ts = typestore()
    good = topics["/imu/data"][1]
    with Writer(tmp_path / "bad", version=9) as w:
        con = w.add_connection("/imu/data", "sensor_msgs/msg/Imu", typestore=ts)
        for i, (t, m) in enumerate(good):
            raw = ts.serialize_cdr(m, "sensor_msgs/msg/Imu")
            w.write(con, t, raw[:20] if i == 7 else raw)
    (trial,) = load_recordings("rosbag2", tmp_path / "bad", RecordingOptions())
    assert len(trial) == len(good) - 1
    assert any("/imu/data: 1 messages that do not decode skipped" in n for n in trial.notes)
    assert bag.exists()


def test_evaluate_scores_a_bag_and_prints_the_tolerance(tmp_path, capsys):
    topics, _ = _bag_topics("odometry")
    bag = write_bag(tmp_path / "bag", topics, "mcap")
    out = tmp_path / "r.json"
    rc = main(["evaluate", str(bag), "--format", "rosbag2", "--imu-topic", "/imu/data",
               "--mag-topic", "/imu/mag", "--reference-topic", "/mocap/imu", "--filters",
               "madgwick", "--quiet", "--json", str(out), "--align"])
    text = capsys.readouterr()
    assert rc == 0, text.err
    assert "slerped between reference samples within ±30 ms" in " ".join(text.out.split())
    import json

    res = json.loads(out.read_text())
    rec = res["recordings"]["bag"]
    assert rec["pairing"]["paired"] == res["trials"]["bag"]["madgwick"]["samples"] == 598
    assert rec["pairing"]["tolerance_s"] == pytest.approx(0.03) and rec["magnetometer"]
    assert res["trials"]["bag"]["madgwick"]["inclination_rmse_deg"] < 2.0
    assert "alignment" in res  # --align works for a bag
    # no reference: cannot score (status 2 when nothing can), the topics listed
    rc = main(["evaluate", str(bag), "--format", "rosbag2", "--filters", "madgwick", "--quiet"])
    err = " ".join(capsys.readouterr().err.split())
    assert rc == 2 and "cannot score, no reference" in err and "/mocap/imu (nav_msgs/msg/Odometry" \
        in err
