"""The source's own attitude (variant ``board``): ingest turns BoardAttitudeRecords into the
estimator's own message form, the evaluator scores it against the reference like any variant,
and without a reference (a user's own IMU) nothing complains."""

from __future__ import annotations

import numpy as np
import pytest
from triax.schemas import AttitudeBatch, AttitudeEstimate, ImuBatch, ReferenceBatch
from triax.services.evaluate.live import EvaluatorConfig, EvaluatorCore
from triax.services.ingest.adis16405 import encode_burst
from triax.services.ingest.protocol import (
    RigStreamDecoder,
    encode_encoder_frame,
    encode_imu_frame,
)
from triax.services.ingest.records import BOARD_VARIANT, BoardAttitudeRecord
from triax.services.ingest.service import IngestCore

from triax.conventions import quat_from_axis_angle, quat_multiply


def rig_records(n: int):
    """n IMU + encoder frames of the rig (the outer axis turning 0.5° a sample) and, for each,
    the board's own estimate: the table's attitude turned 2° about the vertical."""
    words = encode_burst([0, 0, 0.1], [0, 0, -9.81], [0.2, 0, 0.4])
    data = b"".join(encode_imu_frame(s, s * 10_000, words)
                    + encode_encoder_frame(s, s * 10_000, [32000, 32000, 32000 + 14 * s])
                    for s in range(n))
    recs = RigStreamDecoder().feed(data)
    off = quat_from_axis_angle([0, 0, 1], np.deg2rad(2.0))
    out = []
    for r in recs:
        out.append(r)
        if type(r).__name__ == "EncoderRecord":
            from triax.services.ingest.encoders import counts_to_rad, table_quat

            q = table_quat(counts_to_rad(np.array([r.counts_unwrapped])))[0]
            out.append(BoardAttitudeRecord(r.seq, r.t_device_ns,
                                           tuple(quat_multiply(off, q).tolist())))
    return out


def test_board_records_become_the_estimators_message_and_are_scored():
    core = IngestCore("r")
    batches = core.batches(rig_records(200), 1_000)
    kinds = [k for k, _ in batches if k != "magcal"]
    assert kinds == ["imu", "imu", "encoder", "reference", "encoder", "reference", "board",
                     "board"]
    board = [b for k, b in batches if k == "board"]
    assert all(isinstance(b, AttitudeBatch) and b.variant == BOARD_VARIANT for b in board)
    imu = [b for k, b in batches if k == "imu"]
    assert sum((b.input_seq for b in board), []) == sum((b.seq for b in imu), [])
    assert sum((b.input_t_device_ns for b in board), []) == sum((b.t_device_ns for b in imu),
                                                                [])
    # it survives the bus encoding, and one sample of it is an AttitudeEstimate
    assert AttitudeBatch.from_json(board[0].to_json()) == board[0]
    assert isinstance(board[0].samples()[0], AttitudeEstimate)
    ev = EvaluatorCore(EvaluatorConfig(rig="r", max_lag_s=1e6))
    for k, b in batches:
        if k == "reference":
            ev.add_reference_batch(b)
        elif k == "board":
            ev.add_estimate_batch(b)
    s = ev.stats(BOARD_VARIANT)
    assert s is not None and s.n_run == 200
    assert s.run.heading_deg == pytest.approx(2.0, abs=0.01)
    assert s.run.inclination_deg == pytest.approx(0.0, abs=0.01)


def test_one_message_per_sample_keeps_the_board_estimate_in_order():
    out = IngestCore("r").convert(rig_records(2), 5)
    assert [k for k, _ in out if k != "magcal"] == ["imu", "encoder", "reference", "board"] * 2


def test_without_a_reference_the_evaluator_stays_idle():
    """A user's IMU: estimates (ours and the board's) but no reference — nothing scored,
    nothing counted as an error, the tables bounded."""
    core = IngestCore("r")
    recs = [r for r in rig_records(300) if type(r).__name__ != "EncoderRecord"]
    ev = EvaluatorCore(EvaluatorConfig(rig="r", max_lag_s=1.0, hold_s=1.0))
    for k, b in core.batches(recs, 1_000):
        assert k in ("imu", "magcal", "board")
        if k == "board":
            ev.add_estimate_batch(b)
            ev.expire()
    assert ev.stats(BOARD_VARIANT) is None and ev.all_stats() == []
    assert ev.counters.get("process_errors", 0) == 0
    assert ev.pending_counts()["pending_estimates"] < 300


def test_a_sample_without_magnetometer_goes_out_flagged():
    from triax.schemas.imu import MISSING_MAG
    from triax.services.ingest.formats.base import sensor_record
    from triax.services.ingest.magcal import AutoCalibrator

    recs = [sensor_record(i, i * 10_000_000, [0, 0, 0.1], [0, 0, -9.8]) for i in range(3)]
    for cal in (None, AutoCalibrator()):
        ((kind, batch),) = IngestCore("r", cal).batches(recs, 7)[:1]
        assert isinstance(batch, ImuBatch) and batch.missing == [MISSING_MAG] * 3
        assert batch.mag_calibrated == [False] * 3
        msg = ImuBatch.from_json(batch.to_json()).samples()[0]
        assert np.isnan(msg.mag_gauss).all() and msg.missing == MISSING_MAG
    assert not isinstance(batch, ReferenceBatch)
