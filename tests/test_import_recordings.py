"""`triax import rosbag2|csv` → MCAP, and `triax replay` of it through real processes (an
estimator and the live evaluator on a loopback bus): the live evaluator scores the bag as
`triax evaluate --format rosbag2` does, on the same samples (the reference the import paired
with the IMU samples travels with their seq)."""

from __future__ import annotations

import json
import subprocess
import threading
import time

import numpy as np
import pytest
from recording_fixtures import (
    attitude,
    imu_msg,
    mag_msg,
    readings,
    reference_msgs,
    stamps,
    typestore,
    write_bag,
    write_csv,
)
from support import free_port, stop_processes, triax_cmd, wait_for
from triax.schemas import EvaluationStats, ReferenceAttitude, ServiceHealth, keys

from triax.bus import BusSettings, open_bus
from triax.cli import main
from triax.conventions import enu_to_ned, quat_to_ros, ros_vector_to_frd
from triax.recording import read_log

RIG = "imprec"
RATE, DURATION = 200.0, 10.0
#: The live estimator's dt comes from integer device times, the offline one's from float
#: seconds: one ulp apart. The Kalman variants give the same estimates to 1e-15 with either;
#: madgwick's differ by up to 1e-4 from sample 355 of this path on (measured, not traced).
VARIANT = "ekf_quaternion"
TOPICS = ["--imu-topic", "/imu/data", "--mag-topic", "/imu/mag", "--reference-topic", "/mocap"]


def _bag(path, storage="mcap"):
    ts = typestore()
    t = stamps(RATE, DURATION)
    gyr, acc, mag = readings(t)
    t_ref = stamps(100.0, DURATION, 0.0025)  # slower and offset: paired by slerp
    q_ros = quat_to_ros(attitude(t_ref), earth="ENU")
    return write_bag(path, {
        "/imu/data": ("sensor_msgs/msg/Imu", [
            (int(s), imu_msg(ts, s, ros_vector_to_frd(g), ros_vector_to_frd(a)))
            for s, g, a in zip(t, gyr, acc, strict=True)]),
        "/imu/mag": ("sensor_msgs/msg/MagneticField", [
            (int(s), mag_msg(ts, s, ros_vector_to_frd(m) * 1e-6)) for s, m in
            zip(t, mag, strict=True)]),
        "/mocap": ("geometry_msgs/msg/PoseStamped", [
            (int(s), reference_msgs(ts, "pose", s, q)) for s, q in zip(t_ref, q_ros,
                                                                        strict=True)]),
    }, storage), t


def _decoded(records, topic):
    return [m for r in records if r.topic == topic for m in r.messages()]


def test_import_writes_the_paired_reference_with_the_imu_seq(tmp_path, capsys):
    bag, t = _bag(tmp_path / "bag", "sqlite3")
    out = tmp_path / "x.mcap"
    assert main(["import", "rosbag2", str(bag), *TOPICS, "--rig", RIG, "-o", str(out)]) == 0
    io = capsys.readouterr()
    assert io.out.strip() == str(out)
    assert "1998 of 2000 IMU samples paired" in " ".join(io.err.split())
    records, reader = read_log(out)
    imu = _decoded(records, keys.imu(RIG))
    ref = _decoded(records, keys.reference(RIG))
    assert [m.seq for m in imu] == list(range(2000))
    assert [m.t_device_ns for m in imu] == list(t - t[0])
    assert imu[0].t_host_ns == t[0]  # a bag's stamps are wall-clock times: kept
    gyr, _, mag = readings(t)
    np.testing.assert_array_equal([m.gyr_rad_s for m in imu], gyr)
    np.testing.assert_allclose([m.mag_gauss for m in imu], mag * 0.01, rtol=1e-12)
    assert [m.seq for m in ref] == list(range(1, 1999))  # the first and last: no reference
    want = enu_to_ned(attitude(t[1:1999]))
    got = np.array([m.quat_wxyz for m in ref])
    dots = np.abs(np.sum(got * want, axis=1))
    assert np.degrees(2 * np.arccos(np.clip(dots, 0, 1))).max() < 0.01
    from mcap.reader import make_reader  # the file's metadata, read by the mcap library

    with open(out, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}["triax"]
    assert "1998 of 2000" in meta["pairing"] and meta["source"] == "rosbag2"
    assert reader.finalized


def test_import_csv_and_bad_input(tmp_path, capsys):
    t = stamps(RATE, 2.0)
    gyr, acc, _ = readings(t)
    path = write_csv(tmp_path / "b.csv", ["t_us", "gx", "gy", "gz", "ax", "ay", "az"],
                     [[(s - t[0]) / 1000, *g, *a] for s, g, a in zip(t, gyr, acc, strict=True)],
                     garbled_every=100)
    assert main(["import", "csv", str(path), "--gyr-unit", "rad/s", "--acc-unit", "m/s2", "-o",
                 str(tmp_path / "c.mcap")]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert "4 lines that do not fit the columns" in err and "no reference" in err
    records, _ = read_log(tmp_path / "c.mcap")
    assert len(_decoded(records, keys.imu("rig1"))) == len(t)
    bag, _ = _bag(tmp_path / "bag")
    assert main(["import", "rosbag2", str(bag), "--imu-topic", "/nope", "-o",
                 str(tmp_path / "n.mcap")]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "no topic '/nope' (--imu-topic); the bag holds: /imu/data (sensor_msgs/msg/Imu" in err
    assert not (tmp_path / "n.mcap").exists()


@pytest.mark.slow
def test_replayed_bag_is_scored_by_the_live_evaluator(tmp_path, capsys):
    bag, _ = _bag(tmp_path / "bag")
    out = tmp_path / "x.mcap"
    assert main(["import", "rosbag2", str(bag), *TOPICS, "--rig", RIG, "-o", str(out)]) == 0
    offline = tmp_path / "off.json"
    assert main(["evaluate", str(bag), "--format", "rosbag2", *TOPICS, "--filters", VARIANT,
                 "--quiet", "--json", str(offline)]) == 0
    capsys.readouterr()
    want = json.loads(offline.read_text())["trials"]["bag"][VARIANT]
    records, _ = read_log(out)
    n_ref = len(_decoded(records, keys.reference(RIG)))

    ep = f"tcp/127.0.0.1:{free_port()}"
    lock = threading.Lock()
    stats: list[EvaluationStats] = []
    health: dict[str, ServiceHealth] = {}
    refs: list[ReferenceAttitude] = []

    def on_health(m):
        with lock:
            health[m.service] = m

    bus = open_bus(BusSettings(listen=(ep,)))
    subs = [bus.subscribe(EvaluationStats, keys.evaluation(RIG, VARIANT), stats.append),
            bus.subscribe(ServiceHealth, keys.health(RIG, "*"), on_health),
            bus.subscribe(ReferenceAttitude, keys.reference(RIG), refs.append)]

    def common():
        return ["--rig", RIG, "--connect", ep, "--listen", f"tcp/127.0.0.1:{free_port()}",
                "--log-level", "warning"]

    procs = [subprocess.Popen(triax_cmd("estimate", "--variant", VARIANT, "--rate",
                                        str(RATE), *common())),
             subprocess.Popen(triax_cmd("evaluator", "--publish-hz", "5", *common()))]
    try:
        assert wait_for(lambda: {f"estimate-{VARIANT}", "evaluator"} <= set(health), 120), health
        time.sleep(1.5)  # the services' sessions find each other
        r = subprocess.run(triax_cmd("replay", str(out), "--speed", "max", "--connect", ep,
                                     "--wait", "1.0"), capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, r.stderr
        assert wait_for(lambda: stats and stats[-1].n_run >= n_ref, 20), \
            (stats[-1] if stats else None, n_ref)
    finally:
        stop_processes(procs)
        for s in subs:
            s.close()
        bus.close()
    s = stats[-1]
    assert s.n_run == n_ref == want["samples"] == 1998 and s.n_missing <= 2  # first, last
    assert len(refs) == n_ref
    live = {"total": s.run.total_deg, "heading": s.run.heading_deg,
            "incl": s.run.inclination_deg}
    off = {"total": want["total_rmse_deg"], "heading": want["heading_rmse_deg"],
           "incl": want["inclination_rmse_deg"]}
    for k in live:
        assert live[k] == pytest.approx(off[k], abs=1e-6), (live, off)
    with capsys.disabled():
        print(f"\nimport rosbag2 → replay → live evaluator: {s.n_run} samples, total "
              f"{live['total']:.4f}° (offline {off['total']:.4f}°)")
