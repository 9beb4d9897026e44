"""The router enforces who may say what (issue 20 items 1–2): the per-run credentials and key
rules `triax up` gives its router (triax/credentials.py), tested against a real `triax router`
process with plain-zenoh clients (tests/attacker.py): the estimator's password cannot put
`imu`, no password or a wrong one gets no session, each service puts only its own keys."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import threading
import time

import pytest
from support import attack, free_port, triax_cmd, wait_for
from triax.schemas import AttitudeEstimate, ImuSample, ServiceHealth, keys

from triax.bus import BusError, BusSettings, _stray_producer, open_bus
from triax.credentials import (
    CredentialError,
    RunCredentials,
    read_auth,
    reader_auth,
    run_alive,
    run_dir,
)

RIG = "cr1"
SERVICES = ("ingest", "estimate-madgwick", "evaluator", "recorder", "dashboard")
pytestmark = pytest.mark.bus


def _imu(seq: int = 1) -> ImuSample:
    return ImuSample(rig=RIG, seq=seq, t_device_ns=seq, t_host_ns=seq, gyr_rad_s=(0, 0, 0),
                     acc_m_s2=(0, 0, -9.81), mag_gauss=(0.2, 0, 0.4))


def _estimate(variant: str) -> AttitudeEstimate:
    return AttitudeEstimate(rig=RIG, seq=1, t_device_ns=1, t_host_ns=1, variant=variant,
                            quat_wxyz=(1, 0, 0, 0), euler_rad=(0, 0, 0), input_seq=1,
                            input_t_device_ns=1, input_t_host_ns=1)


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    """A `triax router` with a run's credentials and key rules, as `triax up` starts it; a
    recorder-credentialed subscriber that sees what gets through."""
    port = free_port()
    creds = RunCredentials(port, RIG, SERVICES)
    env = dict(os.environ, TRIAX_ZENOH_CONFIG=str(creds.router_config))
    proc = subprocess.Popen(triax_cmd("router", "--rig", RIG, "--listen",
                                      f"tcp/127.0.0.1:{port}"), env=env)
    endpoint = f"tcp/127.0.0.1:{port}"
    got: list[str] = []
    lock = threading.Lock()
    bus = None
    try:
        deadline = time.monotonic() + 60
        while bus is None:
            try:
                bus = open_bus(BusSettings(connect=(endpoint,), mode="client",
                                           auth_file=str(creds.auth_file("recorder"))))
            except BusError:
                assert proc.poll() is None and time.monotonic() < deadline
                time.sleep(0.2)

        def keep(key, payload):
            with lock:
                got.append(key)
        sub = bus.subscribe_raw(f"triax/{RIG}/**", keep)
        time.sleep(0.5)
        yield endpoint, creds, got
        sub.close()
    finally:
        if bus is not None:
            bus.close()
        proc.terminate()
        proc.wait(timeout=20)
        creds.remove()


def _login(creds: RunCredentials, service: str) -> str:
    return ":".join(read_auth(creds.auth_file(service)))


def test_the_estimators_password_cannot_put_imu(router, tmp_path):
    endpoint, creds, got = router
    done = attack(endpoint, [(keys.imu(RIG), _imu(), 5),
                             (keys.attitude(RIG, "ekf_dcm"), _estimate("ekf_dcm"), 5),
                             (keys.attitude(RIG, "madgwick"), _estimate("madgwick"), 5)],
                  tmp_path, auth=_login(creds, "estimate-madgwick"))
    assert done.returncode == 0, done.stdout + done.stderr  # a session, but only its own keys
    assert wait_for(lambda: got.count(keys.attitude(RIG, "madgwick")) == 5, 10), got
    time.sleep(0.5)
    assert keys.imu(RIG) not in got and keys.attitude(RIG, "ekf_dcm") not in got


def test_ingests_password_puts_the_sources_keys_and_nothing_else(router, tmp_path):
    endpoint, creds, got = router
    health = ServiceHealth(rig=RIG, seq=1, t_device_ns=1, t_host_ns=1, service="evaluator",
                           state="running")
    done = attack(endpoint, [(keys.imu(RIG), _imu(), 3),
                             (keys.attitude(RIG, "board"), _estimate("board"), 3),
                             (keys.health(RIG, "evaluator"), health, 3),
                             (keys.evaluation(RIG, "madgwick"), _estimate("madgwick"), 3)],
                  tmp_path, auth=_login(creds, "ingest"))
    assert done.returncode == 0, done.stdout + done.stderr
    assert wait_for(lambda: got.count(keys.imu(RIG)) >= 3
                    and got.count(keys.attitude(RIG, "board")) >= 3, 10), got
    time.sleep(0.5)
    assert keys.health(RIG, "evaluator") not in got  # another service's health: refused
    assert keys.evaluation(RIG, "madgwick") not in got


@pytest.mark.parametrize("auth", [None, "estimate-madgwick:wrong", "intruder:guess"],
                         ids=["no password", "a wrong password", "an unknown user"])
def test_without_credentials_there_is_no_session(router, tmp_path, auth):
    endpoint, _, got = router
    n = len(got)
    done = attack(endpoint, [(keys.imu(RIG), _imu(), 3)], tmp_path, auth=auth)
    assert done.returncode == 3, done.stdout + done.stderr  # refused at the handshake
    assert "no session" in done.stdout
    # (the router's own health may arrive meanwhile: it is not the attacker's)
    assert [k for k in got[n:] if k != keys.health(RIG, "router")] == [], got[n:]


def test_a_readers_password_reads_and_puts_nothing(router, tmp_path):
    endpoint, creds, got = router
    seen: list[ImuSample] = []
    reader = open_bus(BusSettings(connect=(endpoint,), mode="client",
                                  auth_file=str(creds.auth_file("reader"))))
    try:
        reader.subscribe(ImuSample, keys.imu(RIG), seen.append, all_sources=True)
        time.sleep(0.5)
        n = len(got)
        reader.put_raw(keys.imu(RIG), b"{}")
        attack(endpoint, [(keys.imu(RIG), _imu(7), 2)], tmp_path, auth=_login(creds, "ingest"))
        assert wait_for(lambda: len(seen) == 2, 10)  # it reads
        assert got[n:].count(keys.imu(RIG)) == 2  # its own put never arrived
    finally:
        reader.close()


def test_a_local_runs_bus_lends_readers_its_password_and_refuses_producers(router):
    """On a run's port this user started, a reader (status, dashboard) takes the run's
    read-only password by itself; a producer without a password of its own is refused before
    it opens a session, for every put of it would be dropped."""
    endpoint, creds, _ = router
    settings = BusSettings(connect=(endpoint,), mode="client")
    with open_bus(settings):
        pass
    with pytest.raises(BusError, match=f"{endpoint} is the bus of a local triax up run"):
        open_bus(dataclasses.replace(settings, produces=True))
    with open_bus(dataclasses.replace(settings, produces=True,
                                      auth_file=str(creds.auth_file("ingest")))):
        pass


def test_a_killed_runs_secrets_lend_nothing_and_the_next_run_removes_them(tmp_path):
    """A run killed (its process gone without removing its folder) leaves a folder whose lock
    nobody holds: its reader password is not taken, a producer on its port is not refused,
    and the next run on this host removes it."""
    port = free_port()
    killed = subprocess.run([sys.executable, "-c", "import os\n"
                             "from triax.credentials import RunCredentials\n"
                             f"RunCredentials({port}, {RIG!r}, ['ingest'])\n"
                             "os._exit(0)"], timeout=60)
    assert killed.returncode == 0
    folder = run_dir(port)
    assert (folder / "reader.auth").is_file() and not run_alive(folder)
    endpoint = f"tcp/127.0.0.1:{port}"
    assert reader_auth([endpoint]) is None
    assert _stray_producer(BusSettings(connect=(endpoint,), produces=True)) is None
    live = RunCredentials(free_port(), RIG, ["ingest"])
    try:
        assert run_alive(live.dir) and folder.exists()  # too young to be judged dead
        os.utime(folder, (time.time() - 3600,) * 2)
        RunCredentials(free_port(), RIG, ["ingest"]).remove()
        assert not folder.exists() and run_alive(live.dir)
    finally:
        live.remove()


def test_a_credentials_file_others_may_read_is_refused(tmp_path):
    f = tmp_path / "x.auth"
    f.write_text("ingest:secret\n")
    os.chmod(f, 0o644)
    with pytest.raises(CredentialError, match="chmod 600"):
        read_auth(f)
    os.chmod(f, 0o600)
    assert read_auth(f) == ("ingest", "secret")
    with pytest.raises(BusError, match="chmod 600"):
        os.chmod(f, 0o640)
        open_bus(BusSettings(connect=("tcp/127.0.0.1:1",), auth_file=str(f)))


def test_a_runs_secrets_are_private_and_per_service(tmp_path):
    creds = RunCredentials(free_port(), RIG, SERVICES)
    try:
        assert (creds.dir.stat().st_mode & 0o777) == 0o700
        users = set()
        for svc in (*SERVICES, "up", "reader"):
            f = creds.auth_file(svc)
            assert (f.stat().st_mode & 0o777) == 0o600
            user, password = read_auth(f)
            users.add(user)
            assert user == svc and len(password) >= 24
        assert len(users) == len(SERVICES) + 2
        assert (creds.router_config.stat().st_mode & 0o777) == 0o600
    finally:
        creds.remove()
    assert not creds.dir.exists()
