"""End to end: `triax sim` on a pty → `triax ingest` → Zenoh → this process.

Every sample must arrive, in order, with no gaps, and decode to the simulator's sensor outputs
within the ADIS16405's quantisation (and the encoders to the table angles within a count).
"""

from __future__ import annotations

import subprocess
import threading

import numpy as np
import pytest
from support import free_port, wait_for
from support import triax_cmd as _triax
from triax.schemas import EncoderSample, ImuSample, ReferenceAttitude, ServiceHealth, keys
from triax.services.ingest.adis16405 import quantisation_lsb

from triax.bus import BusSettings, open_bus
from triax.conventions import quat_angle, quat_conj, quat_multiply

RIG = "e2e"


class Collector:
    def __init__(self):
        self.lock = threading.Lock()
        self.imu: list[ImuSample] = []
        self.enc: list[EncoderSample] = []
        self.ref: list[ReferenceAttitude] = []
        self.health: list[ServiceHealth] = []


@pytest.mark.slow
# 7 s: the 2 s rest every scenario starts with, then 5 s of motion
@pytest.mark.parametrize("rate_hz,duration_s", [(100, 7), (2000, 7)])
def test_sim_to_ingest_to_zenoh_every_sample(tmp_path, rate_hz, duration_s, capsys):
    ep = f"tcp/127.0.0.1:{free_port()}"
    link = str(tmp_path / "rig.pty")
    truth_file = tmp_path / "truth.npz"
    c = Collector()
    bus = open_bus(BusSettings(listen=(ep,)))
    subs = [bus.subscribe(ImuSample, keys.imu(RIG), c.imu.append),
            bus.subscribe(EncoderSample, keys.encoder(RIG), c.enc.append),
            bus.subscribe(ReferenceAttitude, keys.reference(RIG), c.ref.append),
            bus.subscribe(ServiceHealth, keys.health(RIG, "ingest"), c.health.append)]
    ingest = subprocess.Popen(_triax("ingest", "--port", link, "--rig", RIG, "--connect", ep,
                                     "--backoff-max", "0.2", "--log-level", "error"))
    sim = None
    try:
        # ingest is up and its session sees ours once its health reaches us
        assert wait_for(lambda: c.health, 15), "no health from ingest"
        assert c.health[-1].state in ("disconnected", "connecting")
        sim = subprocess.Popen(_triax("sim", "--pty", link, "--rate", str(rate_hz),
                                      "--duration", str(duration_s), "--speed", "1",
                                      "--scenario", "TN2-AXYZ", "--seed", "11",
                                      "--truth-out", str(truth_file)),
                               stdout=subprocess.PIPE, text=True)
        assert sim.wait(timeout=duration_s + 30) == 0
        n = int(round(rate_hz * duration_s))
        wait_for(lambda: len(c.imu) >= n and len(c.ref) >= n, 15)
    finally:
        if sim is not None and sim.poll() is None:
            sim.kill()
        ingest.terminate()
        ingest.wait(timeout=10)
        for s in subs:
            s.close()
        bus.close()

    truth = np.load(truth_file)
    n = len(truth["t_s"])
    assert n == int(round(rate_hz * duration_s))
    # every sample, in order, no gaps, no invalid payloads
    assert [m.seq for m in c.imu] == list(range(n))
    assert [m.seq for m in c.enc] == list(range(n))
    assert [m.seq for m in c.ref] == list(range(n))
    assert all(s.invalid == 0 for s in subs)
    assert [m.t_device_ns for m in c.imu] == (truth["t_us"] * 1000).tolist()

    lsb = quantisation_lsb()
    tol = 0.5 + 1e-6
    gyr = np.array([m.gyr_rad_s for m in c.imu])
    acc = np.array([m.acc_m_s2 for m in c.imu])
    mag = np.array([m.mag_gauss for m in c.imu])
    temp = np.array([m.temp_c for m in c.imu])
    assert np.max(np.abs(gyr - truth["gyr"])) <= tol * lsb["gyr_rad_s"]
    assert np.max(np.abs(acc - truth["acc"])) <= tol * lsb["acc_m_s2"]
    assert np.max(np.abs(mag - truth["mag"])) <= tol * lsb["mag_gauss"]
    assert np.max(np.abs(temp - truth["temp_c"])) <= tol * lsb["temp_c"]
    assert not any(m.stale or m.alarm for m in c.imu)
    # the motion really is in the data (not a constant stream that trivially matches)
    assert np.ptp(gyr, axis=0).min() > 0.3

    half_count = np.pi / 10000
    ang = np.array([m.angles_rad for m in c.enc])
    assert np.max(np.abs(ang - truth["angles_rad"])) <= half_count + 1e-12
    q_ref = np.array([m.quat_wxyz for m in c.ref])
    err = quat_angle(quat_multiply(quat_conj(truth["quat_table"]), q_ref))
    assert np.max(err) <= 3 * half_count + 1e-9

    # the closing note: rates reached
    t_host = np.array([m.t_host_ns for m in c.imu]) * 1e-9
    achieved = (n - 1) / (t_host[-1] - t_host[0])
    running = [h for h in c.health if h.state == "running" and h.rates_hz.get("imu", 0) > 0]
    with capsys.disabled():
        print(f"\ne2e {rate_hz} Hz × {duration_s} s: sent {n}, received imu {len(c.imu)} / "
              f"encoder {len(c.enc)} / reference {len(c.ref)}, in order, no gaps; host rate "
              f"{achieved:.1f} Hz; ingest health imu rate "
              f"{max((h.rates_hz['imu'] for h in running), default=0):.1f} Hz")
