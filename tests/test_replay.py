"""`triax replay`: a recording's imu/encoder/reference back on a loopback bus — every message
in order at max speed (also to a slow subscriber), roughly the recorded timing at speed N."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest
from support import free_port, wait_for
from triax.schemas import (
    AttitudeEstimate,
    EncoderSample,
    ImuSample,
    ReferenceAttitude,
    ServiceHealth,
    keys,
)
from triax.services.ingest.replay import replay_plan

from triax.bus import BusSettings, open_bus
from triax.recording import LogWriter

RIG = "rp"


def write_recording(path, n: int, period_ns: int) -> dict[str, list]:
    """n samples of imu, encoder and reference (ref on odd seqs), plus attitude, eval-less
    health that replay must leave out; log time k·period."""
    sent: dict[str, list] = {}
    with LogWriter(path, chunk_size=16384) as w:
        for i in range(n):
            log_t = 5_000_000_000 + i * period_ns
            common = dict(rig=RIG, seq=i, t_device_ns=i * 1_000_000, t_host_ns=log_t - 17)
            items = [(keys.imu(RIG), ImuSample(**common, gyr_rad_s=(i / 7, 1e-300, -0.1),
                                               acc_m_s2=(0.0, 0.1, -9.81),
                                               mag_gauss=(0.2, 0.0, 0.4 + i * 1e-9))),
                     (keys.encoder(RIG), EncoderSample(**common, counts=(i, 0, 0),
                                                       counts_unwrapped=(i, 0, 0),
                                                       angles_rad=(0.0, 0.0, 0.0))),
                     (keys.attitude(RIG, "madgwick"), AttitudeEstimate(
                         **common, variant="madgwick", quat_wxyz=(1.0, 0.0, 0.0, 0.0),
                         euler_rad=(0.0, 0.0, 0.0), input_seq=i, input_t_device_ns=0,
                         input_t_host_ns=0))]
            if i % 2:
                items.append((keys.reference(RIG), ReferenceAttitude(
                    **common, quat_wxyz=(1.0, 0.0, 0.0, 0.0), euler_rad=(0.0, 0.0, 0.0))))
            if i % 100 == 0:
                items.append((keys.health(RIG, "ingest"), ServiceHealth(
                    **common, service="ingest", state="running")))
            for key, msg in items:
                w.write(key, msg, log_t)
                sent.setdefault(key, []).append(msg)
    return sent


class Listener:
    """Subscribers in this process, on a bus the replay process connects to."""

    def __init__(self, rig: str, slow_s: float = 0.0, connect: str | None = None):
        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.bus = open_bus(BusSettings(listen=(self.ep,)) if connect is None else
                            BusSettings(connect=(connect,), mode="client"))
        self.got: dict[str, list] = {"imu": [], "encoder": [], "reference": [], "other": []}
        self.arrival: list[float] = []
        self._lock = threading.Lock()

        def on_imu(m):
            self.arrival.append(time.monotonic())
            self.got["imu"].append(m)
            if slow_s:
                time.sleep(slow_s)

        self.subs = [
            self.bus.subscribe(ImuSample, keys.imu(rig), on_imu),
            self.bus.subscribe(EncoderSample, keys.encoder(rig), self.got["encoder"].append),
            self.bus.subscribe(ReferenceAttitude, keys.reference(rig),
                               self.got["reference"].append),
            self.bus.subscribe(AttitudeEstimate, keys.attitude("*", "*"),
                               self.got["other"].append),
            self.bus.subscribe(ServiceHealth, keys.health("*", "*"), self.got["other"].append),
        ]

    def replay(self, path, *args: str, timeout=60) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-c", "import sys; from triax.cli import main; sys.exit(main())",
             "replay", str(path), "--connect", self.ep, "--wait", "1.0",
             "--allow-no-consumer", *args],  # these subscribers report no health
            capture_output=True, text=True, timeout=timeout)

    def close(self):
        self.bus.close()


@pytest.mark.parametrize("slow_s", [0.0, 0.0002], ids=["fast-subscriber", "slow-subscriber"])
def test_max_speed_every_sensor_and_reference_message_in_order(tmp_path, slow_s):
    path = tmp_path / "rec.mcap"
    sent = write_recording(path, 3000, 2_000_000)
    lis = Listener(RIG, slow_s)
    try:
        # the slow subscriber lags ~1 s behind: the replay stays until it has drained
        r = lis.replay(path, "--speed", "max", "--keep-host-time", "--linger", "3")
        assert r.returncode == 0, r.stderr
        for kind, key in (("imu", keys.imu(RIG)), ("encoder", keys.encoder(RIG)),
                          ("reference", keys.reference(RIG))):
            assert wait_for(lambda k=kind, key=key: len(lis.got[k]) >= len(sent[key]), 30)
            # same count, order, content; published by the replay (its session's source)
            assert {m.session_id for m in lis.got[kind]} == {lis.got["imu"][0].session_id}
            unstamped = [m.model_copy(update={"session_id": ""}) for m in lis.got[kind]]
            assert unstamped == sent[key], kind
        time.sleep(0.2)
        assert lis.got["other"] == []  # attitude/eval/health are not republished
    finally:
        lis.close()
    assert "triax replay: 7500 messages" in r.stderr


def test_a_new_streams_first_messages_wait_for_a_subscriber(tmp_path):
    """A publisher declared at its stream's first message waits until Zenoh reports a
    matching subscriber (no sleep here; through a router, as in a run): nothing is lost and
    no stream is reported unmatched."""
    from triax.services.ingest.replay import Replayer, replay_plan

    path = tmp_path / "rec.mcap"
    sent = write_recording(path, 400, 1_000_000)
    router_ep = f"tcp/127.0.0.1:{free_port()}"  # as triax up: a router, every service a client
    router = open_bus(BusSettings(listen=(router_ep,), mode="router"))
    bus = open_bus(BusSettings(connect=(router_ep,), mode="client"))
    lis = Listener(RIG, connect=router_ep)  # subscribed after the replayer joined, as in a run
    try:
        replayer = Replayer(bus, speed=None, match_wait_s=5.0)
        replayer.run(replay_plan(path))
        assert replayer.unmatched == []
        for kind, key in (("imu", keys.imu(RIG)), ("reference", keys.reference(RIG))):
            assert wait_for(lambda k=kind, key=key: len(lis.got[k]) >= len(sent[key]), 10), \
                (kind, len(lis.got[kind]))
            assert [m.seq for m in lis.got[kind]] == [m.seq for m in sent[key]]
        replayer.close()
    finally:
        bus.close()
        lis.close()
        router.close()


def test_a_replay_nobody_listened_to_says_so_and_fails(tmp_path):
    """Issue 20: with no pipeline listening, replay printed "every consumer has every sample"
    and exited 0."""
    path = tmp_path / "rec.mcap"
    write_recording(path, 50, 1_000_000)
    ep = f"tcp/127.0.0.1:{free_port()}"
    hub = open_bus(BusSettings(listen=(ep,)))
    try:
        argv = [sys.executable, "-m", "triax.cli", "replay", str(path), "--connect", ep,
                "--wait", "0.5", "--speed", "max", "--timeout", "2"]
        r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        assert r.returncode == 1, r.stderr
        assert "no consumer reported taking these streams" in r.stderr
        assert "triax up" in r.stderr and "every consumer has every sample" not in r.stderr
        r = subprocess.run(argv + ["--allow-no-consumer"], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, r.stderr
    finally:
        hub.close()


def test_speed_n_keeps_recorded_timing_divided_and_renames_rig(tmp_path):
    path = tmp_path / "rec.mcap"
    write_recording(path, 101, 20_000_000)  # 2.0 s of log time
    lis = Listener("other")
    try:
        t0 = time.time_ns()
        r = lis.replay(path, "--speed", "4", "--rig", "other")
        assert r.returncode == 0, r.stderr
        assert wait_for(lambda: len(lis.got["imu"]) == 101)
        span = lis.arrival[-1] - lis.arrival[0]
        assert 0.3 < span < 1.5  # 2 s / 4 = 0.5 s, loosely
        gaps = [b - a for a, b in zip(lis.arrival, lis.arrival[1:], strict=False)]
        assert sum(g > 0.002 for g in gaps) > 50  # paced, not bursted
        m = lis.got["imu"][10]
        assert m.rig == "other" and m.seq == 10
        assert m.t_host_ns >= t0  # replay's host time, not the recorded one
    finally:
        lis.close()


def test_plan_skips_estimates_and_health(tmp_path):
    path = tmp_path / "rec.mcap"
    sent = write_recording(path, 10, 1_000_000)
    plan = list(replay_plan(path))
    assert [i.key for i in plan][:3] == [keys.imu(RIG), keys.encoder(RIG), keys.imu(RIG)]
    assert len(plan) == 10 + 10 + 5
    assert [m for i in plan if i.key == keys.imu(RIG) for m in i.message.messages()] == \
        sent[keys.imu(RIG)]
