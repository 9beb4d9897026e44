"""One run over three hosts (issue 20 item 3): network namespaces joined by veth links — rig and
ingest on host A, the estimator on host B, router, evaluator and recorder on host C — each a
`triax up --services …` of the same run, mutual TLS with one certificate per service (`triax
certs`). Then the A–C link is cut for 5 s (`ip link set … down`, longer than the test's 2 s
Zenoh lease, so the sessions really close): every service reconnects by itself (no restart,
the same sessions), what was lost is counted as gaps in the recording and in `triax status`,
and nothing taken before the cut is lost.

The addresses (198.18.0.0/15, the benchmarking range) exist only inside the namespaces this
test makes; the namespaces (and with them the links) are deleted afterwards, also when the test
fails. Skipped, with the reason, where namespaces cannot be made (not root, no iproute2)."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from support import collect_lines, wait_for
from test_isolation import recorded

ROOT = Path(__file__).resolve().parents[1]
RIG = "nx1"
VARIANT = "madgwick"
LEASE_MS = 2000
CUT_S = 5.0
pytestmark = [pytest.mark.slow, pytest.mark.bus, pytest.mark.netns]


def _can_make_namespaces() -> str | None:
    """Why namespaces cannot be made here, or None."""
    if shutil.which("ip") is None:
        return "iproute2 (`ip`) is not installed"
    if shutil.which("openssl") is None:
        return "openssl is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"txp{uuid.uuid4().hex[:6]}"
    res = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if res.returncode:
        return f"`ip netns add` failed: {res.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


class Hosts:
    """Three namespaces a, b, c; links a–c and b–c; c's addresses 198.18.1.1 (to a) and
    198.18.2.1 (to b)."""

    ROUTER = {"a": "198.18.1.1", "b": "198.18.2.1", "c": "127.0.0.1"}

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:5]
        self.ns = {h: f"tx{tag}{h}" for h in "abc"}
        self.link = {h: (f"tv{tag}{h}", f"tv{tag}c{h}") for h in "ab"}  # (host side, c side)
        self.made: list[str] = []
        try:
            for name in self.ns.values():
                _ip("netns", "add", name)
                self.made.append(name)
                _ip("-n", name, "link", "set", "lo", "up")
            for i, h in enumerate("ab", start=1):
                mine, cs = self.link[h]
                _ip("link", "add", mine, "netns", self.ns[h], "type", "veth", "peer", "name", cs,
                    "netns", self.ns["c"])
                _ip("-n", self.ns[h], "addr", "add", f"198.18.{i}.2/24", "dev", mine)
                _ip("-n", self.ns["c"], "addr", "add", f"198.18.{i}.1/24", "dev", cs)
                _ip("-n", self.ns[h], "link", "set", mine, "up")
                _ip("-n", self.ns["c"], "link", "set", cs, "up")
        except BaseException:
            self.remove()
            raise

    def cmd(self, host: str, *argv: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def cut(self, host: str, down: bool) -> None:
        _ip("-n", self.ns["c"], "link", "set", self.link[host][1], "down" if down else "up")

    def remove(self) -> None:
        for name in self.made:
            pids = subprocess.run(["ip", "netns", "pids", name], capture_output=True,
                                  text=True).stdout.split()
            for pid in pids:  # only what this test started in its own namespaces
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
        self.made = []


def _configs(certs: Path) -> tuple[Path, Path]:
    """The router's configuration from triax certs, and a client one as
    deploy/zenoh/client-tls.json5 is — both with a 2 s lease, so a 5 s cut closes sessions."""
    router = json.loads(
        "\n".join(ln for ln in (certs / "router-tls.json5").read_text().splitlines()
                  if not ln.lstrip().startswith("//")))
    tx = {"lease": LEASE_MS, "keep_alive": 4}
    router["transport"]["link"]["tx"] = tx
    client = {"mode": "client", "connect": {"endpoints": ["tls/${TRIAX_ROUTER_HOST}:7447"]},
              "scouting": {"multicast": {"enabled": False}},
              "transport": {"link": {"tx": tx, "tls": {
                  "root_ca_certificate": "${TRIAX_CERTS}/ca.pem",
                  "connect_private_key": "${TRIAX_CERTS}/${TRIAX_CERT_NAME}.key",
                  "connect_certificate": "${TRIAX_CERTS}/${TRIAX_CERT_NAME}.pem",
                  "enable_mtls": True, "verify_name_on_connect": True}}}}
    paths = certs / "router-test.json5", certs / "client-test.json5"
    for path, doc in zip(paths, (router, client), strict=True):
        path.write_text(json.dumps(doc))
    return paths


WATCH = """
import json, sys, time
from triax.bus import BusSettings, open_bus
from triax.status import HealthWatch
bus = open_bus(BusSettings(connect=(sys.argv[1],), mode="client", config_file=sys.argv[2],
                           run_id=sys.argv[3]))
watch = HealthWatch(bus, sys.argv[4], sys.argv[3])
while True:
    snap = {svc: {"session": s.msg.session_id, "state": s.msg.state, "age": time.monotonic() - s.at,
                  "counters": s.msg.counters} for (_, svc), s in watch.snapshot().items()}
    with open(sys.argv[5] + ".tmp", "w") as f:
        json.dump(snap, f)
    import os; os.replace(sys.argv[5] + ".tmp", sys.argv[5])
    time.sleep(0.5)
"""


class Up:
    def __init__(self, hosts: Hosts, host: str, argv: list[str], env: dict) -> None:
        self.proc = subprocess.Popen(hosts.cmd(host, *argv), stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, env=env)
        self.lines, _ = collect_lines(self.proc.stdout)

    @property
    def text(self) -> str:
        return "".join(self.lines)

    def stop(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout=90)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return None


@pytest.fixture
def hosts():
    why = _can_make_namespaces()
    if why:
        pytest.skip(f"cannot make network namespaces: {why}")
    h = Hosts()
    try:
        yield h
    finally:
        h.remove()
        leftover = subprocess.run(["ip", "netns", "list"], capture_output=True,
                                  text=True).stdout
        assert not any(n in leftover for n in h.ns.values()), leftover


def test_a_run_over_three_hosts_survives_a_cut_link(hosts, tmp_path):
    certs = tmp_path / "certs"
    subprocess.run([sys.executable, "-m", "triax.cli", "certs", str(certs), "--rig", RIG,
                    "--variants", VARIANT, "--host", Hosts.ROUTER["a"], "--host",
                    Hosts.ROUTER["b"]], check=True, capture_output=True)
    router_cfg, client_cfg = _configs(certs)
    run_id = f"{RIG}-netns-{uuid.uuid4().hex[:4]}"
    out = tmp_path / "rec"
    base = [sys.executable, "-m", "triax.cli", "up", "--rig", RIG, "--run-id", run_id,
            "--variants", VARIANT, "--zenoh-config", str(client_cfg), "--out", str(out),
            "--timeout", "240"]
    ups: dict[str, Up] = {}
    watch = None

    def env(host: str) -> dict:
        return dict(os.environ, TRIAX_CERTS=str(certs), TRIAX_ROUTER_HOST=Hosts.ROUTER[host])

    def connect(host: str) -> str:
        return f"tls/{Hosts.ROUTER[host]}:7447"

    snap_file = tmp_path / "health.json"

    def snap() -> dict:
        try:
            return json.loads(snap_file.read_text())
        except (OSError, ValueError):
            return {}

    def counter(svc: str, name: str) -> int:
        s = snap().get(svc)
        return -1 if s is None or s["age"] > 3 else s["counters"].get(name, 0)

    try:
        ups["c"] = Up(hosts, "c", [*base, "--services", "router,evaluator,recorder",
                                   "--router-config", str(router_cfg), "--router-listen",
                                   "tls/0.0.0.0:7447", "--connect", connect("c")], env("c"))
        assert wait_for(lambda: "services running" in ups["c"].text
                        or ups["c"].proc.poll() is not None, 240), ups["c"].text[-3000:]
        watch = subprocess.Popen(hosts.cmd("c", sys.executable, "-c", WATCH, connect("c"),
                                           str(client_cfg), run_id, RIG, str(snap_file)),
                                 env=dict(env("c"), TRIAX_CERT_NAME="reader"))
        ups["b"] = Up(hosts, "b", [*base, "--services", f"estimate-{VARIANT}", "--connect",
                                   connect("b")], env("b"))
        assert wait_for(lambda: counter(f"estimate-{VARIANT}", "received") >= 0, 240), \
            ups["b"].text[-3000:]
        ups["a"] = Up(hosts, "a", [*base, "--services", "sim,ingest", "--connect",
                                   connect("a")], env("a"))
        est = f"estimate-{VARIANT}"
        assert wait_for(lambda: counter(est, "published") > 500
                        and counter("recorder", "written") > 1000, 240), \
            (snap(), ups["a"].text[-2000:])
        sessions = {s: v["session"] for s, v in snap().items()}

        hosts.cut("a", down=True)
        time.sleep(CUT_S)
        hosts.cut("a", down=False)
        cut_at = counter(est, "published")

        # every service reconnects by itself: the same sessions, working again
        assert wait_for(lambda: counter(est, "published") > cut_at + 500, 120), snap()
        assert wait_for(lambda: counter("ingest", "published") > 0, 30), snap()
        now = snap()
        assert {s: now[s]["session"] for s in sessions} == sessions
        assert all("restarting" not in u.text for u in ups.values())
        lost = counter(est, "lost_samples")
        assert lost > 0  # the samples published while A was cut off: counted
        status = subprocess.run(hosts.cmd("c", sys.executable, "-m", "triax.cli", "status",
                                          "--rig", RIG, "--run-id", run_id, "--connect",
                                          connect("c"), "--zenoh-config", str(client_cfg)),
                                capture_output=True, text=True, timeout=60,
                                env=dict(env("c"), TRIAX_CERT_NAME="reader"))
        row = next(ln for ln in status.stdout.splitlines() if ln.startswith(est))
        assert status.returncode == 0 and str(lost) in row.split(), status.stdout
    finally:
        codes = {h: ups[h].stop() for h in "abc" if h in ups}  # sources first, recorder last
        if watch is not None:
            watch.kill()
            watch.wait()
    assert codes == dict.fromkeys(codes, 0), {h: u.text[-2000:] for h, u in ups.items()}

    topics = recorded(out)
    imu = [m.seq for m in topics[f"triax/{RIG}/imu"]]
    est_seqs = [m.input_seq for m in topics[f"triax/{RIG}/attitude/{VARIANT}"]]
    missing = imu[-1] - imu[0] + 1 - len(imu)
    assert imu == sorted(imu) and len(set(imu)) == len(imu)
    assert missing > 0  # the cut shows as a gap in the recording …
    first_gap = next(i for i in range(1, len(imu)) if imu[i] != imu[i - 1] + 1)
    assert first_gap > 500  # … and everything before it is there
    assert set(est_seqs) == set(imu)  # every sample that got through has its estimate
    print(f"\nthree hosts, A–C cut for {CUT_S:g} s: {len(imu)} IMU samples recorded, {missing} "
          f"lost in the cut (the estimator counted {lost})")
