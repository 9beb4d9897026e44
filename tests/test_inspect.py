"""`triax inspect`: the JSON contract, counts, rates and seq gaps, and a truncated file."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from triax.schemas import AttitudeEstimate, ImuSample, keys
from triax.services.evaluate.inspect_mcap import inspect_log

from triax.recording import LogWriter

RIG = "ins"
T0 = 1_000_000_000_000


def imu(seq: int) -> ImuSample:
    return ImuSample(rig=RIG, seq=seq, t_device_ns=seq * 10_000_000, t_host_ns=T0 + seq,
                     gyr_rad_s=(0.0, 0.0, 0.0), acc_m_s2=(0.0, 0.0, -9.81),
                     mag_gauss=(0.2, 0.0, 0.4))


def est(seq: int, input_seq: int) -> AttitudeEstimate:
    return AttitudeEstimate(rig=RIG, seq=seq, t_device_ns=0, t_host_ns=T0, variant="madgwick",
                            quat_wxyz=(1.0, 0.0, 0.0, 0.0), euler_rad=(0.0, 0.0, 0.0),
                            input_seq=input_seq, input_t_device_ns=0, input_t_host_ns=0)


@pytest.fixture
def gappy(tmp_path):
    """1000 imu at 100 Hz (log time) with seqs 100–102 and 500–509 missing (13 gaps);
    estimates of the first 200 of them, none for imu seqs 60–69 (the estimator was down) and
    its own seq starting again at 0 after that, as a restarted estimator's does."""
    path = tmp_path / "g.mcap"
    seqs = [s for s in range(1013) if not (100 <= s <= 102 or 500 <= s <= 509)]
    with LogWriter(path, chunk_size=8192) as w:
        for k, s in enumerate(seqs):
            w.write(keys.imu(RIG), imu(s), T0 + k * 10_000_000)
            if k < 200 and not 60 <= s <= 69:
                own = k if s < 60 else k - 70
                w.write(keys.attitude(RIG, "madgwick"), est(own, s), T0 + k * 10_000_000)
    return path, len(seqs)


def test_a_restarted_evaluator_is_a_gap(tmp_path):
    """Issue 20: a restarted evaluator's seq starts again at 0 — inspect showed 0 gaps."""
    from triax.schemas import EvaluationStats

    def stats(seq: int, session: str) -> EvaluationStats:
        return EvaluationStats(rig=RIG, seq=seq, t_device_ns=0, t_host_ns=T0, variant="m",
                               session_id=session, n_run=seq + 1,
                               run={k: 1.0 for k in ("roll_deg", "pitch_deg", "yaw_deg",
                                                      "total_deg", "heading_deg",
                                                      "inclination_deg")})

    path = tmp_path / "e.mcap"
    with LogWriter(path) as w:
        for k, (seq, session) in enumerate([(i, "aa01") for i in range(10)]
                                           + [(i, "bb02") for i in range(5)]):
            w.write(keys.evaluation(RIG, "m"), stats(seq, session), T0 + k * 10_000_000)
            w.write(keys.attitude(RIG, "m"), est(k % 10, k).model_copy(
                update={"session_id": "aa01" if k < 10 else "bb02"}), T0 + k * 10_000_000)
    topics = inspect_log(path)[0]["topics"]
    assert topics[keys.evaluation(RIG, "m")]["gaps"] == 1
    assert topics[keys.evaluation(RIG, "m")]["restarts"] == 1
    # an estimator's restart shows in input_seq, not as one more gap
    assert topics[keys.attitude(RIG, "m")] | {"rate_hz": 0} == {
        "schema": "triax.AttitudeEstimate", "count": 15, "rate_hz": 0, "gaps": 0, "restarts": 1}


def _cli(*args):
    return subprocess.run([sys.executable, "-c",
                           "import sys; from triax.cli import main; sys.exit(main())", *args],
                          capture_output=True, text=True, timeout=60)


def test_json_contract_counts_and_gaps(gappy):
    path, n = gappy
    r = _cli("inspect", str(path), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"file", "topics", "start_ns", "end_ns", "finalized", "truncated",
                        "defects", "messages_lost"}
    assert out["file"] == str(path) and out["finalized"] and not out["truncated"]
    assert out["defects"] == [] and out["messages_lost"] == 0
    imu_t = out["topics"][keys.imu(RIG)]
    assert set(imu_t) == {"schema", "count", "rate_hz", "gaps", "restarts"}
    assert n == 1000
    assert imu_t == {"schema": "triax.ImuSample", "count": 1000,
                     "rate_hz": pytest.approx(100.0), "gaps": 13, "restarts": 0}
    att = out["topics"][keys.attitude(RIG, "madgwick")]
    assert att["schema"] == "triax.AttitudeEstimate"
    # input_seq: 10 samples while the estimator was down + 3 the ingest never delivered
    assert att["count"] == 190 and att["gaps"] == 13
    # derived channels come from the evaluator's error stream, which this file has not
    assert not any(t.startswith("/tf/ins/") for t in out["topics"])
    assert out["start_ns"] == T0 and out["end_ns"] == T0 + 999 * 10_000_000
    assert "truncated" not in r.stderr

    text = _cli("inspect", str(path))
    assert text.returncode == 0 and "triax.ImuSample" in text.stdout
    assert "TRUNCATED" not in text.stdout


def test_truncated_file_is_read_and_said(gappy, tmp_path):
    path, _ = gappy
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    summary, reader = inspect_log(cut)
    assert reader.truncated
    count = summary["topics"][keys.imu(RIG)]["count"]
    assert 100 < count < 1000
    r = _cli("inspect", str(cut), "--json")
    assert r.returncode == 0
    assert json.loads(r.stdout)["topics"][keys.imu(RIG)]["count"] == count
    assert "truncated" in r.stderr
    assert "TRUNCATED" in _cli("inspect", str(cut)).stdout


def test_missing_file():
    r = _cli("inspect", "/nonexistent/x.mcap")
    assert r.returncode == 2 and "no such file" in r.stderr


def test_batches_count_their_samples_and_gaps(gappy, tmp_path):
    """What the live bus records: batches (of 1–7 samples here) and stream ends — the same
    counts and gaps as the single messages, the message schema named."""
    from triax.schemas import StreamEnd, codec

    from triax.recording import LogReader

    path, _ = gappy
    by_key: dict[str, list] = {}
    for rec in LogReader(path):
        if rec.is_bus:
            by_key.setdefault(rec.topic, []).append((rec.log_time_ns, rec.messages()[0]))
    batched = tmp_path / "b.mcap"
    with LogWriter(batched) as w:
        for key, items in by_key.items():
            i, size = 0, 1
            while i < len(items):
                part = items[i:i + size]
                msgs = [m for _, m in part]
                w.write(key, codec.from_messages(msgs), part[-1][0])
                i, size = i + size, size % 7 + 1
            w.write(key, StreamEnd(rig=RIG, t_host_ns=T0, samples=len(items),
                                   next_seq=msgs[-1].seq + 1), part[-1][0])
    want = inspect_log(path)[0]["topics"]
    got = inspect_log(batched)[0]["topics"]
    for key in (keys.imu(RIG), keys.attitude(RIG, "madgwick")):
        assert {k: got[key][k] for k in ("schema", "count", "gaps")} == \
            {k: want[key][k] for k in ("schema", "count", "gaps")}, key
    assert got[keys.imu(RIG)]["gaps"] == 13 and got[keys.imu(RIG)]["schema"] == "triax.ImuSample"


def test_the_derived_static_transform_counts_no_gaps(tmp_path):
    """``/tf/static`` (written beside the error stream, once a second) is numbered 0, 1, 2 …:
    its sequence was the last log time + 1, and inspect reported ~6·10¹⁰ gaps on it."""
    from triax.schemas import AttitudeError, codec

    from triax.derived import TF_STATIC_TOPIC

    path = tmp_path / "tf.mcap"
    with LogWriter(path) as w:
        for k in range(4):  # an error batch every 1.5 s of log time
            t = 1_700_000_000_000_000_000 + k * 1_500_000_000
            e = AttitudeError(rig="r", seq=k, t_device_ns=k, t_host_ns=t, variant="madgwick",
                              input_seq=k, quat_wxyz=(1.0, 0, 0, 0),
                              ref_quat_wxyz=(1.0, 0, 0, 0), euler_deg=(0, 0, 0),
                              ref_euler_deg=(0, 0, 0), error_deg=(0, 0, 0), total_deg=0.0,
                              heading_deg=0.0, inclination_deg=0.0)
            w.write(keys.error("r", "madgwick"), codec.from_messages([e]), t)
    summary, _ = inspect_log(path)
    tf = summary["topics"][TF_STATIC_TOPIC]
    assert tf["count"] == 4 and tf["gaps"] == 0


def test_a_thinned_error_stream_shows_its_own_losses_not_the_thinning(tmp_path):
    """The evaluator publishes every other scored pair (the display's rate): its stream and
    the channels derived from it counted each skipped input_seq as a gap — 1953 "gaps" on a
    healthy 40 s run. They count on the error stream's own seq now: 0 when nothing is lost,
    and a lost message shows."""
    from triax.schemas import AttitudeError, codec

    def error(variant, seq, input_seq, t):
        return AttitudeError(rig="r", seq=seq, t_device_ns=input_seq, t_host_ns=t,
                             variant=variant, input_seq=input_seq, quat_wxyz=(1.0, 0, 0, 0),
                             ref_quat_wxyz=(1.0, 0, 0, 0), euler_deg=(0, 0, 0),
                             ref_euler_deg=(0, 0, 0), error_deg=(0, 0, 0), total_deg=0.0,
                             heading_deg=0.0, inclination_deg=0.0)

    path = tmp_path / "thinned.mcap"
    t0 = 1_700_000_000_000_000_000
    with LogWriter(path) as w:
        for k in range(50):  # input_seq 0, 2, 4 …; the error stream's seq 0, 1, 2 …
            t = t0 + k * 20_000_000
            for v in ("madgwick", "eskf"):
                if v == "eskf" and k == 30:
                    continue  # one eskf error message lost
                w.write(keys.error("r", v), codec.from_messages([error(v, k, 2 * k, t)]), t)
    topics = inspect_log(path)[0]["topics"]
    assert topics[keys.error("r", "madgwick")]["gaps"] == 0
    assert topics[keys.error("r", "eskf")]["gaps"] == 1
    for derived in ("/tf/r/madgwick", "/euler_deg/r/madgwick", "/euler_err_deg/r/madgwick",
                    "/tf/r/reference", "/euler_deg/r/reference"):
        assert (topics[derived]["count"], topics[derived]["gaps"]) == (50, 0), derived
    assert (topics["/tf/r/eskf"]["count"], topics["/tf/r/eskf"]["gaps"]) == (49, 1)
