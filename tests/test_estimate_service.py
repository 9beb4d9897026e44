"""The estimator service: EstimatorCore against the batch filter, gaps, bad samples, params,
and the service loop over real Zenoh sessions on loopback."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
from support import free_port, wait_for
from triax.schemas import (
    AttitudeEstimate,
    FilterStateSample,
    ImuBatch,
    ImuSample,
    ServiceHealth,
    keys,
)
from triax.schemas.imu import MISSING_MAG
from triax.services.estimate import Flag, make_filter
from triax.services.estimate.service import (
    EstimatorConfig,
    EstimatorCore,
    EstimatorService,
    load_params,
    service_name,
)
from triax.services.ingest.sim import simulate

from triax.bus import BusSettings, open_bus

RIG = "esttest"


def samples_from_sim(n_s: float = 6.0, rate_hz: float = 100.0, drop=(), t_scale=None):
    """ImuSamples from the simulator; ``drop`` removes those seqs (a gap)."""
    sim = simulate("TN2-XYZ", rate_hz, n_s, seed=3)
    out = []
    for k in range(len(sim)):
        if k in drop:
            continue
        t_ns = int(sim.t_us[k]) * 1000
        if t_scale is not None:
            t_ns = t_scale(k, t_ns)
        out.append(ImuSample(rig=RIG, seq=k, t_device_ns=t_ns, t_host_ns=time.time_ns(),
                             gyr_rad_s=tuple(sim.gyr[k]), acc_m_s2=tuple(sim.acc[k]),
                             mag_gauss=tuple(sim.mag[k])))
    return out


def arrays(samples):
    gyr = np.array([s.gyr_rad_s for s in samples])
    acc = np.array([s.acc_m_s2 for s in samples])
    mag = np.array([s.mag_gauss for s in samples])
    t = np.array([s.t_device_ns for s in samples]) * 1e-9
    return gyr, acc, mag, t


@pytest.mark.parametrize("variant", ["madgwick", "ekf_dcm_ext"])
def test_core_equals_batch_run_with_gap(variant):
    samples = samples_from_sim(drop=set(range(200, 215)))
    core = EstimatorCore(variant, RIG, 100.0)
    out = [core.process(s) for s in samples]
    assert all(o is not None for o in out)
    gyr, acc, mag, t = arrays(samples)
    ref = make_filter(variant, 100.0, frame="NED").run(gyr, acc, mag, timestamps_s=t)
    q = np.array([o.quat_wxyz for o in out])
    assert np.max(np.abs(q - ref.quat)) < 1e-12
    assert [o.flags for o in out] == ref.flags.tolist()
    assert np.max(np.abs(np.array([o.euler_rad for o in out]) - ref.euler_rad)) < 1e-12
    # input identity carried, own stream counter, variant and params hash
    assert [o.input_seq for o in out] == [s.seq for s in samples]
    assert [o.input_t_device_ns for o in out] == [s.t_device_ns for s in samples]
    assert [o.input_t_host_ns for o in out] == [s.t_host_ns for s in samples]
    assert [o.t_device_ns for o in out] == [s.t_device_ns for s in samples]
    assert [o.seq for o in out] == list(range(len(samples)))
    assert {o.variant for o in out} == {variant}
    assert {o.params_hash for o in out} == {make_filter(variant, 100.0).params_hash()}
    # the gap: flagged on exactly the first sample after it, with the real dt
    gaps = [o.input_seq for o in out if o.gap]
    assert gaps == [215]
    assert core.counters["gaps"] == 1 and core.counters["lost_samples"] == 15
    core2 = EstimatorCore(variant, RIG, 100.0)
    for s in samples:
        core2.process(s)
        if s.seq == 215:
            assert core2.last_dt_s == pytest.approx(0.16, abs=1e-9)
            break
    # the estimate is not trivial: the table moves and the filter follows it
    assert np.ptp(q[:, 1:], axis=0).max() > 0.2


def test_core_rate_change_uses_device_dt():
    # 100 Hz for the first half, then 200 Hz timestamps: dt follows the device clock
    def t_scale(k, t_ns):
        return t_ns if k < 300 else 3_000_000_000 + (k - 300) * 5_000_000

    samples = samples_from_sim(t_scale=t_scale)
    core = EstimatorCore("madgwick", RIG, 100.0)
    dts = []
    out = []
    for s in samples:
        out.append(core.process(s))
        dts.append(core.last_dt_s)
    assert dts[0] == pytest.approx(0.01)
    assert dts[100] == pytest.approx(0.01) and dts[400] == pytest.approx(0.005)
    assert not any(o.gap for o in out)
    gyr, acc, mag, t = arrays(samples)
    ref = make_filter("madgwick", 100.0).run(gyr, acc, mag, timestamps_s=t)
    assert np.max(np.abs(np.array([o.quat_wxyz for o in out]) - ref.quat)) < 1e-12


def test_core_bad_samples_do_not_crash():
    samples = samples_from_sim(n_s=3.0)
    nan = float("nan")
    bad_seqs = {50: "gyr_rad_s", 51: "gyr_rad_s", 60: "acc_m_s2", 70: "acc_m_s2"}
    stream = [s.model_copy(update={bad_seqs[s.seq]: (nan, 0.0, 0.0)}) if s.seq in bad_seqs
              else s for s in samples]
    core = EstimatorCore("ekf_dcm_ext", RIG, 100.0)
    out = [core.process(s) for s in stream]
    assert all(o is not None for o in out)
    q = np.array([o.quat_wxyz for o in out])
    assert np.isfinite(q).all()
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert core.counters["bad_inputs"] == 4 and core.counters["held"] >= 4
    # a bad sample repeats the previous estimate, flagged HELD ...
    for k in bad_seqs:
        assert out[k].flags & Flag.HELD
        assert out[k].quat_wxyz == out[k - 1 if k - 1 not in bad_seqs else k - 2].quat_wxyz
    # ... and is never fed to the filter: the good samples equal the batch filter without them
    good = [i for i, s in enumerate(stream) if s.seq not in bad_seqs]
    gyr, acc, mag, t = arrays([stream[i] for i in good])
    ref = make_filter("ekf_dcm_ext", 100.0).run(gyr, acc, mag, timestamps_s=t)
    assert np.max(np.abs(q[good] - ref.quat)) < 1e-12
    # the dt after the bad pair runs from the last good sample
    core2 = EstimatorCore("ekf_dcm_ext", RIG, 100.0)
    for s in stream[:53]:
        core2.process(s)
    assert core2.last_dt_s == pytest.approx(0.03, abs=1e-9)
    # a bad first sample: identity, flagged uninitialised
    first = EstimatorCore("madgwick", RIG, 100.0).process(stream[50])
    assert first.quat_wxyz == (1.0, 0.0, 0.0, 0.0)
    assert first.flags & Flag.UNINITIALISED and first.flags & Flag.HELD
    # the messages survive the bus encoding
    for o in out:
        assert AttitudeEstimate.from_json(o.to_json()) == o


def _mag_lost(stream, seqs, how):
    nan = float("nan")
    if how == "nan":
        return [s.model_copy(update={"mag_gauss": (nan, 0.0, 0.0)}) if s.seq in seqs else s
                for s in stream]
    return [ImuSample(**{**s.model_dump(), "missing": MISSING_MAG}) if s.seq in seqs else s
            for s in stream]


@pytest.mark.parametrize("how", ["nan", "missing"])
def test_core_runs_a_sample_without_its_magnetometer_6d(how):
    """Only the magnetometer missing: the sample still goes through the filter, without it
    (NO_MAG, not HELD) — the estimate equals update(gyr, acc, None) there."""
    stream = _mag_lost(samples_from_sim(n_s=3.0), {70, 71, 150}, how)
    core = EstimatorCore("ekf_dcm_ext", RIG, 100.0)
    out = [core.process(s) for s in stream]
    assert core.counters["bad_inputs"] == 0 and core.counters["mag_missing"] == 3
    assert [o.input_seq for o in out if o.flags & Flag.NO_MAG] == [70, 71, 150]
    assert not any(o.flags & Flag.HELD for o in out)
    ref = make_filter("ekf_dcm_ext", 100.0)
    for s in stream:
        mag = None if s.seq in (70, 71, 150) else s.mag_gauss
        att = ref.update(s.gyr_rad_s, s.acc_m_s2, mag, dt=0.01)
    assert np.max(np.abs(np.array(out[-1].quat_wxyz) - att.quat)) < 1e-12


@pytest.mark.parametrize("variant", ["madgwick", "vqf"])
def test_core_batches_equal_one_by_one(variant):
    """process_batch (numpy and run(), in batches of 64) gives exactly what process() gives
    sample by sample: over a gap, bad gyro/accel samples and a lost magnetometer."""
    nan = float("nan")
    stream = samples_from_sim(n_s=4.0, drop=set(range(100, 110)))
    stream = [ImuSample(**{**s.model_dump(), "gyr_rad_s": (nan, 0.0, 0.0)})
              if s.seq in (40, 41, 300) else s for s in stream]  # validated: missing set
    stream = _mag_lost(stream, {60, 61, 62, 250}, "missing")
    one = EstimatorCore(variant, RIG, 100.0)
    want = [one.process(s) for s in stream]
    many = EstimatorCore(variant, RIG, 100.0)
    got = []
    for i in range(0, len(stream), 64):
        got += many.process_batch(ImuBatch.from_samples(stream[i:i + 64])).samples()
    assert many.counters == one.counters
    assert [o.flags for o in got] == [o.flags for o in want]
    assert [o.gap for o in got] == [o.gap for o in want]
    assert np.max(np.abs(np.array([o.quat_wxyz for o in got])
                         - np.array([o.quat_wxyz for o in want]))) < 1e-12


def test_core_time_backwards_and_duplicates():
    samples = samples_from_sim(n_s=1.0)
    s = samples
    stream = [*s[:10], s[9], s[10].model_copy(update={"t_device_ns": 0}), *s[11:20]]
    core = EstimatorCore("madgwick", RIG, 100.0)
    out = [core.process(x) for x in stream]
    assert [o.input_seq for o in out if o.gap] == [9]  # the repeated seq
    assert core.counters["time_backwards"] == 2  # the repeat's equal time, then t = 0
    assert core.counters["gaps"] == 1 and core.counters["lost_samples"] == 0
    assert all(np.isfinite(o.quat_wxyz).all() for o in out)


def test_params_from_file_and_flags(tmp_path):
    js = tmp_path / "p.json"
    js.write_text(json.dumps({"beta_rad_s": 0.1, "gyro_bias_from_rest": False}))
    toml = tmp_path / "p.toml"
    toml.write_text("[madgwick]\nbeta_rad_s = 0.2\n")
    assert load_params("madgwick", str(js), None) == {"beta_rad_s": 0.1,
                                                      "gyro_bias_from_rest": False}
    assert load_params("madgwick", str(toml), ["beta_rad_s=0.3"]) == {"beta_rad_s": 0.3}
    p = load_params("madgwick", None, ["gyro_bias_from_rest=false", "rest_max_s=5"])
    core = EstimatorCore("madgwick", RIG, 100.0, p)
    assert core.filter.params.gyro_bias_from_rest is False
    assert core.filter.params.rest_max_s == 5.0
    default = EstimatorCore("madgwick", RIG, 100.0)
    assert core.params_hash != default.params_hash
    with pytest.raises(ValueError):
        load_params("madgwick", None, ["beta"])
    with pytest.raises(ValueError):  # pydantic's ValidationError is a ValueError
        EstimatorCore("madgwick", RIG, 100.0, {"no_such_param": 1})


def test_vqf_peer_core():
    pytest.importorskip("vqf")
    samples = samples_from_sim(n_s=2.0)
    core = EstimatorCore("vqf", RIG, 100.0)
    out = [core.process(s) for s in samples]
    gyr, acc, mag, _ = arrays(samples)
    ref = make_filter("vqf", 100.0, frame="NED").run(gyr, acc, mag)
    assert np.max(np.abs(np.array([o.quat_wxyz for o in out]) - ref.quat)) < 1e-9
    assert out[0].params_hash == make_filter("vqf", 100.0).params_hash()


# ---- the service loop over Zenoh ------------------------------------------------------------


def test_service_over_zenoh_publishes_one_estimate_per_sample():
    ep = f"tcp/127.0.0.1:{free_port()}"
    test_bus = open_bus(BusSettings(listen=(ep,)))
    svc_bus = open_bus(BusSettings(connect=(ep,)))
    got: list[AttitudeEstimate] = []
    health: list[ServiceHealth] = []
    subs = [test_bus.subscribe(AttitudeEstimate, keys.attitude(RIG, "madgwick"), got.append),
            test_bus.subscribe(ServiceHealth, keys.health(RIG, service_name("madgwick")),
                               health.append)]
    svc = EstimatorService(EstimatorConfig("madgwick", rig=RIG, health_period_s=0.2),
                           svc_bus)
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    try:
        assert wait_for(lambda: health, 20), "no health from the estimator"
        pub = test_bus.publisher(ImuSample, keys.imu(RIG))
        samples = samples_from_sim(n_s=3.0, drop={100})
        time.sleep(0.3)  # the service's subscription reaches our session
        for s in samples:
            pub.put(s)
        assert wait_for(lambda: len(got) >= len(samples), 10)
        time.sleep(0.5)
    finally:
        svc.stop()
        th.join(timeout=5)
        wait_for(lambda: health and health[-1].state == "stopped", 3)
        for s in subs:
            s.close()
        svc_bus.close()
        test_bus.close()
    assert [e.input_seq for e in got] == [s.seq for s in samples]
    assert [e.input_seq for e in got if e.gap] == [101]
    gyr, acc, mag, t = arrays(samples)
    ref = make_filter("madgwick", 100.0).run(gyr, acc, mag, timestamps_s=t)
    assert np.max(np.abs(np.array([e.quat_wxyz for e in got]) - ref.quat)) < 1e-12
    assert all(0 < e.latency_s < 1.0 for e in got)
    last = health[-1]
    assert last.state == "stopped"
    assert last.counters["received"] == len(samples) == last.counters["published"]
    assert last.counters["dropped"] == 0 and last.counters["gaps"] == 1
    assert last.counters["lost_samples"] == 1
    assert any(h.rates_hz["imu"] > 0 for h in health)


def test_service_publishes_filter_state_rate_limited():
    """--filter-state: FilterStateSample on triax/<rig>/filter_state/<variant>, at most
    filter_state_hz per second, carrying f.state()'s bias and flags."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    test_bus = open_bus(BusSettings(listen=(ep,)))
    svc_bus = open_bus(BusSettings(connect=(ep,)))
    rig = "fstest"
    got: list[AttitudeEstimate] = []
    states: list[FilterStateSample] = []
    health: list[ServiceHealth] = []
    subs = [test_bus.subscribe(AttitudeEstimate, keys.attitude(rig, "ekf_dcm"), got.append),
            test_bus.subscribe(FilterStateSample, keys.filter_state(rig, "ekf_dcm"),
                               states.append),
            test_bus.subscribe(ServiceHealth, keys.health(rig, service_name("ekf_dcm")),
                               health.append)]
    svc = EstimatorService(EstimatorConfig("ekf_dcm", rig=rig, health_period_s=0.2,
                                           filter_state_hz=5.0), svc_bus)
    th = threading.Thread(target=svc.run, daemon=True)
    th.start()
    try:
        assert wait_for(lambda: health, 60), "no health from the estimator (compiling?)"
        pub = test_bus.publisher(ImuSample, keys.imu(rig))
        samples = [s.model_copy(update={"rig": rig}) for s in samples_from_sim(n_s=3.0)]
        time.sleep(0.3)
        t0 = time.monotonic()
        for s in samples:
            pub.put(s)
            time.sleep(0.004)  # ≈ 1.2 s in all
        assert wait_for(lambda: len(got) >= len(samples), 10)
        elapsed = time.monotonic() - t0
        time.sleep(0.3)
    finally:
        svc.stop()
        th.join(timeout=5)
        for s in subs:
            s.close()
        svc_bus.close()
        test_bus.close()
    assert 2 <= len(states) <= 5.0 * elapsed + 1
    assert [m.seq for m in states] == list(range(len(states)))
    assert all(m.variant == "ekf_dcm" and m.phase in ("calibrating", "running") for m in states)
    # the last one is the state after some sample: equal to a filter run up to it
    last = states[-1]
    n = last.input_seq + 1
    gyr, acc, mag, t = arrays(samples[:n])
    f = make_filter("ekf_dcm", 100.0)
    f.run(gyr, acc, mag, timestamps_s=t)
    st = f.state()
    np.testing.assert_allclose(last.gyro_bias_rad_s, st.gyro_bias_rad_s, atol=1e-12)
    assert last.flags == int(st.flags) and last.phase == st.phase
    assert last.acc_innovation == pytest.approx(st.acc_innovation, abs=1e-12)
    # the σ its covariance claims (services/estimate/claimed.py), as the state gives it
    assert last.tilt_std_rad == pytest.approx(st.tilt_std_rad, rel=1e-12)
    assert last.heading_std_rad == pytest.approx(st.heading_std_rad, rel=1e-12)
    assert health[-1].counters["filter_states"] == len(states)


def test_decoded_batches_compile_nothing_beyond_the_warm_up():
    """A decoded batch's columns are read-only views of the payload; fed to the filter as
    they are, numba compiled a new (read-only) signature on the first sample of a live run —
    minutes under load, every estimator silent meanwhile. The core feeds it copies."""
    from triax.schemas import codec
    from triax.services.estimate.service import warm_up

    warm_up("madgwick", 100.0, None, True)
    core = EstimatorCore("madgwick", RIG, 100.0)
    kernels = (core.filter.variant.update_kernel, core.filter.variant.run_kernel)
    before = [len(k.signatures) for k in kernels]
    stream = samples_from_sim(n_s=1.0)
    for size in (1, 5, 40):
        payload = codec.encode(codec.from_messages(stream[:size]))
        core.process_batch(codec.decode(payload, ImuSample))
    assert [len(k.signatures) for k in kernels] == before
