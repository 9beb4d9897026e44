"""The bus over real Zenoh sessions on loopback (multicast scouting off, explicit endpoints)."""

from __future__ import annotations

import argparse
import time

import pytest
from support import free_port, wait_for
from triax.schemas import ImuSample, ServiceHealth, keys

from triax.bus import BusSettings, add_bus_arguments, open_bus


@pytest.fixture
def two_buses():
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = open_bus(BusSettings(listen=(ep,)))
    b = open_bus(BusSettings(connect=(ep,)))
    yield a, b
    b.close()
    a.close()


def imu(seq: int, rig: str = "rig1") -> ImuSample:
    return ImuSample(rig=rig, seq=seq, t_device_ns=seq * 10_000_000, t_host_ns=time.time_ns(),
                     gyr_rad_s=(0.001 * seq, 0.0, 0.0), acc_m_s2=(0.0, 0.0, -9.81),
                     mag_gauss=(0.2, 0.0, 0.4), temp_c=25.0, supply_v=5.0)


def test_typed_publish_subscribe_in_order(two_buses):
    a, b = two_buses
    got: list[ImuSample] = []
    sub = a.subscribe(ImuSample, keys.imu("rig1"), got.append)
    pub = b.publisher(ImuSample, keys.imu("rig1"))
    time.sleep(0.5)  # let the subscription propagate
    sent = [pub.put(imu(i)) for i in range(2000)]  # as sent: stamped with b's source
    assert wait_for(lambda: len(got) >= len(sent))
    assert got == sent
    assert {m.session_id for m in got} == {b.source.session_id} != {a.source.session_id}
    assert sub.received == len(sent) and sub.invalid == 0


def test_invalid_payload_counted_logged_once_and_subscriber_survives(two_buses, caplog):
    a, b = two_buses
    got: list[ImuSample] = []
    sub = a.subscribe(ImuSample, keys.imu("rig1"), got.append)
    pub = b.publisher(ImuSample, keys.imu("rig1"))
    time.sleep(0.5)
    with caplog.at_level("WARNING", logger="triax.bus"):
        pub.put(imu(0))
        for _ in range(5):
            b.put_raw(keys.imu("rig1"), b"not json at all")
        for _ in range(3):
            b.put_raw(keys.imu("rig1"), b'{"rig": "rig1"}')
        pub.put(imu(1))
        assert wait_for(lambda: len(got) == 2)
    assert [m.seq for m in got] == [0, 1]
    assert sub.invalid == 8
    assert sum(sub.invalid_by_kind.values()) == 8 and len(sub.invalid_by_kind) >= 2
    warnings = [r for r in caplog.records if r.name == "triax.bus"]
    assert len(warnings) == len(sub.invalid_by_kind)


def test_callback_errors_do_not_stop_the_subscriber(two_buses):
    a, b = two_buses
    got = []

    def flaky(msg):
        if msg.seq % 2:
            raise RuntimeError("boom")
        got.append(msg.seq)

    sub = a.subscribe(ImuSample, keys.imu("rig1"), flaky)
    pub = b.publisher(ImuSample, keys.imu("rig1"))
    time.sleep(0.5)
    for i in range(10):
        pub.put(imu(i))
    assert wait_for(lambda: sub.received == 10)
    assert got == [0, 2, 4, 6, 8] and sub.handler_errors == 5


def test_wildcard_subscription_and_wrong_type_refused(two_buses):
    a, b = two_buses
    got = []
    a.subscribe(ServiceHealth, keys.health("*", "*"), got.append)
    pub = b.publisher(ServiceHealth, keys.health("rigA", "ingest"), data=False)
    time.sleep(0.5)
    pub.put(ServiceHealth(rig="rigA", seq=0, t_device_ns=0, t_host_ns=0, service="ingest",
                          state="running"))
    assert wait_for(lambda: len(got) == 1)
    assert got[0].rig == "rigA"
    with pytest.raises(TypeError):
        pub.put(imu(0))


def test_settings_from_flags_and_environment():
    env = {"TRIAX_ZENOH_CONNECT": "tcp/10.0.0.2:7447, tcp/10.0.0.3:7447",
           "TRIAX_ZENOH_LISTEN": "tcp/0.0.0.0:7448"}
    s = BusSettings.from_env(env)
    assert s.connect == ("tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447")
    assert s.listen == ("tcp/0.0.0.0:7448",)
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    args = parser.parse_args(["--connect", "tcp/127.0.0.1:9000"])
    s = BusSettings.from_args(args, env)
    assert s.connect == ("tcp/127.0.0.1:9000",)  # flag wins
    assert s.listen == ("tcp/0.0.0.0:7448",)  # env fills the rest
    assert BusSettings.from_env({}) == BusSettings()
    assert not BusSettings().multicast_scouting


def test_bus_is_the_only_module_that_knows_zenoh():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    knows = sorted(str(p.relative_to(root)) for d in ("triax", "services", "schemas")
                   for p in (root / d).rglob("*.py")
                   if re.search(r"^\s*(import zenoh|from zenoh)", p.read_text(), re.M))
    assert knows == ["triax/bus.py"]


def test_bus_errors_show_no_rust_source_path():
    """Zenoh's error texts end in its Rust source location (`at /root/.cargo/…/x.rs:447.`):
    stripped where they leave the bus, and by the CLI for any that reach it."""
    import subprocess
    import sys

    from triax.bus import BusError, error_text

    raw = ("Unable to connect to any of [Single(tcp/127.0.0.1:9)]!  at /root/.cargo/git/"
           "checkouts/zenoh-9c599d5ef3e0480e/cc83980/zenoh/src/net/runtime/orchestrator.rs:447.")
    assert error_text(Exception(raw)) == "Unable to connect to any of [Single(tcp/127.0.0.1:9)]!"
    port = free_port()  # nobody listens there
    with pytest.raises(BusError) as exc:
        open_bus(BusSettings(connect=(f"tcp/127.0.0.1:{port}",), mode="client"))
    assert ".rs:" not in str(exc.value) and "Unable to connect" in str(exc.value)
    cli = [sys.executable, "-m", "triax.cli"]
    for args in (["ingest", "--port", "/nonexistent", "--rig", "rs1", "--zenoh-mode", "client",
                  "--connect", f"tcp/127.0.0.1:{port}"],
                 ["ingest", "--port", "/nonexistent", "--rig", "rs1", "--connect", "foo/bar"],
                 ["router", "--listen", f"tcp/no-such-host.invalid:{port}"]):
        r = subprocess.run([*cli, *args], capture_output=True, text=True, timeout=60)
        # the router cannot listen: exit 2, as every verb with settings it cannot work with
        assert r.returncode == (2 if args[0] == "router" else 1), (args, r.stderr)
        assert "Traceback" not in r.stderr and ".rs:" not in r.stderr, r.stderr
        assert "/.cargo/" not in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr
