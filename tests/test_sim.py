"""The virtual rig: physics checked independently of the model's own formulas, the error model
seeded, the encoder quantised, and the pty/TCP writers delivering every sample."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
import serial
from triax.services.ingest.adis16405 import decode_burst, quantisation_lsb
from triax.services.ingest.encoders import counts_to_rad
from triax.services.ingest.protocol import EncoderRecord, ImuRecord, RigStreamDecoder
from triax.services.ingest.sim import (
    EARTH_FIELD_GAUSS,
    SCENARIOS,
    ErrorModel,
    simulate,
)
from triax.services.ingest.sim_writer import PtySink, TcpSink, stream

from triax.conventions import (
    GRAVITY_M_S2,
    quat_angle,
    quat_conj,
    quat_from_rotvec,
    quat_multiply,
    quat_rotate,
)


def test_reproducible_with_seed_and_different_without():
    a = simulate("TN2-XYZ", 200, 2, seed=5)
    b = simulate("TN2-XYZ", 200, 2, seed=5)
    c = simulate("TN2-XYZ", 200, 2, seed=6)
    assert np.array_equal(a.words, b.words) and np.array_equal(a.q_mount, b.q_mount)
    assert not np.array_equal(a.words, c.words)
    assert np.array_equal(a.gyr_true, c.gyr_true) is False  # mount differs → sensor truth too
    assert np.allclose(a.quat_table, c.quat_table)  # the motion does not depend on the seed


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_scenario_runs_within_sensor_range(name):
    r = simulate(name, 100, 20, seed=1)
    assert len(r) == 2000
    assert np.all(np.abs(r.gyr) < np.deg2rad(350))  # ±300 °/s range (+ noise)
    assert np.all(np.abs(r.mag) < 2.5)
    # encoder truth within half a count of the table angles
    err = counts_to_rad(r.encoder_counts) - r.angles_rad
    assert np.all(np.abs(err) <= np.pi / 10000 + 1e-12)
    assert np.all((r.encoder_counts_raw >= 0) & (r.encoder_counts_raw < 65536))


def test_gyro_truth_integrates_to_the_attitude():
    r = simulate("TN2-AXYZ", 2000, 4, seed=2, errors=ErrorModel.none())
    q = r.quat_true_ned[0]
    dt = 1.0 / r.rate_hz
    for k in range(len(r) - 1):  # midpoint rule on q̇ = ½ q ⊗ ω
        q = quat_multiply(q, quat_from_rotvec(0.5 * (r.gyr_true[k] + r.gyr_true[k + 1]) * dt))
    err = quat_angle(quat_multiply(quat_conj(r.quat_true_ned[-1]), q))
    assert np.rad2deg(err) < 0.05


def test_specific_force_from_the_lever_arm_path():
    # independent check: differentiate the IMU's earth-frame position twice
    r = simulate("TN2-AX", 1000, 8, seed=3, errors=ErrorModel.none())  # 2 s rest + 6 s
    p = quat_rotate(r.quat_table, r.lever_arm_m)  # position of the IMU, NED, m
    dt = 1.0 / r.rate_hz
    a_n = (p[2:] - 2 * p[1:-1] + p[:-2]) / dt**2
    f_n = a_n - np.array([0, 0, GRAVITY_M_S2])
    f_s = quat_rotate(quat_conj(r.quat_true_ned[1:-1]), f_n)
    assert np.max(np.abs(f_s - r.acc_true[1:-1])) < 2e-3
    # the lever arm matters: this scenario has real external acceleration
    assert np.max(np.abs(np.linalg.norm(r.acc_true, axis=1) - GRAVITY_M_S2)) > 0.3


def test_static_truth_is_gravity_and_earth_field():
    r = simulate("TN2-S", 100, 1, seed=0, errors=ErrorModel.none())
    assert np.allclose(quat_rotate(r.quat_true_ned, r.acc_true), [0, 0, -GRAVITY_M_S2])
    assert np.allclose(quat_rotate(r.quat_true_ned, r.mag_true), EARTH_FIELD_GAUSS)
    incl = np.rad2deg(np.arctan2(EARTH_FIELD_GAUSS[2], np.hypot(*EARTH_FIELD_GAUSS[:2])))
    assert 50 < incl < 65 and 0.40 < np.linalg.norm(EARTH_FIELD_GAUSS) < 0.5
    assert np.allclose(r.gyr_true, 0)


def test_magnet_disturbance_only_for_part_of_tn2_m():
    r = simulate("TN2-M", 100, 20, seed=0, errors=ErrorModel.none())
    dev = np.linalg.norm(quat_rotate(r.quat_true_ned, r.mag_true) - EARTH_FIELD_GAUSS, axis=1)
    assert 0.2 < r.magnet_on.mean() < 0.4
    assert np.all(dev[~r.magnet_on] < 1e-12) and dev.max() > 0.1


def test_error_model_has_noise_bias_and_misalignment():
    r = simulate("TN2-S", 1000, 5, seed=4)
    noise = r.gyr - r.gyr_true - r.gyro_bias
    expected = np.deg2rad(0.05) * np.sqrt(500)
    assert 0.8 * expected < noise.std() < 1.2 * expected
    assert 0.05 < np.rad2deg(quat_angle(r.q_mount)) < 3.0
    assert not np.allclose(r.gyro_bias[0], r.gyro_bias[-1])  # random walk


def test_words_decode_to_outputs_within_quantisation():
    r = simulate("TN2-AXYZ", 500, 2, seed=7)
    lsb = quantisation_lsb()
    for k in range(0, len(r), 37):
        d = decode_burst(r.words[k])
        assert np.all(np.abs(d.gyr_rad_s - r.gyr[k]) <= 0.5 * lsb["gyr_rad_s"] + 1e-12)
        assert np.all(np.abs(d.acc_m_s2 - r.acc[k]) <= 0.5 * lsb["acc_m_s2"] + 1e-12)
        assert np.all(np.abs(d.mag_gauss - r.mag[k]) <= 0.5 * lsb["mag_gauss"] + 1e-12)


def _check_records(records, result):
    imu = [x for x in records if isinstance(x, ImuRecord)]
    enc = [x for x in records if isinstance(x, EncoderRecord)]
    assert [x.seq for x in imu] == list(range(len(result)))
    assert [x.seq for x in enc] == list(range(len(result)))
    assert np.array_equal(np.array([x.words for x in imu]), result.words)
    unwrapped = np.array([x.counts_unwrapped for x in enc])
    assert np.array_equal(np.array([x.counts for x in enc]), result.encoder_counts_raw)
    truth = result.encoder_counts
    assert np.array_equal(unwrapped - unwrapped[0], truth - truth[0])
    assert np.array_equal(np.array([x.t_device_ns for x in imu]), result.t_us * 1000)


def test_pty_writer_delivers_every_sample(tmp_path):
    result = simulate("TN2-Z", 2000, 1.0, seed=1)
    link = str(tmp_path / "rig")
    sink = PtySink(link)
    records = []
    assert os.path.islink(link)

    # open (pyserial flushes the input on open) before the writer starts, so that the writer's
    # time-based settle after a reader appears is not what this test depends on
    port = serial.serial_for_url(link, timeout=0.2)

    def reader():
        dec = RigStreamDecoder()
        try:
            while len(records) < 2 * len(result):
                records.extend(dec.feed(port.read(max(1, port.in_waiting))))
        finally:
            port.close()

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    try:
        n = stream(result, sink, speed=None)
    finally:
        th.join(10)
        sink.close()
    assert n == len(result)
    _check_records(records, result)
    assert not os.path.exists(link)


def test_tcp_writer_delivers_every_sample():
    result = simulate("TN2-X", 500, 1.0, seed=1)
    sink = TcpSink(0)
    records = []

    def reader():
        port = serial.serial_for_url(f"socket://127.0.0.1:{sink.port}", timeout=0.2)
        dec = RigStreamDecoder()
        try:
            while len(records) < 2 * len(result):
                records.extend(dec.feed(port.read(4096)))
        finally:
            port.close()

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    t0 = time.monotonic()
    try:
        stream(result, sink, speed=4.0)
    finally:
        th.join(10)
        sink.close()
    assert time.monotonic() - t0 > 0.2  # paced, not dumped (1 s of data at 4×)
    _check_records(records, result)


def test_unknown_scenario_is_a_clear_error():
    with pytest.raises(ValueError, match="TN2-S"):
        simulate("nope")


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_pty_sim_idles_without_a_reader_and_stops_on_sigint_even_if_started_ignoring_it(
        tmp_path):
    """Issue 10 item 12: `triax sim --pty` spun at ~100 % CPU whenever nobody had the pty open
    (POLLHUP is level-triggered, so its poll() returned at once), and started in the background
    of a script (`triax sim … &`, which inherits SIGINT ignored) it did not stop on SIGINT —
    hence "85 % CPU for 15 min after its reader stopped and it got SIGINT"."""
    import signal
    import subprocess

    from support import triax_cmd, wait_for

    link = tmp_path / "rig"
    proc = subprocess.Popen(
        triax_cmd("sim", "--pty", str(link), "--duration", "600"),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))  # as `… &` does
    try:
        assert wait_for(link.exists, 30)
        time.sleep(1.0)  # imports done: waiting for its first reader
        c0 = _cpu_s(proc.pid)
        time.sleep(2.0)
        idle_before = (_cpu_s(proc.pid) - c0) / 2.0
        fd = os.open(link, os.O_RDONLY | os.O_NOCTTY)  # a reader comes, reads, goes
        time.sleep(1.0)
        assert os.read(fd, 1 << 16)
        os.close(fd)
        time.sleep(0.5)
        c0 = _cpu_s(proc.pid)
        time.sleep(2.0)
        idle_after = (_cpu_s(proc.pid) - c0) / 2.0
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            code = "still running 5 s after SIGINT"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert idle_before < 0.2 and idle_after < 0.2, (idle_before, idle_after)  # CPU-s per s
    assert code == 130
