"""Ingest and the board's own estimate (frame 0x03, docs/wire-protocol.md): decoded into
BoardAttitudeRecords paired with their IMU samples, published as variant ``board``, and no
input — damaged, reordered, hostile — makes the decoder raise or accept what it should not."""

from __future__ import annotations

import math

import numpy as np
from triax.schemas import AttitudeBatch
from triax.services.ingest import protocol as P
from triax.services.ingest.records import BOARD_VARIANT, BoardAttitudeRecord
from triax.services.ingest.service import IngestCore

WORDS = [0x8000] * 12


def _sample(k: int, quat=(1.0, 0.0, 0.0, 0.0), board_seq: int | None = None) -> bytes:
    t_us = k * 10_000
    return (P.encode_imu_frame(k, t_us, WORDS) + P.encode_encoder_frame(k, t_us, [32000] * 3)
            + P.encode_board_attitude_frame(k if board_seq is None else board_seq, t_us, k,
                                            quat, flags=8, filter_id=2))


def test_board_records_pair_with_their_imu_samples_and_publish_as_board():
    dec = P.RigStreamDecoder()
    recs = dec.feed(b"".join(_sample(k, (math.cos(k / 100), 0.0, 0.0, math.sin(k / 100)))
                             for k in range(300)))
    imu = [r for r in recs if isinstance(r, P.ImuRecord)]
    board = [r for r in recs if isinstance(r, BoardAttitudeRecord)]
    assert [(b.seq, b.t_device_ns) for b in board] == [(i.seq, i.t_device_ns) for i in imu]
    assert all(b.flags == 8 for b in board)
    core = IngestCore("rig9")
    out = core.batches(recs, list(range(len(recs))))
    batches = [b for kind, b in out if kind == "board"]
    assert batches and all(isinstance(b, AttitudeBatch) for b in batches)
    assert {b.variant for b in batches} == {BOARD_VARIANT}
    est = [m for b in batches for m in b.samples()]
    assert [m.input_seq for m in est] == [i.seq for i in imu]
    assert [m.seq for m in est] == list(range(300)) and not any(m.gap for m in est)
    np.testing.assert_allclose(est[150].quat_wxyz, board[150].quat_wxyz)
    # one message per sample keeps the record order too
    kinds = [k for k, _ in core.convert(recs[:6], 0) if k != "magcal"]
    assert kinds == ["imu", "encoder", "reference", "board"] * 2


def test_board_frames_across_a_lost_sample_and_a_board_reset():
    dec = P.RigStreamDecoder()
    stream = b"".join(_sample(k) for k in range(50))
    stream += b"".join(_sample(k) for k in range(52, 60))  # two samples lost
    stream += b"".join(_sample(k) for k in range(40000, 40100))  # up for a while …
    stream += b"".join(_sample(k) for k in range(0, 20))  # … then reset: every SEQ from 0
    recs = dec.feed(stream)
    imu = [r for r in recs if isinstance(r, P.ImuRecord)]
    board = [r for r in recs if isinstance(r, BoardAttitudeRecord)]
    assert [b.seq for b in board] == [i.seq for i in imu]
    c = dec.counters_dict()
    assert c["seq_resets"] == 2  # the jump to 40000 disagrees with the clock: a reset too
    assert c["lost_frames"] == 4  # imu and encoder, 2 each
    assert c["board_lost"] == 2 and c["board_unpaired"] == 0


def test_hostile_streams_never_raise_and_accept_only_intact_estimates():
    rng = np.random.default_rng(190)
    for _ in range(300):
        frames = [_sample(k, rng.normal(size=4) * rng.choice([1e-3, 1.0, 1e30])) for k in
                  range(int(rng.integers(1, 30)))]
        data = bytearray(b"".join(frames))
        for _ in range(int(rng.integers(0, 5))):  # damage: flips, cuts, garbage
            i = int(rng.integers(0, len(data)))
            choice = rng.integers(0, 3)
            if choice == 0:
                data[i] ^= 1 << int(rng.integers(0, 8))
            elif choice == 1:
                del data[i:i + int(rng.integers(1, 40))]
            else:
                data[i:i] = rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8).tobytes()
        dec = P.RigStreamDecoder()
        recs = []
        pos = 0
        while pos < len(data):
            n = int(rng.integers(1, 200))
            recs += dec.feed(bytes(data[pos:pos + n]))
            pos += n
        recs += dec.flush()
        for r in recs:
            if isinstance(r, BoardAttitudeRecord):
                q = np.array(r.quat_wxyz)
                assert np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1) < 1e-9
        c = dec.counters_dict()
        assert c["board_samples"] == sum(isinstance(r, BoardAttitudeRecord) for r in recs)
