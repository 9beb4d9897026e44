"""The live evaluator's core: join by sequence number in any arrival order, run and window RMS
equal to the offline metrics, expiry, and live alignment."""

from __future__ import annotations

import random
import subprocess
import threading
import time

import numpy as np
import pytest
from support import free_port, stop_processes, wait_reports
from support import triax_cmd as _triax
from support import wait_for as _wait_for
from triax.schemas import (
    AttitudeEstimate,
    EvaluationStats,
    ReferenceAttitude,
    ServiceHealth,
    keys,
)
from triax.services.evaluate.align import align
from triax.services.evaluate.live import EvaluatorConfig, EvaluatorCore
from triax.services.evaluate.metrics import evaluate_quats

from triax.bus import BusSettings, open_bus
from triax.conventions import (
    euler_to_quat,
    ned_to_enu,
    quat_angle,
    quat_canonical,
    quat_conj,
    quat_from_axis_angle,
    quat_from_rotvec,
    quat_multiply,
    quat_to_euler,
)

RIG = "livetest"
RATE = 100.0
DT_NS = 10_000_000


def trajectory(n: int, seed: int = 0) -> np.ndarray:
    """Body→NED reference: roll/pitch swings, yaw through ±180° (the wrap matters)."""
    t = np.arange(n) / RATE
    e = np.stack([np.deg2rad(35) * np.sin(0.4 * t), np.deg2rad(25) * np.sin(0.27 * t + 1),
                  np.deg2rad(170) + np.deg2rad(60) * np.sin(0.15 * t)], axis=1)
    return quat_canonical(euler_to_quat(e))


def noisy(q: np.ndarray, deg: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.normal(size=(len(q), 3)), axis=0)
    walk = walk / np.abs(walk).max() * np.deg2rad(deg) + rng.normal(size=(len(q), 3)) * 0.003
    return quat_multiply(q, quat_from_rotvec(walk))


def ref_msg(k: int, q) -> ReferenceAttitude:
    return ReferenceAttitude(rig=RIG, seq=k, t_device_ns=k * DT_NS, t_host_ns=0,
                             quat_wxyz=tuple(q), euler_rad=tuple(quat_to_euler(q)))


def est_msg(variant: str, k: int, q) -> AttitudeEstimate:
    return AttitudeEstimate(rig=RIG, seq=k, t_device_ns=k * DT_NS, t_host_ns=0, variant=variant,
                            quat_wxyz=tuple(q), euler_rad=tuple(quat_to_euler(q)), input_seq=k,
                            input_t_device_ns=k * DT_NS, input_t_host_ns=0)


def feed(core: EvaluatorCore, msgs) -> None:
    for m in msgs:
        if isinstance(m, ReferenceAttitude):
            core.add_reference(m)
        else:
            core.add_estimate(m)


def offline(q_est_ned, q_ref_ned) -> dict:
    return evaluate_quats(ned_to_enu(q_est_ned), ned_to_enu(q_ref_ned))


def assert_rms_equal(rms, metrics: dict, tol=1e-9):
    pairs = {"roll_deg": "roll_rmse_deg", "pitch_deg": "pitch_rmse_deg", "yaw_deg": "yaw_rmse_deg",
             "total_deg": "total_rmse_deg", "heading_deg": "heading_rmse_deg",
             "inclination_deg": "inclination_rmse_deg"}
    for a, b in pairs.items():
        assert getattr(rms, a) == pytest.approx(metrics[b], abs=tol, rel=tol), a


def shuffled_messages(q_ref, variants: dict, seed: int, local: int | None = None):
    msgs = [ref_msg(k, q) for k, q in enumerate(q_ref)]
    for name, q_est in variants.items():
        msgs += [est_msg(name, k, q) for k, q in enumerate(q_est)]
    rng = random.Random(seed)
    if local is None:
        rng.shuffle(msgs)
    else:  # arrival order = device time + a random delay of up to `local` samples
        msgs.sort(key=lambda m: m.t_device_ns + rng.random() * local * DT_NS)
    return msgs


def test_shuffled_arrival_gives_the_offline_run_rms():
    n = 3000
    q_ref = trajectory(n)
    est = {"a": noisy(q_ref, 4.0, 1), "b": noisy(q_ref, 9.0, 2)}
    core = EvaluatorCore(EvaluatorConfig(rig=RIG, window_s=5.0, max_lag_s=1e6))
    feed(core, shuffled_messages(q_ref, est, seed=5))
    for name, q_est in est.items():
        s = core.stats(name)
        assert isinstance(s, EvaluationStats) and s.variant == name
        want = offline(q_est, q_ref)
        assert s.n_run == n == want["samples"] and s.n_missing == 0
        assert_rms_equal(s.run, want)
        # the window: the last 5 s of device time (t > t_newest − 5 s)
        t = np.arange(n) * DT_NS
        keep = t > t[-1] - 5_000_000_000
        assert s.n_window == keep.sum() == 500
        assert_rms_equal(s.window, offline(q_est[keep], q_ref[keep]))
        assert s.t_device_ns == t[-1] and s.window_s == 5.0
        assert s.q_align_body_wxyz is None and s.q_align_earth_wxyz is None
        # the message survives the bus encoding
        assert EvaluationStats.from_json(s.to_json()) == s
    # the two variants are told apart, and the wrap at ±180° yaw did not inflate the yaw RMS
    sa, sb = core.stats("a"), core.stats("b")
    assert sa.run.total_deg < sb.run.total_deg
    assert sa.run.yaw_deg < 10.0
    assert core.counters["join_time_mismatch"] == 0


def _shown_seqs(core: EvaluatorCore, taken: dict) -> list[int]:
    return [int(k) for batches in taken.values() for c in batches for k in c.input_seq]


def test_the_error_stream_does_not_depend_on_when_it_is_taken():
    """Thinned to 50 Hz of a 100 Hz reference (every second pair): taken after the first two
    pairs, before the third reference tells the rate, it gives nothing yet — and in the end
    the same pairs as when taken once at the end (it once gave pairs 0, 1, 2, 4)."""
    q_ref = trajectory(5)
    msgs = [m for k, q in enumerate(q_ref) for m in (ref_msg(k, q), est_msg("a", k, q))]
    once = EvaluatorCore(EvaluatorConfig(rig=RIG, error_hz=50.0))
    feed(once, msgs)
    want = _shown_seqs(once, once.take_errors())
    assert want == [0, 2, 4]
    early = EvaluatorCore(EvaluatorConfig(rig=RIG, error_hz=50.0))
    feed(early, msgs[:4])  # two references and two estimates: the rate not known yet
    assert early.take_errors() == {}
    feed(early, msgs[4:])
    assert _shown_seqs(early, early.take_errors()) == want
    # a stream too short to tell its rate still shows its pairs at the end
    short = EvaluatorCore(EvaluatorConfig(rig=RIG, error_hz=50.0))
    feed(short, msgs[:4])
    assert short.take_errors() == {}
    assert _shown_seqs(short, short.take_errors(final=True)) == [0, 1]


def test_sliding_window_while_streaming():
    n = 2000
    q_ref = trajectory(n)
    # the estimate gets much worse after sample 1200: the window sees it, the run dilutes it
    q_est = noisy(q_ref, 1.0, 3)
    q_est[1200:] = quat_multiply(q_est[1200:], quat_from_axis_angle([1.0, 0, 0], np.deg2rad(8)))
    core = EvaluatorCore(EvaluatorConfig(rig=RIG, window_s=3.0))
    msgs = shuffled_messages(q_ref, {"v": q_est}, seed=9, local=30)
    checked = 0
    for i, m in enumerate(msgs):
        feed(core, [m])
        if i % 700 == 699:
            s = core.stats("v")
            t_new = s.t_device_ns
            seen = {(m2.input_seq if isinstance(m2, AttitudeEstimate) else None)
                    for m2 in msgs[: i + 1]} - {None}
            refs = {m2.seq for m2 in msgs[: i + 1] if isinstance(m2, ReferenceAttitude)}
            matched = np.array(sorted(seen & refs))
            assert s.n_run == len(matched)
            assert_rms_equal(s.run, offline(q_est[matched], q_ref[matched]))
            w = matched[matched * DT_NS > t_new - 3_000_000_000]
            assert s.n_window == len(w)
            assert_rms_equal(s.window, offline(q_est[w], q_ref[w]))
            checked += 1
    assert checked >= 3
    s = core.stats("v")
    assert s.window.roll_deg > 7.0 > s.run.roll_deg


def test_unmatched_entries_expire_and_count_as_missing():
    n = 1500
    q_ref = trajectory(n)
    q_est = noisy(q_ref, 2.0, 4)
    lost_refs = set(range(300, 340))
    lost_est = set(range(800, 810))
    msgs = [m for m in shuffled_messages(q_ref, {"v": q_est}, seed=2, local=20)
            if not (isinstance(m, ReferenceAttitude) and m.seq in lost_refs)
            and not (isinstance(m, AttitudeEstimate) and m.input_seq in lost_est)]
    core = EvaluatorCore(EvaluatorConfig(rig=RIG, max_lag_s=1.0))
    peak = 0
    for m in msgs:
        feed(core, [m])
        pc = core.pending_counts()
        peak = max(peak, pc["pending_references"] + pc["pending_estimates"])
    core.expire()
    s = core.stats("v")
    assert s.n_missing == len(lost_refs)
    assert s.n_run == n - len(lost_refs) - len(lost_est)
    keep = np.array(sorted(set(range(n)) - lost_refs - lost_est))
    assert_rms_equal(s.run, offline(q_est[keep], q_ref[keep]))
    assert core.counters["refs_unused"] >= 1  # the references of the lost estimates
    # bounded memory: about max_lag (1 s = 100 samples) plus the expiry stride
    assert peak < 200


def test_join_by_device_time():
    n = 600
    q_ref = trajectory(n)
    q_est = noisy(q_ref, 3.0, 6)
    # reference seqs offset (a different counter), same device clock
    refs = [ref_msg(k, q).model_copy(update={"seq": k + 1000}) for k, q in enumerate(q_ref)]
    ests = [est_msg("v", k, q) for k, q in enumerate(q_est)]
    by_seq = EvaluatorCore(EvaluatorConfig(rig=RIG, join="seq"))
    feed(by_seq, refs + ests)
    assert by_seq.stats("v") is None  # nothing matches on seq
    by_t = EvaluatorCore(EvaluatorConfig(rig=RIG, join="t_device", max_lag_s=1e6))
    feed(by_t, ests + refs)
    s = by_t.stats("v")
    assert s.n_run == n
    assert_rms_equal(s.run, offline(q_est, q_ref))


def test_alignment_recovers_a_known_mounting_rotation():
    n = 4000
    q_ref = trajectory(n)
    q_s = quat_from_axis_angle([0.3, -1.0, 0.5], np.deg2rad(12.0))  # mounting
    q_e = quat_from_axis_angle([0.0, 0.0, 1.0], np.deg2rad(20.0))  # reference frame (NED)
    # q_ref = q_E ⊗ q_est ⊗ q_S
    q_true_est = quat_multiply(quat_multiply(quat_conj(q_e), q_ref), quat_conj(q_s))
    q_est = noisy(q_true_est, 0.3, 7)
    core = EvaluatorCore(EvaluatorConfig(rig=RIG, align=True, align_window_s=10.0,
                                         window_s=5.0))
    msgs = shuffled_messages(q_ref, {"v": q_est}, seed=1, local=10)
    first_stats_at = None
    for i, m in enumerate(msgs):
        feed(core, [m])
        if first_stats_at is None and i % 50 == 0 and core.stats("v") is not None:
            first_stats_at = i
    # nothing is scored before the 10 s window (≈ 2000 messages) is complete
    assert first_stats_at is not None and first_stats_at > 1900
    s = core.stats("v")
    assert s.n_run == n
    got_s = np.array(s.q_align_body_wxyz)
    got_e = np.array(s.q_align_earth_wxyz)
    assert np.degrees(quat_angle(quat_multiply(quat_conj(got_s), q_s))) < 0.3
    assert np.degrees(quat_angle(quat_multiply(quat_conj(got_e), q_e))) < 0.3
    assert s.run.total_deg < 1.0  # unaligned it would be ~25°
    # exactly the offline routine: align() (in ENU) on the window's pairs, applied to all
    win = np.arange(n)[np.arange(n) * DT_NS - 0 <= 10_000_000_000]
    matched_first = sorted(win)  # the window closes at the first pair 10 s after the first one
    a = align(ned_to_enu(q_est[matched_first]), ned_to_enu(q_ref[matched_first]))
    want = evaluate_quats(a.apply(ned_to_enu(q_est)), ned_to_enu(q_ref))
    # the live window closed on the first pair with t ≥ 10 s in arrival order, which may hold a
    # few more pairs than the ideal set: the alignment agrees to well below the noise
    assert abs(s.run.total_deg - want["total_rmse_deg"]) < 0.01
    unaligned = EvaluatorCore(EvaluatorConfig(rig=RIG))
    feed(unaligned, msgs)
    assert unaligned.stats("v").run.total_deg > 15.0


# ---- end to end: sim → ingest → estimate ×2 → evaluator, all real processes ----------------

E2E_RIG = "e2elive"
E2E_VARIANTS = ("madgwick", "ekf_dcm_ext")


@pytest.mark.slow
def test_pipeline_end_to_end(tmp_path, capsys):
    ep = f"tcp/127.0.0.1:{free_port()}"
    link = str(tmp_path / "rig.pty")
    rate, duration = 100, 8
    n = rate * duration
    lock = threading.Lock()
    est: dict[str, list[AttitudeEstimate]] = {v: [] for v in E2E_VARIANTS}
    stats: dict[str, list[EvaluationStats]] = {v: [] for v in E2E_VARIANTS}
    health: dict[str, ServiceHealth] = {}

    def on_est(m):
        with lock:
            est.setdefault(m.variant, []).append(m)

    def on_stats(m):
        with lock:
            stats.setdefault(m.variant, []).append(m)

    def on_health(m):
        with lock:
            health[m.service] = m

    bus = open_bus(BusSettings(listen=(ep,)))
    subs = [bus.subscribe(AttitudeEstimate, keys.attitude(E2E_RIG, "*"), on_est),
            bus.subscribe(EvaluationStats, keys.evaluation(E2E_RIG, "*"), on_stats),
            bus.subscribe(ServiceHealth, keys.health(E2E_RIG, "*"), on_health)]

    def common():
        # each service listens too, so that gossip can connect the services to each other
        # (peers do not forward for one another)
        return ["--rig", E2E_RIG, "--connect", ep, "--listen",
                f"tcp/127.0.0.1:{free_port()}", "--log-level", "warning"]

    t0 = time.monotonic()
    procs = [subprocess.Popen(_triax("ingest", "--port", link, "--backoff-max", "0.2",
                                     *common()))]
    procs += [subprocess.Popen(_triax("estimate", "--variant", v, "--rate", str(rate),
                                      *common())) for v in E2E_VARIANTS]
    procs.append(subprocess.Popen(_triax("evaluator", "--window", "3", "--publish-hz", "5",
                                         *common())))
    services = {"ingest", "evaluator", *(f"estimate-{v}" for v in E2E_VARIANTS)}
    sim = None
    try:
        # every service is up (the estimators have compiled their filter) and reaches us
        assert _wait_for(lambda: services <= set(health), 90), \
            f"no health from {services - set(health)}"
        t_up = time.monotonic() - t0
        time.sleep(1.5)  # gossip: the services' sessions find each other
        sim = subprocess.Popen(_triax("sim", "--pty", link, "--rate", str(rate), "--duration",
                                      str(duration), "--scenario", "TN2-XYZ", "--seed", "4"),
                               stdout=subprocess.DEVNULL)
        assert sim.wait(timeout=duration + 30) == 0

        def done():
            with lock:
                return all(len(est[v]) >= n and stats[v] and stats[v][-1].n_run >= n
                           for v in E2E_VARIANTS)

        _wait_for(done, 15)
        def seq(service):
            with lock:
                return health[service].seq if service in health else None

        assert wait_reports(seq, services, 1)  # one more health report of every service
    finally:
        if sim is not None and sim.poll() is None:
            sim.kill()
        stop_processes(procs)
        for s in subs:
            s.close()
        bus.close()

    lines = []
    for v in E2E_VARIANTS:
        got = est[v]
        # one estimate per IMU sample, in order, no gaps, carrying the input's identity
        assert [e.input_seq for e in got] == list(range(n)), v
        assert [e.seq for e in got] == list(range(n))
        assert not any(e.gap for e in got)
        assert len({e.params_hash for e in got}) == 1
        assert all(np.isfinite(e.quat_wxyz).all() for e in got)
        s = stats[v][-1]
        assert s.n_run == n and s.n_missing == 0, (v, s.n_run, s.n_missing)
        r = s.run
        vals = [r.roll_deg, r.pitch_deg, r.yaw_deg, r.total_deg, r.heading_deg,
                r.inclination_deg]
        assert all(np.isfinite(vals)), (v, vals)
        assert r.roll_deg < 5.0 and r.pitch_deg < 5.0 and r.inclination_deg < 5.0, (v, r)
        assert r.yaw_deg < 15.0 and r.total_deg < 15.0, (v, r)
        assert s.window is not None and 0 < s.n_window <= 3 * rate + 1
        # a stats stream at a few Hz while the data ran
        assert len(stats[v]) >= duration * 2
        lat = np.array([e.latency_s for e in got])
        lines.append(f"{v}: roll/pitch/yaw {r.roll_deg:.2f}/{r.pitch_deg:.2f}/{r.yaw_deg:.2f}°, "
                     f"total {r.total_deg:.2f}°, latency median {np.median(lat) * 1e6:.0f} µs")
        h = health[f"estimate-{v}"]
        assert h.counters["received"] == n == h.counters["published"], h.counters
        assert h.counters["dropped"] == 0 and h.counters["gaps"] == 0
    he = health["evaluator"]
    assert he.counters["matched"] == n * len(E2E_VARIANTS), he.counters
    assert he.counters["invalid"] == 0 and he.counters["foreign"] == 0
    with capsys.disabled():
        print(f"\npipeline e2e (services up in {t_up:.1f} s): " + "; ".join(lines))
