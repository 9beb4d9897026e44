"""kill -9 of each service in turn during one `triax up` (issue 10, Faults): each is restarted
with backoff, the rest carry on, the restarted one works again, a router restart is survived by
every service without a restart of its own, and the gaps show in the recording. One run is
shared by the tests of this module (in file order), each bounded in time."""

from __future__ import annotations

import json
import os
import re
import signal
import time
import urllib.request

import pytest
from support import RunWatch, UpRun, wait_for
from test_isolation import recorded

RIG = "kf1"
VARIANTS = ("madgwick", "vqf")
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    pytest.importorskip("vqf")
    out = tmp_path_factory.mktemp("faults") / "rec"
    up = UpRun(out, RIG, "--variants", ",".join(VARIANTS))
    try:
        ctx = up.watch(up.wait_running(), max_age_s=3.0)
        assert wait_for(lambda: ctx.counter("recorder", "written") > 500, 30)
        yield ctx
        ctx.close()
    finally:
        up.stop()


def _started(run: RunWatch, service: str) -> int:
    return len(re.findall(rf"{re.escape(service)} \| started \(pid", run.up.text))


def kill(run: RunWatch, service: str, keeps_working: dict[str, str], timeout: float = 90) -> str:
    """SIGKILL ``service``; it is restarted; while it is away, ``keeps_working`` (service →
    counter) keep counting. Returns the restarted service's session id."""
    old = run.health(service)
    assert old is not None, f"{service} not running before the kill"
    starts = _started(run, service)
    before = {s: run.counter(s, c) for s, c in keeps_working.items()}
    os.kill(run.up.pid(service), signal.SIGKILL)
    assert wait_for(lambda: re.search(rf"{re.escape(service)} \| exited \(-9\); restarting in "
                                      r"\d+ s", run.up.text), 10), run.up.text[-2000:]
    assert wait_for(lambda: _started(run, service) == starts + 1, 40), run.up.text[-2000:]
    assert wait_for(lambda: (h := run.health(service)) is not None
                    and h.session_id != old.session_id and h.state == "running", timeout), \
        run.up.text[-3000:]
    after = {s: run.counter(s, c) for s, c in keeps_working.items()}
    assert all(after[s] > before[s] >= 0 for s in keeps_working), (before, after)
    return run.health(service).session_id


def test_kill_an_estimator_of_each_kind(run):
    for variant, other in (("madgwick", "vqf"), ("vqf", "madgwick")):
        svc = f"estimate-{variant}"
        kill(run, svc, {f"estimate-{other}": "published", "ingest": "published_imu",
                        "recorder": "written"})
        n = run.counter(svc, "published")
        assert wait_for(lambda s=svc, n=n: run.counter(s, "published") > n, 10)


def test_kill_the_evaluator(run):
    kill(run, "evaluator", {"estimate-madgwick": "published", "recorder": "written"})
    assert wait_for(lambda: run.counter("evaluator", "matched") > 100, 20)


def test_kill_the_dashboard(run):
    kill(run, "dashboard", {"estimate-madgwick": "published", "evaluator": "matched"})
    port = run.up.ports["--dashboard-port"]

    def page_has_data():
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/snapshot",
                                        timeout=2) as r:
                return json.loads(r.read())["counts"]["attitude"] > 0
        except OSError:
            return False
    assert wait_for(page_has_data, 20)


def test_kill_the_recorder(run):
    kill(run, "recorder", {"estimate-madgwick": "published", "evaluator": "matched"})
    assert wait_for(lambda: run.counter("recorder", "written") > 100, 20)
    assert len(list(run.up.out.glob("*.mcap"))) == 2  # the killed file, and the new one


def test_kill_ingest(run):
    kill(run, "ingest", {"recorder": "written", "dashboard": "received"})
    n = run.counter("estimate-madgwick", "published")
    assert wait_for(lambda: run.counter("estimate-madgwick", "published") > n + 100, 20)


def test_kill_the_router_and_every_service_reconnects_by_itself(run):
    services = ["ingest", "evaluator", "recorder", "dashboard",
                *(f"estimate-{v}" for v in VARIANTS)]
    sessions = {s: run.health(s).session_id for s in services}
    starts = {s: _started(run, s) for s in services}
    work = {"estimate-madgwick": "published", "estimate-vqf": "published",
            "evaluator": "matched", "recorder": "written", "ingest": "published_imu",
            "dashboard": "received"}
    before = {s: run.counter(s, c) for s, c in work.items()}
    kill(run, "router", {}, timeout=30)
    assert wait_for(lambda: all(run.health(s) is not None for s in services), 30), \
        {s: run.health(s) is not None for s in services}
    assert wait_for(lambda: all(run.counter(s, c) > before[s] + 50 for s, c in work.items()),
                    30), ({s: (before[s], run.counter(s, c)) for s, c in work.items()})
    # nobody was restarted: the same sessions reconnected
    assert {s: run.health(s).session_id for s in services} == sessions
    assert {s: _started(run, s) for s in services} == starts


def test_the_gaps_are_visible_in_the_recording(run):
    time.sleep(2)
    assert run.up.stop() == 0, run.up.text[-3000:]
    topics = recorded(run.up.out)
    imu = [m.seq for m in topics[f"triax/{RIG}/imu"]]
    span = imu[-1] - imu[0] + 1
    assert span > len(imu), "no IMU samples lost across the router restart?"
    assert imu == sorted(imu) and len(set(imu)) == len(imu)  # lost, never duplicated
    for v in VARIANTS:
        est = [m.input_seq for m in topics[f"triax/{RIG}/attitude/{v}"]]
        assert len(est) < len(imu)  # its outage, and the router's
        assert est == sorted(est) and set(est) <= set(range(imu[0], imu[-1] + 1))
        gaps = sum(1 for a, b in zip(est, est[1:], strict=False) if b != a + 1)
        assert gaps >= 2, (v, gaps)  # its own restart and the router's
    files = sorted(run.up.out.glob("*.mcap"))
    assert len(files) == 2
