"""Hostile publishers that copy a run's id (issue 20): each attack is a separate local process
with plain ``zenoh`` (tests/attacker.py) on a run's bus, its payload made with our public
encoder. Before, one message from a new session id took a key over for the rest of the run:
a NaN IMU sample left every estimator idle, a fake reference replaced the real one, a made-up
variant was scored and recorded as genuine. Now a key keeps its live producer: the attacker is
refused and counted (``intruders``), nothing of it is estimated, scored or recorded.

The run is ``triax up --open-bus`` (its router takes any local process, as a bus without
credentials does, or as it would an attacker holding a service's password): the consumers'
rule is what is tested here; the router's refusals are tested in test_credentials.py."""

from __future__ import annotations

import math
import time

import pytest
from support import RunWatch, UpRun, attack, wait_for, wait_reports
from test_isolation import recorded
from triax.schemas import (
    AttitudeError,
    AttitudeEstimate,
    EvaluationStats,
    ImuSample,
    ReferenceAttitude,
    keys,
)

RIG = "hs1"
VARIANT = "madgwick"
FAKE_SESSION = "0badc0de0badc0de0badc0de0badc0de"
CONSUMERS = ("estimate-madgwick", "evaluator", "recorder", "dashboard")
pytestmark = [pytest.mark.slow, pytest.mark.bus]


class Run(RunWatch):
    def __init__(self, up: UpRun, run_id: str) -> None:
        super().__init__(up, run_id)
        self.fake_evals: list[EvaluationStats] = []
        self._sub = self.bus.subscribe(EvaluationStats, keys.evaluation(RIG, "fake"),
                                       self.fake_evals.append, all_sources=True)

    def counters(self, name: str) -> dict[str, int]:
        return {s: self.counter(s, name) for s in CONSUMERS}

    def close(self) -> None:
        self._sub.close()
        super().close()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("hostile") / "rec"
    up = UpRun(out, RIG, "--open-bus", "--variants", VARIANT)
    ctx = None
    try:
        ctx = Run(up, up.wait_running())
        assert wait_for(lambda: ctx.counter("recorder", "written") > 300, 60)
        yield ctx
    finally:
        if ctx is not None:
            ctx.close()
        assert up.stop() == 0, up.text[-3000:]


def _base(run: Run, seq: int = 10**6) -> dict:
    t = time.time_ns()
    return {"rig": RIG, "seq": seq, "t_device_ns": t, "t_host_ns": t, "run_id": run.run_id,
            "session_id": FAKE_SESSION}


def _hit(run: Run, tmp_path, key: str, message, services: tuple[str, ...], n: int = 40):
    """Attack with ``n`` copies of ``message`` on ``key``; every consumer in ``services``
    counts each as an intruder, and the pipeline keeps working (the estimator estimates, the
    evaluator scores)."""
    before = {s: run.counter(s, "intruders") for s in services}
    work = {"estimate-madgwick": run.counter("estimate-madgwick", "published"),
            "evaluator": run.counter("evaluator", "matched")}
    done = attack(run.endpoint, [(key, message, n)], tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    assert wait_for(lambda: all(run.counter(s, "intruders") >= before[s] + n
                                for s in services), 20), (before, run.counters("intruders"))
    assert wait_for(lambda: run.counter("estimate-madgwick", "published")
                    > work["estimate-madgwick"] + 200
                    and run.counter("evaluator", "matched") > work["evaluator"] + 200, 30), \
        (work, run.counters("published"), run.counters("matched"))


def test_a_nan_imu_sample_from_a_new_session_leaves_the_estimator_estimating(run, tmp_path):
    nan = ImuSample(**_base(run), gyr_rad_s=(math.nan,) * 3, acc_m_s2=(math.nan,) * 3,
                    mag_gauss=(math.nan,) * 3)
    _hit(run, tmp_path, keys.imu(RIG), nan, ("estimate-madgwick", "recorder"))


def test_a_fake_reference_is_refused(run, tmp_path):
    fake = ReferenceAttitude(**_base(run), quat_wxyz=(0.0, 1.0, 0.0, 0.0),
                             euler_rad=(math.pi, 0.0, 0.0))
    _hit(run, tmp_path, keys.reference(RIG), fake, ("evaluator", "recorder"))


def test_a_takeover_of_an_estimators_key_is_refused(run, tmp_path):
    fake = AttitudeEstimate(**_base(run), variant=VARIANT, quat_wxyz=(0.0, 1.0, 0.0, 0.0),
                            euler_rad=(math.pi, 0.0, 0.0), input_seq=10**6,
                            input_t_device_ns=1, input_t_host_ns=1)
    _hit(run, tmp_path, keys.attitude(RIG, VARIANT), fake, ("evaluator", "recorder"))


def test_a_fake_error_stream_is_refused_by_the_viewers(run, tmp_path):
    """The dashboard shows the evaluator's error stream only (not the estimates): a second
    publisher on a variant's error key is an intruder there, not a curve on the page."""
    q = (0.0, 1.0, 0.0, 0.0)
    fake = AttitudeError(**_base(run), variant=VARIANT, input_seq=10**6, quat_wxyz=q,
                         ref_quat_wxyz=q, euler_deg=(180.0, 0.0, 0.0),
                         ref_euler_deg=(180.0, 0.0, 0.0), error_deg=(0.0, 0.0, 0.0),
                         total_deg=0.0, heading_deg=0.0, inclination_deg=0.0)
    _hit(run, tmp_path, keys.error(RIG, VARIANT), fake, ("dashboard", "recorder"))


def test_a_made_up_variant_is_never_scored(run, tmp_path):
    fake = AttitudeEstimate(**_base(run, seq=1), variant="fake", quat_wxyz=(1.0, 0, 0, 0),
                            euler_rad=(0.0, 0.0, 0.0), input_seq=1, input_t_device_ns=1,
                            input_t_host_ns=1)
    _hit(run, tmp_path, keys.attitude(RIG, "fake"), fake, ("evaluator", "recorder"))
    assert wait_reports(run.seq, ["evaluator"])  # a few scoring rounds
    assert run.fake_evals == []


def test_the_recording_holds_nothing_of_the_attacker(run):
    run.up.stop()
    topics = recorded(run.up.out)
    sessions = {m.session_id for msgs in topics.values() for m in msgs}
    assert FAKE_SESSION not in sessions
    assert not any("fake" in t for t in topics), sorted(topics)
    for kind in ("imu", "reference", f"attitude/{VARIANT}"):
        msgs = topics[f"triax/{RIG}/{kind}"]
        assert len({m.session_id for m in msgs}) == 1, kind  # its one producer
        assert len(msgs) > 500
