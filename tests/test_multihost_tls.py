"""Several hosts through a router with mutual TLS and per-service key rules (`triax certs`,
deploy/zenoh/client-tls.json5): data flows between services holding certificates of the run's
CA; the estimator's certificate cannot put `imu` (the router refuses it); a certificate of the
right CA with an unknown name gets a session but no data; one from another CA gets no session.
Router and services are separate processes on loopback, as they would be on separate hosts
(test_netns.py runs them on three network namespaces)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from support import free_port, wait_for
from support import triax_cmd as _triax
from triax.schemas import ImuSample, keys

from triax.bus import BusError, BusSettings, open_bus

ROOT = Path(__file__).resolve().parents[1]
ZENOH = ROOT / "deploy" / "zenoh"
RIG = "tls"

pytestmark = [pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed"),
              pytest.mark.bus]


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _sign(certs: Path, name: str, cn: str, ca: str = "ca") -> None:
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out",
             f"{name}.key", cwd=certs)
    _openssl("req", "-new", "-key", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={cn}",
             cwd=certs)
    (certs / f"{name}.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n"
                                       "extendedKeyUsage=serverAuth,clientAuth\n")
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
             "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext",
             cwd=certs)


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    subprocess.run(_triax("certs", str(out), "--rig", RIG, "--variants", "madgwick"),
                   check=True, capture_output=True)
    _sign(out, "intruder", "someone-else")  # the right CA, a name no rule knows
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", "rogue-ca.key", "-out", "rogue-ca.pem", "-days", "2", "-subj",
             "/CN=rogue CA", cwd=out)
    _sign(out, "rogue", "ingest", ca="rogue-ca")  # the right name, another CA
    return out


def _env(certs: Path, cert_name: str, port: int) -> dict[str, str]:
    env = dict(os.environ)
    env.update(TRIAX_CERTS=str(certs), TRIAX_CERT_NAME=cert_name,
               TRIAX_ROUTER_LISTEN=f"tls/127.0.0.1:{port}", TRIAX_ROUTER_HOST="127.0.0.1")
    env.pop("TRIAX_ZENOH_CONNECT", None)
    return env


def _client(monkeypatch, certs: Path, cert_name: str, port: int):
    for k, v in _env(certs, cert_name, port).items():
        monkeypatch.setenv(k, v)
    return open_bus(BusSettings(config_file=str(ZENOH / "client-tls.json5"),
                                connect=(f"tls/127.0.0.1:{port}",)))


@pytest.mark.slow
def test_tls_router_carries_data_and_keeps_each_service_to_its_keys(tmp_path, certs,
                                                                      monkeypatch):
    port = free_port()
    sim_port = free_port()
    router = subprocess.Popen(_triax("router", "--rig", RIG, "--zenoh-config",
                                     str(certs / "router-tls.json5")),
                              env=_env(certs, "router", port))
    procs = [router]
    try:
        deadline = time.monotonic() + 20
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert router.poll() is None and time.monotonic() < deadline, "router did not start"
            time.sleep(0.1)
        got: list[ImuSample] = []
        stolen: list[ImuSample] = []
        lock = threading.Lock()
        bus = _client(monkeypatch, certs, "recorder", port)

        def keep(m):
            with lock:
                got.append(m)

        bus.subscribe(ImuSample, keys.imu(RIG), keep, all_sources=True)
        # a stranger with a valid certificate of another name: a session, but no data
        intruder = _client(monkeypatch, certs, "intruder", port)
        intruder.subscribe(ImuSample, keys.imu(RIG), stolen.append)
        client_cfg = ("--zenoh-config", str(ZENOH / "client-tls.json5"),
                      "--connect", f"tls/127.0.0.1:{port}")
        sim = subprocess.Popen(_triax("sim", "--tcp", str(sim_port), "--rate", "100",
                                      "--duration", "3", "--speed", "max"),
                               env=_env(certs, "sim", port), stdout=subprocess.DEVNULL)
        procs.append(sim)
        ingest = subprocess.Popen(_triax("ingest", "--rig", RIG, "--port",
                                         f"socket://127.0.0.1:{sim_port}", *client_cfg,
                                         "--log-level", "error"),
                                  env=_env(certs, "ingest", port))
        procs.append(ingest)
        assert wait_for(lambda: len(got) >= 300, 60), len(got)
        assert [m.seq for m in got[:300]] == list(range(300))
        assert stolen == []
        # the estimator's certificate: a session, its own keys only — not imu
        estimator = _client(monkeypatch, certs, "estimate-madgwick", port)
        n = len(got)
        forged = got[0].model_copy(update={"seq": 10**6})
        for _ in range(5):
            estimator.put_raw(keys.imu(RIG), forged.model_dump_json().encode())
        time.sleep(1.0)
        assert all(m.seq != 10**6 for m in got[n:])
        estimator.close()
        # a stranger whose certificate another CA signed: no session at all
        with pytest.raises(BusError):
            _client(monkeypatch, certs, "rogue", port)
        intruder.close()
        bus.close()
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
