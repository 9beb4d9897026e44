"""The source guard (one source per key) and the health reporter every service uses, on a real
loopback bus; the status table reads the names they share."""

from __future__ import annotations

import logging
import time

import pytest
from support import free_port, wait_for
from triax.schemas import ImuSample, ServiceHealth, keys

from triax.bus import BusSettings, open_bus
from triax.health import SAMPLES, HealthFields, HealthReporter, Latencies
from triax.sources import Liveness, SourceGuard
from triax.status import Seen, format_status


def imu(seq: int, run: str = "", session: str = "s1") -> ImuSample:
    return ImuSample(rig="h1", seq=seq, t_device_ns=seq, t_host_ns=seq, run_id=run,
                     session_id=session, gyr_rad_s=(0, 0, 0), acc_m_s2=(0, 0, -9.81),
                     mag_gauss=(0.2, 0, 0.4))


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_a_run_takes_only_its_run_and_one_live_producer_per_key():
    """Issue 20: a new session on a key took it over at once — one message from a new session
    id left the real producer refused for the rest of the run."""
    live = Liveness()
    live.update("s1", True)
    g = SourceGuard("runA", liveness=live)
    k = keys.imu("h1")
    assert g.accept(k, "runA", "s1")
    assert not g.accept(k, "runB", "s9")  # another run
    assert not g.accept(k, "", "s8")  # a stray process outside any run
    assert not g.accept(k, "runA", "s2")  # a second producer while s1 lives: intruder
    assert g.accept(k, "runA", "s1")  # the owner keeps the key
    assert g.foreign == 2 and g.intruders == 1 and g.handovers == 0
    assert "intruder" in g.last_foreign and "s1" in g.last_foreign
    live.update("s1", False)  # its token is lost: crashed, restarted
    assert g.accept(k, "runA", "s2")  # the next one takes over, a counted event
    assert g.handovers == 1 and "gone" in g.last_handover
    assert not g.accept(k, "runA", "s1")  # the old one is retired: no mixing
    assert g.intruders == 2


def test_only_the_runs_variants_are_taken():
    g = SourceGuard("runA", variants=["madgwick"])
    assert g.accept(keys.attitude("h1", "madgwick"), "runA", "s1")
    assert g.accept(keys.attitude("h1", "board"), "runA", "s2")  # the source's own
    for key in (keys.attitude("h1", "fake"), keys.evaluation("h1", "fake"),
                keys.filter_state("h1", "fake")):
        assert not g.accept(key, "runA", "s3")
    assert g.accept(keys.imu("h1"), "runA", "s4")  # not a variant's key
    assert g.intruders == 3 and keys.attitude("h1", "fake") not in g.sources()


def test_outside_a_run_the_first_source_holds_a_key_until_it_falls_silent():
    clock = Clock()
    g = SourceGuard(takeover_s=2.0, clock=clock)
    k = keys.imu("h1")
    assert g.accept(k, "", "s1")
    clock.t = 1.0
    assert not g.accept(k, "", "s2")  # a second source while the first publishes
    assert g.accept(k, "", "s1")
    assert g.accept(keys.encoder("h1"), "", "s2")  # another key: its own first source
    clock.t = 3.5  # s1 silent for 2.5 s: a restarted producer may take over
    assert g.accept(k, "", "s2")
    assert not g.accept(k, "", "s1")
    assert g.intruders == 2 and g.handovers == 1
    assert g.sources()[k].session_id == "s2"


def test_reporter_rates_shared_names_errors_and_log_once(caplog):
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = open_bus(BusSettings(listen=(ep,)))
    b = open_bus(BusSettings(connect=(ep,), run_id="run7"))
    got: list[ServiceHealth] = []
    sub = a.subscribe(ServiceHealth, keys.health("h1", "svc"), got.append)
    clock = Clock()
    totals = {"n": 0}
    state = ["running"]
    rep = HealthReporter(b, "h1", "svc", lambda: HealthFields(
        state[0], {"write_errors": 2, "invalid": 1, "gaps": 5, "received": totals["n"]},
        {SAMPLES: totals["n"]}), clock=clock)
    try:
        time.sleep(0.5)
        clock.t, totals["n"] = 2.0, 300
        with caplog.at_level(logging.WARNING):
            for _ in range(3):
                rep.error("disk on fire", "disk")
            rep.error("other trouble", "other")
        m1 = rep.report()
        clock.t, totals["n"] = 3.0, 400
        m2 = rep.report()
        assert wait_for(lambda: len(got) == 2)
    finally:
        sub.close()
        b.close()
        a.close()
    assert m1.rates_hz[SAMPLES] == pytest.approx(150.0) and m2.rates_hz[SAMPLES] == 100.0
    assert [g.seq for g in got] == [0, 1]
    assert got[0].counters["errors"] == 3  # write_errors + invalid; gaps are not errors
    assert got[0].run_id == "run7" and got[0].session_id == b.source.session_id
    assert got[1].last_error == "other trouble"
    assert [r.message for r in caplog.records].count("disk on fire") == 1


def test_reporter_never_raises_and_bounds_what_it_sends():
    class Broken:
        source = None

        def publisher(self, *a, **k):
            return self

        def put(self, msg):
            raise OSError("network gone")

    class Src:
        fields = {"run_id": "", "session_id": ""}

    bus = Broken()
    bus.source = Src()
    rep = HealthReporter(bus, "h1", "svc", lambda: HealthFields(
        "running", {"huge": 2**80, "neg": -3}, {}))
    assert rep.report() is None  # logged once, never raised
    msg = rep.build()
    assert msg.counters["huge"] == 2**63 - 1 and msg.counters["neg"] == 0
    rep.error("x" * 5000)
    assert len(rep.build().last_error) == 1000


def test_latencies_give_p50_and_p99_of_the_interval():
    lat = Latencies()
    for i in range(1, 101):
        lat.add(i * 1e-6)
    got = lat.take()
    assert got == {"latency_p50_us": 50, "latency_p99_us": 99}
    assert lat.take() == {"latency_p50_us": 0, "latency_p99_us": 0}


def _health(service, state="running", **kw) -> ServiceHealth:
    return ServiceHealth(rig="h1", seq=0, t_device_ns=0, t_host_ns=0, service=service,
                         state=state, **kw)


def test_status_table_reads_the_shared_names_and_marks_the_silent_gone():
    now = 100.0
    ingest = _health("ingest", rates_hz={"bytes": 5600.0, "imu": 100.0, SAMPLES: 100.0},
                     counters={"errors": 0})
    est = _health("estimate-madgwick", rates_hz={SAMPLES: 99.5},
                  counters={"latency_p50_us": 150, "latency_p99_us": 2500, "queued": 3,
                            "errors": 4})
    router = _health("router")
    snap = {("r1", "ingest"): Seen(99.0, ingest, {"a": 99.0}),
            ("r1", "estimate-madgwick"): Seen(99.5, est, {"b": 99.5, "c": 99.0}),
            ("r1", "router"): Seen(90.0, router, {"d": 90.0})}
    rows = {line.split()[0]: line.split() for line in format_status(snap, now).splitlines()}
    assert rows["ingest"][2] == "100.0"  # samples, not bytes
    assert rows["estimate-madgwick"][1:8] == ["running", "×2", "99.5", "0.15", "2.50", "3", "4"]
    assert rows["router"][1] == "gone"  # not heard from for 10 s


class _Watch:
    """A HealthWatch's snapshot, set by hand."""

    def __init__(self, seen):
        self.opened_at = time.monotonic() - 10.0
        self.seen = seen

    def snapshot(self):
        return dict(self.seen)


def test_an_end_waits_for_a_consumer_that_has_not_yet_said_it_takes_the_stream():
    """A short replay: the estimator has acknowledged, the recorder's last report predates
    the end and does not yet say it takes the stream. The end is not complete until every live
    service has reported after it — then the recorder's acknowledgement is waited for."""
    from triax.schemas import StreamEnd

    from triax.health import source_tag
    from triax.status import wait_for_ends

    end = StreamEnd(rig="r", session_id="ab12", t_host_ns=1, samples=1500, next_seq=1500)
    ends = {keys.imu("r"): end}
    acked = {"in_imu": 1500, "eos_imu": 1500, "eos_imu_taken": 1500,
             "eos_imu_source": source_tag("ab12")}

    def seen(service, counters, at):
        return Seen(at, ServiceHealth(rig="r", seq=0, t_device_ns=0, t_host_ns=1,
                                      service=service, state="running", counters=counters))

    now = time.monotonic()
    watch = _Watch({("", "estimate-m"): seen("estimate-m", acked, now + 1.0),
                    ("", "recorder"): seen("recorder", {}, now - 0.5)})
    t0 = time.monotonic()
    report = wait_for_ends(watch, ends, timeout_s=0.6)
    assert time.monotonic() - t0 >= 0.55  # not answered while the recorder was unheard
    # the recorder reports taking it, not yet its end: incomplete, and said so
    watch.seen[("", "recorder")] = seen("recorder", {"in_imu": 1280}, time.monotonic() + 1)
    report = wait_for_ends(watch, ends, timeout_s=0.3)
    assert not report.complete and report.taken["recorder"] == {"imu": None}
    # acknowledged: complete at once
    watch.seen[("", "recorder")] = seen("recorder", acked, time.monotonic() + 1)
    t0 = time.monotonic()
    report = wait_for_ends(watch, ends, timeout_s=5.0)
    assert report.complete and not report.lost() and time.monotonic() - t0 < 1.0


def test_an_error_has_an_age_and_one_of_a_spell_of_trouble_clears_on_recovery():
    """Issue 20: triax status kept ingest's start-up "Connection refused" as its last error
    after it recovered, with no age."""
    from triax.health import ERROR_AGE

    class Bus:
        class source:  # noqa: N801
            fields = {"run_id": "", "session_id": ""}

        def publisher(self, *a, **k):
            return self

        def put(self, msg):
            pass

    clock = Clock()
    state = ["connecting"]
    rep = HealthReporter(Bus(), "h1", "ingest", lambda: HealthFields(state[0]), clock=clock)
    rep.build()
    rep.error("cannot open socket://127.0.0.1:5760: Connection refused")
    clock.t = 5.0
    msg = rep.build()
    assert "refused" in msg.last_error and msg.counters[ERROR_AGE] == 5
    seen = Seen(0.0, msg)
    assert format_status({("", "ingest"): seen}, now=1.0).rstrip().endswith(
        "Connection refused (6 s ago)")  # its age when reported, plus since it was heard
    state[0] = "running"  # connected: the start-up error is over
    clock.t = 6.0
    msg = rep.build()
    assert msg.last_error is None and ERROR_AGE not in msg.counters
    rep.error("could not convert records: bad")  # an error while running stays, with its age
    clock.t = 9.0
    msg = rep.build()
    assert msg.last_error.startswith("could not convert") and msg.counters[ERROR_AGE] == 3


def test_a_publishers_health_lists_the_stream_ends_its_session_published():
    """``triax up`` reads a stopped service's ends from its final health: the counters come
    from the session's own record of what ``Publisher.end`` sent, not from the service."""
    from triax.health import ended_counters
    from triax.status import EndSeen, health_ends

    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_bus(BusSettings(listen=(ep,), run_id="run8")) as bus:
        pub = bus.publisher(ImuSample, keys.imu("h1"))
        status = bus.publisher(ServiceHealth, keys.health("h1", "other"), data=False)
        rep = HealthReporter(bus, "h1", "ingest", lambda: HealthFields("running"))
        for seq in (0, 1, 7):  # a gap: next_seq and samples differ
            pub.put(imu(seq, run="run8"))
        assert not any(k.startswith("ended_") for k in rep.build().counters)
        end = pub.end()
        assert status is not None  # a status key has no end, and is never listed
        msg = rep.build()
        assert msg.counters["ended_imu"] == end.next_seq == 8
        assert msg.counters["ended_imu_samples"] == end.samples == 3
        assert health_ends(msg) == {"imu": EndSeen(8, 3, bus.source.session_id)}
    assert ended_counters({"not/a/data/key": end}) == {}
