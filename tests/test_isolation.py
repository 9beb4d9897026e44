"""Two runs on one host never mix (issue 10 item 3): a second `triax up` on the same ports is
refused with the other run's name; a second on other ports runs beside the first without
interference; a stray `triax ingest` on the first run's bus is refused before it opens a
session, and given the run's read-only password it gets nothing through the router (issue 20;
without credentials, the consumers' own rule refuses another run's messages: the in-process
test below). Real processes, real
Zenoh, real recordings."""

from __future__ import annotations

import subprocess
import threading
import time
from collections import defaultdict
from pathlib import Path

import pytest
from support import UpRun, collect_lines, free_port, run_up, triax_cmd, wait_for
from triax.schemas import BUS_SCHEMAS

from triax.credentials import run_dir
from triax.recording import read_log

CONSUMERS = ("estimate-madgwick", "evaluator", "recorder", "dashboard")


def recorded(out: Path) -> dict[str, list]:
    """Every bus message of every recording in ``out``, decoded, per topic (a batch record
    gives each of its samples)."""
    topics: dict[str, list] = defaultdict(list)
    files = sorted(out.glob("*.mcap"))
    assert files, f"no recording in {out}"
    for f in files:
        records, _ = read_log(f)
        for r in records:
            if r.is_bus and r.schema_name in BUS_SCHEMAS:
                topics[r.topic].extend(r.messages())
    return topics


def foreign_seen(topics: dict[str, list], rig: str) -> dict[str, int]:
    """The highest ``foreign`` count each consumer reported in the recorded health."""
    return {s: max((h.counters.get("foreign", 0) for h in topics[f"triax/{rig}/health/{s}"]),
                   default=-1) for s in CONSUMERS}


def check_run(topics: dict[str, list], rig: str, run_id: str) -> int:
    """One run's recording is consistent: only its rig and run, one estimate per IMU sample,
    no gaps. Returns the IMU count."""
    assert all(t.startswith(f"triax/{rig}/") for t in topics), sorted(topics)
    assert {m.run_id for msgs in topics.values() for m in msgs} == {run_id}
    imu = topics[f"triax/{rig}/imu"]
    est = topics[f"triax/{rig}/attitude/madgwick"]
    assert len(imu) > 500
    assert [m.seq for m in imu] == list(range(imu[0].seq, imu[0].seq + len(imu)))  # no gaps
    assert [e.input_seq for e in est] == [m.seq for m in imu]  # one estimate per own sample
    # the rig sends an encoder frame after each IMU frame: a stop may fall between the two
    assert 0 <= len(imu) - len(topics[f"triax/{rig}/reference"]) <= 1
    assert topics[f"triax/{rig}/eval/madgwick"][-1].n_run >= len(imu) - 200
    return len(imu)


@pytest.mark.slow
def test_two_runs_on_one_host_never_mix(tmp_path):
    a = UpRun(tmp_path / "a", "iso-a", "--variants", "madgwick")
    c = stray_sim = stray = None
    try:
        run_a = a.wait_running()

        # the same ports: refused at once, naming the run that holds them
        t0 = time.monotonic()
        b = run_up(triax_cmd("up", "--rig", "iso-b", "--variants", "madgwick", "--for", "15s",
                             "--out", str(tmp_path / "b"),
                             *(x for f, p in a.ports.items() for x in (f, str(p)))), 120)
        refused_in = time.monotonic() - t0
        assert b.returncode == 2, b.stdout[-2000:] + b.stderr[-2000:]
        assert b.stderr.strip().splitlines() == [
            f"triax up: another run holds 127.0.0.1:{a.bus_port} (--bus-port): run {run_a} "
            "(rig iso-a); stop it or choose other ports with --bus-port, --dashboard-port, "
            "--sim-port, --foxglove-port"], b.stderr
        assert "started" not in b.stdout and not (tmp_path / "b").exists()

        # other ports and another rig: side by side
        c = UpRun(tmp_path / "c", "iso-b", "--variants", "madgwick")
        run_c = c.wait_running()
        assert run_c != run_a

        # a stray ingest (outside any run) on run a's bus and rig: refused before it opens a
        # session, for the run's router would drop every sample it put
        sim_port = free_port()
        stray_cmd = triax_cmd("ingest", "--rig", "iso-a", "--port",
                              f"socket://127.0.0.1:{sim_port}", "--connect",
                              f"tcp/127.0.0.1:{a.bus_port}", "--zenoh-mode", "client",
                              "--log-level", "info")
        refused = subprocess.run(stray_cmd, capture_output=True, text=True, timeout=120)
        assert refused.returncode == 1, refused.stdout + refused.stderr
        assert refused.stderr.strip().splitlines()[-1] == (
            f"triax ingest: cannot reach the bus: tcp/127.0.0.1:{a.bus_port} is the bus of a "
            "local triax up run, whose router takes data only from that run's services; pass "
            "--zenoh-auth with one of its services' credentials, or start a run of your own on "
            "other ports"), refused.stderr
        # the same stray holding the run's read-only password, with a simulator of its own:
        # it runs, and the router passes none of its samples on
        stray_sim = subprocess.Popen(triax_cmd("sim", "--tcp", str(sim_port), "--rate", "500",
                                               "--duration", "60", "--scenario", "TN2-AXYZ"),
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        assert stray_sim.stdout.readline().strip() == f"socket://127.0.0.1:{sim_port}"  # listens
        stray = subprocess.Popen([*stray_cmd, "--zenoh-auth",
                                  str(run_dir(a.bus_port) / "reader.auth")],
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        stray_lines, _ = collect_lines(stray.stdout)
        reading = f"reading socket://127.0.0.1:{sim_port}"
        assert wait_for(lambda: any(reading in line for line in stray_lines), 60), stray_lines
        time.sleep(5)  # the stray publishes the simulator's samples meanwhile
        for p in (stray, stray_sim):
            p.terminate()
            p.wait(timeout=20)
        time.sleep(2)
        assert a.stop() == 0, a.text[-3000:]
        assert c.stop() == 0, c.text[-3000:]
    finally:
        for p in (stray, stray_sim):
            if p is not None and p.poll() is None:
                p.kill()
        for run in (a, c):
            if run is not None:
                run.stop()
    topics_a, topics_c = recorded(tmp_path / "a"), recorded(tmp_path / "c")
    n_a = check_run(topics_a, "iso-a", run_a)
    n_c = check_run(topics_c, "iso-b", run_c)
    foreign_a, foreign_c = foreign_seen(topics_a, "iso-a"), foreign_seen(topics_c, "iso-b")
    # the stray holds no password of run a's that may put: its router passed none of it on
    assert foreign_a == dict.fromkeys(CONSUMERS, 0), foreign_a
    assert foreign_c == dict.fromkeys(CONSUMERS, 0), foreign_c
    print(f"\nrun a: {n_a} IMU samples = madgwick estimates; the stray refused; "
          "with the reader's password, its samples dropped by the router; "
          f"run c: {n_c} = {n_c}; second up refused in {refused_in:.1f} s")


def test_foreign_samples_are_refused_by_every_consumer_in_process():
    """The same rule without processes: one run's estimator, evaluator and recorder on a bus
    that a second source (another run) publishes on, same keys."""
    from test_recorder import messages
    from triax.schemas import ImuSample, ReferenceAttitude, keys
    from triax.services.estimate.service import EstimatorConfig, EstimatorService
    from triax.services.evaluate.foxglove_bridge import BridgeCore
    from triax.services.evaluate.live import EvaluatorConfig, EvaluatorService
    from triax.services.evaluate.recorder import RecorderCore

    from triax.bus import BusSettings, open_bus, open_router
    from triax.recording import LogWriter

    rig = "iso-p"
    ep = f"tcp/127.0.0.1:{free_port()}"
    hub = open_router(BusSettings(listen=(ep,), run_id="mine"))  # routes between the others
    mine = open_bus(BusSettings(connect=(ep,), mode="client", run_id="mine"))
    other = open_bus(BusSettings(connect=(ep,), mode="client", run_id="theirs"))
    est = EstimatorService(EstimatorConfig("madgwick", rig=rig), mine)
    ev = EvaluatorService(EvaluatorConfig(rig=rig, publish_hz=20), mine)
    writer = LogWriter(Path("/dev/null"))
    rec = RecorderCore(writer, hub.guard())
    bridge = BridgeCore(rig, hub.guard())
    lock = threading.Lock()

    def on_raw(k, p):
        with lock:
            rec.handle(k, p, time.time_ns())
            bridge.handle(k, p, time.time_ns())

    raw = hub.subscribe_raw(f"triax/{rig}/**", on_raw)
    threads = [threading.Thread(target=s.run, daemon=True) for s in (est, ev)]
    for t in threads:
        t.start()
    try:
        assert wait_for(lambda: est.state == "running" and ev.state == "running", 60)
        time.sleep(0.5)
        items = [(k, m) for k, m in messages(200, rig)
                 if isinstance(m, (ImuSample, ReferenceAttitude))]
        pubs = {(id(b), k): b.publisher(type(m), k) for b in (mine, other) for k, m in items[:2]}
        time.sleep(0.5)
        for k, m in items:  # both sources, interleaved, on the same keys
            pubs[(id(mine), k)].put(m)
            pubs[(id(other), k)].put(m.model_copy(update={"seq": m.seq + 5000}))
        assert wait_for(lambda: est.published == 200 and ev.core.counters["matched"] >= 200
                        and rec.counters["written"] >= 400, 20)
        time.sleep(0.5)
    finally:
        est.stop()
        ev.stop()
        for t in threads:
            t.join(10)
        raw.close()
        writer.close()
        for b in (other, mine, hub):
            b.close()
    assert est.received == 200 and est.core.counters["lost_samples"] == 0
    assert est.sub.foreign == 200
    assert ev.core.counters["matched"] == 200 and sum(s.foreign for s in ev.subs) == 200
    assert rec.guard.foreign == 400
    assert rec.by_key[keys.imu(rig)] == 200 and rec.by_key[keys.reference(rig)] == 200
    assert rec.by_key[keys.attitude(rig, "madgwick")] == 200  # its own run's estimates
    assert bridge.guard.foreign == 400  # the Foxglove bridge shows its run's only
