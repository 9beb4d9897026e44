"""Hostile payloads on the bus: every field is bounded at the edge (counted as invalid), and no
message can crash a service — real `triax evaluator` and `triax estimate` processes."""

from __future__ import annotations

import json
import subprocess
import time

import pytest
from pydantic import ValidationError
from support import free_port, triax_cmd, wait_for, wait_reports
from triax.schemas import (
    ALL_SCHEMAS,
    AttitudeError,
    AttitudeEstimate,
    EncoderSample,
    EvaluationStats,
    FilterStateSample,
    ImuSample,
    MagCalibrationState,
    ReferenceAttitude,
    ServiceHealth,
    codec,
    keys,
)

from triax.bus import BusSettings, open_bus

RIG = "hb1"
BASE = {"rig": RIG, "seq": 1, "t_device_ns": 10, "t_host_ns": 11}
VALID = {
    ImuSample: {"gyr_rad_s": [0, 0, 0], "acc_m_s2": [0, 0, -9.81], "mag_gauss": [0.2, 0, 0.4]},
    EncoderSample: {"counts": [1, 2, 3], "counts_unwrapped": [1, 2, 3],
                    "angles_rad": [0, 0, 0]},
    ReferenceAttitude: {"quat_wxyz": [1, 0, 0, 0], "euler_rad": [0, 0, 0]},
    AttitudeEstimate: {"variant": "madgwick", "quat_wxyz": [1, 0, 0, 0],
                       "euler_rad": [0, 0, 0], "input_seq": 1, "input_t_device_ns": 10,
                       "input_t_host_ns": 11},
    EvaluationStats: {"variant": "madgwick", "n_run": 1,
                      "run": {k: 1.0 for k in ("roll_deg", "pitch_deg", "yaw_deg", "total_deg",
                                               "heading_deg", "inclination_deg")}},
    ServiceHealth: {"service": "ingest", "state": "running", "counters": {"frames": 1},
                    "rates_hz": {"imu": 100.0}},
    FilterStateSample: {"variant": "madgwick", "input_seq": 1, "phase": "running",
                        "gyro_bias_rad_s": [0, 0, 0], "acc_innovation": 0.0,
                        "mag_innovation": 0.0, "mag_disturbed": False, "acc_disturbed": False,
                        "flags": 0, "time_jumps": 0},
    MagCalibrationState: {"mode": "auto", "state": "applied", "coverage": 0.3,
                          "offset_gauss": [0.02, 0.02, 0.01],
                          "matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]},
    AttitudeError: {"variant": "madgwick", "input_seq": 1, "quat_wxyz": [1, 0, 0, 0],
                    "ref_quat_wxyz": [1, 0, 0, 0], "euler_deg": [0, 0, 0],
                    "ref_euler_deg": [0, 0, 0], "error_deg": [0, 0, 0], "total_deg": 0.0,
                    "heading_deg": 0.0, "inclination_deg": 0.0},
}
HUGE = 10**30

# (schema, field, hostile value): every bounded field, beyond its bound
OUT_OF_BOUNDS = [(s, f, v) for s in VALID for f, v in (
    ("seq", 2**64), ("seq", -1), ("t_device_ns", HUGE), ("t_host_ns", -5),
    ("rig", "r" * 65), ("rig", "a/b"), ("run_id", "x" * 65), ("session_id", "white space"))] + [
    (AttitudeEstimate, "input_seq", 2**64), (AttitudeEstimate, "input_t_device_ns", HUGE),
    (AttitudeEstimate, "input_t_host_ns", HUGE), (AttitudeEstimate, "variant", "v" * 100),
    (AttitudeEstimate, "variant", "<img src=x>"), (AttitudeEstimate, "params_hash", "h" * 65),
    (AttitudeEstimate, "flags", 2**40), (AttitudeEstimate, "latency_s", 1e300),
    (EncoderSample, "counts", [1, 2, 70000]), (EncoderSample, "counts_unwrapped", [HUGE, 0, 0]),
    (ReferenceAttitude, "source", "s" * 65),
    (EvaluationStats, "n_run", -1), (EvaluationStats, "n_missing", 2**64),
    (EvaluationStats, "window_s", 1e300), (EvaluationStats, "variant", ""),
    (ServiceHealth, "service", "s" * 65), (ServiceHealth, "state", "x" * 200),
    (ServiceHealth, "last_error", "e" * 1001), (ServiceHealth, "uptime_s", -1.0),
    (ServiceHealth, "counters", {f"c{i}": 1 for i in range(257)}),
    (ServiceHealth, "counters", {"frames": 2**64}), (ServiceHealth, "counters", {"k" * 65: 1}),
    (ServiceHealth, "rates_hz", {"imu": 1e300}),
    (FilterStateSample, "variant", "<b>"), (FilterStateSample, "input_seq", 2**64),
    (FilterStateSample, "gyro_bias_rad_s", [1e300, 0, 0]),
    (FilterStateSample, "acc_innovation", float("nan")), (FilterStateSample, "flags", 2**40),
    (FilterStateSample, "time_jumps", 2**64), (FilterStateSample, "phase", "x"),
    (FilterStateSample, "tilt_std_rad", float("nan")), (FilterStateSample, "tilt_std_rad", -1.0),
    (FilterStateSample, "heading_std_rad", 1e300),
    (MagCalibrationState, "coverage", 1.5), (MagCalibrationState, "state", "s" * 65),
    (MagCalibrationState, "last_refusal", "r" * 1001),
    (MagCalibrationState, "offset_gauss", [1e300, 0, 0]),
    (MagCalibrationState, "matrix", [[1, 0, 0], [0, 1, 0]]),
    (MagCalibrationState, "applied_from_seq", 2**64),
    (AttitudeError, "total_deg", 180.5), (AttitudeError, "input_seq", 2**64),
]


def payload(schema, **override) -> bytes:
    return json.dumps({**BASE, **VALID[schema], **override}).encode()


def cdr(schema, **override) -> bytes:
    """The wire form of one sample (a batch of one in the codec), ``override`` written as it
    is — the codec's encoder checks nothing, so a value out of its bounds goes on the wire."""
    fields = {**BASE, **VALID[schema]}
    good = codec.from_messages([schema.model_validate(fields)])
    cols = {k: v for k, v in override.items() if k in codec.layout(schema).by_name}
    shared = {k: v for k, v in override.items() if k not in cols}
    bad = good.replace(**{k: [v] for k, v in cols.items()}, **shared)
    return codec.encode(bad)


def test_the_valid_examples_are_valid_and_cover_every_schema():
    assert set(VALID) == set(ALL_SCHEMAS.values())
    for schema in VALID:
        schema.from_json(payload(schema))


@pytest.mark.parametrize(("schema", "name", "value"), OUT_OF_BOUNDS,
                         ids=[f"{s.__name__}.{f}={str(v)[:12]}" for s, f, v in OUT_OF_BOUNDS])
def test_every_field_is_bounded(schema, name, value):
    with pytest.raises(ValidationError):
        schema.from_json(payload(schema, **{name: value}))


def test_a_payload_over_the_limit_is_refused_before_it_is_parsed():
    from triax.schemas.base import MAX_PAYLOAD_BYTES, PayloadTooLarge

    big = payload(ImuSample, rig="r" * MAX_PAYLOAD_BYTES)
    with pytest.raises(PayloadTooLarge):
        ImuSample.from_json(big)


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return next(int(ln.split()[1]) for ln in f if ln.startswith("VmRSS")) / 1024


@pytest.mark.slow
def test_hostile_messages_are_counted_and_crash_no_service():
    """Item 2 of issue 10: t_device_ns = 10**30 killed the evaluator (OverflowError), seq = 2**64
    made the estimator count 18446744073709551611 lost samples, a 10 MB rig was accepted."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    bus = open_bus(BusSettings(listen=(ep,)))
    health: dict[str, ServiceHealth] = {}
    sub = bus.subscribe(ServiceHealth, keys.health(RIG, "*"),
                        lambda m: health.__setitem__(m.service, m))
    common = ["--rig", RIG, "--connect", ep, "--log-level", "error"]
    procs = {"estimate-madgwick": subprocess.Popen(
                 triax_cmd("estimate", "--variant", "madgwick", *common)),
             "evaluator": subprocess.Popen(triax_cmd("evaluator", "--publish-hz", "10",
                                                     *common)),
             "foxglove": subprocess.Popen(triax_cmd("foxglove", "--port", str(free_port()),
                                                    *common))}
    try:
        assert wait_for(lambda: set(procs) <= set(health), 120), "services did not start"
        time.sleep(0.5)
        rss0 = _rss_mb(procs["estimate-madgwick"].pid)
        for i in range(5):  # a legitimate stream first
            bus.put_raw(keys.imu(RIG), cdr(ImuSample, seq=i, t_device_ns=i * 10**7))
        bus.put_raw(keys.imu(RIG), cdr(ImuSample, seq=2**48 + 1))  # out of its bound
        for _ in range(3):
            bus.put_raw(keys.imu(RIG), b"\0" * 10_000_000)
        bus.put_raw(keys.imu(RIG), payload(ImuSample, seq=6))  # JSON on a data key
        bus.put_raw(keys.reference(RIG), cdr(ReferenceAttitude, t_device_ns=2**63))
        bus.put_raw(keys.attitude(RIG, "madgwick"),
                    cdr(AttitudeEstimate, t_device_ns=2**63, input_t_device_ns=2**63))
        bus.put_raw(keys.attitude(RIG, "madgwick"), b"\xff not cdr")
        for i in range(5):  # the evaluator still pairs and scores what is valid
            t = (i + 1) * 10**7
            bus.put_raw(keys.reference(RIG), cdr(ReferenceAttitude, seq=i, t_device_ns=t))
            bus.put_raw(keys.attitude(RIG, "madgwick"), cdr(
                AttitudeEstimate, seq=i, t_device_ns=t, input_seq=i, input_t_device_ns=t))
        # what the Foxglove bridge takes: the error stream, statistics, health
        err = keys.error(RIG, "madgwick")
        bus.put_raw(err, b"\xff not cdr")
        bus.put_raw(err, b"\0" * 10_000_000)
        bus.put_raw(err, cdr(AttitudeError, total_deg=500.0))
        bus.put_raw(err, cdr(AttitudeError, variant="vqf"))  # another variant than its key
        bus.put_raw(keys.evaluation(RIG, "madgwick"), payload(EvaluationStats, n_run=-1))
        bus.put_raw(keys.evaluation(RIG, "madgwick"), b"{not json")
        bus.put_raw(keys.health(RIG, "x"), payload(ServiceHealth, service="x",
                                                   state="s" * 100))

        def settled():
            e, v = health["estimate-madgwick"].counters, health["evaluator"].counters
            f = health["foxglove"].counters
            return e.get("invalid", 0) >= 5 and v.get("invalid", 0) >= 3 \
                and v.get("matched", 0) >= 5 and f.get("invalid", 0) >= 7 \
                and f.get("forwarded", 0) >= 5
        wait_for(settled, 15)
        # two more health rounds of each after the hostile ones (their loops ran on)
        assert wait_reports(lambda s: health[s].seq if s in health else None, procs)
        for name, p in procs.items():
            assert p.poll() is None, f"{name} died ({p.returncode})"
        rss1 = _rss_mb(procs["estimate-madgwick"].pid)
        assert settled(), (health["estimate-madgwick"].counters, health["evaluator"].counters,
                           health["foxglove"].counters)
    finally:
        for p in procs.values():
            p.terminate()
        codes = {n: p.wait(timeout=20) for n, p in procs.items()}
        sub.close()
        bus.close()
    assert codes == {n: 0 for n in procs}
    est = health["estimate-madgwick"].counters
    assert est["lost_samples"] == 0 and est["gaps"] == 0 and est["published"] == 5
    ev = health["evaluator"].counters
    assert ev["process_errors"] == 0 and ev["matched"] == 5
    fox = health["foxglove"].counters  # every valid message forwarded, the rest counted
    assert fox["invalid"] == 7 and fox["handler_errors"] == 0
    assert ev["published_error"] == 3  # the scored pairs, thinned to 50 Hz: seqs 0, 2, 4
    print(f"\nestimator RSS {rss0:.0f} → {rss1:.0f} MB across three 10 MB payloads")
