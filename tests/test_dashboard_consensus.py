"""The dashboard's agreement table without a reference (services/evaluate/dashboard/consensus.py):
each variant against the consensus of the others, paired exactly by input_seq — known offsets,
shuffled arrival, dropped samples, late and duplicate estimates, bounds, hostile values — and
through the dashboard core (the ``consensus`` event, nothing with a reference)."""

from __future__ import annotations

import random

import numpy as np
import pytest
from test_dashboard import FakeClock, err_msg
from triax.schemas import AttitudeEstimate, codec
from triax.services.evaluate.dashboard.consensus import SCORE_BATCH, Consensus, deviations
from triax.services.evaluate.dashboard.server import DashboardConfig, DashboardCore

from triax.conventions import euler_to_quat, quat_average

RATE = 100  # Hz: input_seq i is at device time i / RATE


def stream(offset_deg=(0.0, 0.0, 0.0), n=1000, start=0):
    """A variant's estimates of input_seq start…start+n-1: a slow tumble plus a constant offset
    in roll/pitch/yaw. → seqs, t_ns, quats."""
    seqs = np.arange(start, start + n)
    e = np.stack([20 * np.sin(seqs / 150) + offset_deg[0], 10 * np.cos(seqs / 90) + offset_deg[1],
                  0.7 * seqs + offset_deg[2]], axis=1)  # yaw wraps through ±180° many times
    return seqs, seqs * (1_000_000_000 // RATE), euler_to_quat(np.radians(e))


OFFSETS = {"madgwick": (0.0, 0.0, 0.0), "ekf_dcm": (0.0, 0.0, 5.0), "eskf": (0.0, 0.0, 0.0)}


def chunks(variant, seqs, t, q, size=16):
    return [(variant, seqs[i:i + size], t[i:i + size], q[i:i + size])
            for i in range(0, len(seqs), size)]


def test_chordal_mean_and_deviations_of_known_rotations():
    a = euler_to_quat(np.radians([10.0, 0.0, 0.0]))
    b = euler_to_quat(np.radians([30.0, 0.0, 0.0]))
    mid = quat_average(np.stack([a, -b]))  # sign-invariant
    mid = mid * np.sign(mid[0])
    assert np.allclose(mid, euler_to_quat(np.radians([20.0, 0.0, 0.0])), atol=1e-9)
    euler, total, spread = deviations(np.stack([a, b])[None])
    assert np.allclose(euler[0, :, 0], [-20.0, 20.0]) and np.allclose(total[0], 20.0)
    assert spread[0] == pytest.approx(10.0)
    # yaw across the wrap: +178° against −178° is 4°, not 356°
    c = euler_to_quat(np.radians([0.0, 0.0, 178.0]))
    d = euler_to_quat(np.radians([0.0, 0.0, -178.0]))
    euler, total, _ = deviations(np.stack([c, d])[None])
    assert np.allclose(euler[0, :, 2], [-4.0, 4.0]) and np.allclose(total[0], 4.0)


def test_one_variant_off_by_5_deg_yaw_stands_out_whatever_the_arrival_order():
    clock = FakeClock()
    c = Consensus(window_s=10.0, clock=clock)
    batches = []
    for v, off in OFFSETS.items():
        batches += chunks(v, *stream(off))
    random.Random(7).shuffle(batches)  # variants and chunks in any order
    for b in batches:
        c.add(*b)
    clock.t += 5.0  # every input_seq has waited long enough
    r = c.report()
    assert r["counts"]["scored"] == 1000 and r["pending"] == 0
    assert r["counts"]["late"] == 0 and r["counts"]["duplicate"] == 0
    odd, others = r["variants"]["ekf_dcm"], [r["variants"][v] for v in ("madgwick", "eskf")]
    assert odd["yaw_deg"] == pytest.approx(5.0, abs=0.05)
    assert odd["total_deg"] == pytest.approx(5.0, abs=0.05)
    assert odd["roll_deg"] < 0.2 and odd["pitch_deg"] < 0.2
    for o in others:  # each against the mean of ekf_dcm (+5°) and the other (0°): 2.5°
        assert o["total_deg"] == pytest.approx(2.5, abs=0.05)
        assert o["yaw_deg"] == pytest.approx(2.5, abs=0.05)
    assert r["worst"] == "ekf_dcm"
    # spread: angles from the common mean 10/3°, 5/3°, 5/3° → RMS √(150/27)
    assert r["spread_deg"] == pytest.approx(np.sqrt(150 / 27), abs=0.05)
    # the window holds the last 10 s of device time: all 1000 samples of these 10 s
    assert all(x["n_window"] == 1000 and x["missing"] == 0 for x in r["variants"].values())


def test_pairs_only_by_input_seq_dropped_samples_counted_not_mispaired():
    clock = FakeClock()
    c = Consensus(window_s=10.0, clock=clock)
    seqs, t, q = stream(OFFSETS["madgwick"])
    c.add("madgwick", seqs, t, q)
    seqs, t, q = stream(OFFSETS["eskf"])
    c.add("eskf", seqs, t, q)
    seqs, t, q = stream(OFFSETS["ekf_dcm"])
    keep = np.ones(len(seqs), bool)
    keep[100:400] = False  # ekf_dcm lost 300 samples
    # if a lost sample were filled by a neighbour in time (nearest t) the deviations would grow:
    # at 0.7°/sample of yaw a neighbour one sample off is 0.7° away
    c.add("ekf_dcm", seqs[keep], t[keep], q[keep])
    clock.t += 5.0
    r = c.report()
    odd = r["variants"]["ekf_dcm"]
    assert odd["missing"] == 300 and odd["n_run"] == 700
    assert odd["total_deg"] == pytest.approx(5.0, abs=0.05)
    for v in ("madgwick", "eskf"):
        x = r["variants"][v]
        assert x["n_run"] == 1000 and x["missing"] == 0
        # 700 samples against (0° and 5°)/2 = 2.5°, 300 against the other alone: 0°
        assert x["total_deg"] == pytest.approx(np.sqrt(0.7 * 2.5 ** 2), abs=0.05)
    # a late estimate of an input_seq already scored is counted, never paired again
    c.add("ekf_dcm", seqs[150:160], t[150:160], q[150:160])
    c.add("madgwick", seqs[:5], t[:5], q[:5])
    clock.t += 5.0
    r2 = c.report()
    assert r2["counts"]["late"] == 15 and r2["variants"]["ekf_dcm"]["n_run"] == 700


def test_in_order_streams_are_scored_as_soon_as_every_variant_has_them():
    clock = FakeClock()
    c = Consensus(window_s=10.0, clock=clock)
    data = {v: stream(off, n=400) for v, off in OFFSETS.items()}
    for v, (s, t, q) in data.items():  # the first second: every variant heard
        c.add(v, s[:100], t[:100], q[:100])
    clock.t += 1.5
    for i in range(100, 400, 10):
        for v, (s, t, q) in data.items():
            c.add(v, s[i:i + 10], t[i:i + 10], q[i:i + 10])
        assert len(c.pending) == 0  # complete at once: nothing waits
    r = c.report()
    assert r["counts"]["scored"] == 400 and r["variants"]["ekf_dcm"]["missing"] == 0


def test_duplicates_invalid_quaternions_and_a_lone_variant():
    clock = FakeClock()
    c = Consensus(clock=clock)
    s, t, q = stream(n=50)
    c.add("a", s, t, q)
    c.add("a", s[:10], t[:10], q[:10])  # the same input_seqs again
    bad = q.copy()
    bad[:5] *= 1e200  # norm out of range (a hostile publisher), bad[5:10] zero
    bad[5:10] = 0.0
    c.add("b", s[:10], t[:10], bad[:10])
    clock.t += 5.0
    r = c.report()
    assert r["counts"]["duplicate"] == 10 and r["counts"]["invalid"] == 10
    assert r["variants"]["a"]["alone"] == 50 and r["variants"]["a"]["n_run"] == 0
    assert r["variants"]["a"]["total_deg"] is None and r["spread_deg"] is None


def test_window_and_memory_are_bounded():
    clock = FakeClock()
    c = Consensus(window_s=2.0, max_pending=500, clock=clock)
    n = 20_000  # 200 s at 100 Hz
    data = {v: stream(off, n=n) for v, off in OFFSETS.items()}
    for i in range(0, n, 100):
        clock.t += 0.1
        for v, (s, t, q) in data.items():
            c.add(v, s[i:i + 100], t[i:i + 100], q[i:i + 100])
            assert len(c.pending) <= 500
    clock.t += 5.0
    r = c.report()
    assert r["counts"]["scored"] == n
    assert all(x["n_window"] <= 2.0 * RATE + 10 for x in r["variants"].values())
    assert all(x["n_run"] == n for x in r["variants"].values())
    # the window's rows and at most one scoring pass more (SCORE_BATCH, overshot by one add)
    assert all(st.window.rows_kept() <= 2.0 * RATE + SCORE_BATCH + 100
               for st in c.variants.values())
    assert len(c._done) <= 500 and len(c._done_set) <= 500
    # the device clock goes back (the rig restarted, input_seq from 0 again): a fresh window
    for v, off in OFFSETS.items():
        c.add(v, *stream(off, n=100))
    clock.t += 5.0
    r = c.report()
    assert r["counts"]["restarts"] == 1
    assert all(x["n_window"] == 100 for x in r["variants"].values())


def test_max_variants_evicts_the_longest_silent():
    clock = FakeClock()
    c = Consensus(max_variants=3, clock=clock)
    s, t, q = stream(n=10)
    for i in range(10):
        clock.t += 0.1
        c.add(f"v{i}", s, t, q)
    assert len(c.variants) == 3 and sorted(c.variants) == ["v7", "v8", "v9"]
    assert c.counts["evicted"] == 7


def estimates(variant, seqs, t, q) -> codec.Columns:
    from triax.conventions import quat_to_euler
    return codec.columns(AttitudeEstimate, "r", variant=variant, seq=seqs, t_device_ns=t,
                         t_host_ns=t, quat_wxyz=q, euler_rad=quat_to_euler(q), input_seq=seqs,
                         input_t_device_ns=t, input_t_host_ns=t)


def test_core_sends_the_consensus_of_unscored_variants_and_nothing_with_a_reference():
    clock = FakeClock()
    core = DashboardCore(DashboardConfig(rig="r"), clock=clock)
    events = []
    data = {v: stream(off, n=600) for v, off in OFFSETS.items()}
    for i in range(0, 600, 20):
        clock.t += 0.2
        for v, (s, t, q) in data.items():
            events += core.on_estimates(estimates(v, s[i:i + 20], t[i:i + 20], q[i:i + 20]))
    got = [d for name, d in events if name == "consensus"]
    assert got, [name for name, _ in events]
    last = got[-1]
    assert sorted(last["variants"]) == sorted(OFFSETS)
    assert last["variants"]["ekf_dcm"]["total_deg"] == pytest.approx(5.0, abs=0.05)
    assert core.snapshot()["consensus"]["variants"]["ekf_dcm"]["yaw_deg"] == \
        pytest.approx(5.0, abs=0.05)
    # the estimates stop: the last input_seqs are scored once they waited, and sent by tick()
    # (the service calls it between drains) — once, not again while nothing changes
    clock.t += 0.6
    core.tick()  # what was scored since the last event
    clock.t += 0.6
    assert core.tick() == []  # nothing changed
    partial = stream(OFFSETS["madgwick"], n=10, start=600)
    core.on_estimates(estimates("madgwick", *partial))
    clock.t += 2.0
    final = core.tick()
    assert [name for name, _ in final] == ["consensus"]
    assert final[0][1]["variants"]["ekf_dcm"]["missing"] == 10
    clock.t += 1.0
    assert core.tick() == []
    # a reference appears: the evaluator scores them; the variants leave the agreement table
    clock.t += 1.0
    for v in OFFSETS:
        core.on_errors(err_msg(v, 700, 7.0))
    told = [d for name, d in core.outbox if name == "consensus"]  # the pages are told
    assert len(told) == 3 and told[-1]["variants"] == {}
    events = []
    for v, (s, t, q) in data.items():
        events += core.on_estimates(estimates(v, s[:20] + 1000, t[:20], q[:20]))
    assert core.snapshot()["consensus"] is None
    assert not [d for name, d in events if name == "consensus" and d["variants"]]


def test_core_with_a_reference_from_the_start_sends_no_consensus():
    clock = FakeClock()
    core = DashboardCore(DashboardConfig(rig="r"), clock=clock)
    events = []
    for i in range(50):
        clock.t += 0.05
        for v in OFFSETS:
            events += core.on_errors(err_msg(v, i, i * 0.01))
            s, t, q = stream(OFFSETS[v], n=1, start=i)
            events += core.on_estimates(estimates(v, s, t, q))
    assert not [name for name, _ in events if name == "consensus"]
    assert core.snapshot()["consensus"] is None
