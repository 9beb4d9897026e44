"""Recordings in both formats: this version's CDR batches decode with an independent ROS 2
decoder (mcap-ros2-support, not ours); a JSON recording as triax wrote them before the codec
(written here with the mcap library directly) still reads, inspects, reports and replays."""

from __future__ import annotations

import json
import subprocess

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from support import free_port, triax_cmd, wait_for, write_json_recording
from triax.schemas import (
    AttitudeEstimate,
    EncoderSample,
    ImuSample,
    ReferenceAttitude,
    StreamEnd,
    codec,
    keys,
)
from triax.services.evaluate.inspect_mcap import inspect_log
from triax.services.evaluate.recorder import RecorderCore, RotatingLog
from triax.services.evaluate.report import collect, join
from triax.services.ingest.replay import Replayer, replay_plan

from triax.bus import BusSettings, open_bus
from triax.conventions import euler_to_quat
from triax.recording import LogReader

RIG = "fmt"


def samples(i: int) -> dict:
    e = (0.01 * i, -0.005 * i, 0.02 * i)
    q = tuple(float(v) for v in euler_to_quat(np.array(e)))
    common = dict(rig=RIG, seq=i, t_device_ns=i * 10_000_000, t_host_ns=1_000 + i)
    return {
        "imu": ImuSample(**common, gyr_rad_s=(0.1 + i / 3, 0.0, 1e-7), acc_m_s2=(0, 0, -9.81),
                         mag_gauss=(0.2, 0.01, 0.4), temp_c=25.0 if i % 2 else None),
        "encoder": EncoderSample(**common, counts=(i, 2, 3), counts_unwrapped=(i, 2, 3),
                                 angles_rad=(0.1, 0.2, 0.3)),
        "reference": ReferenceAttitude(**common, quat_wxyz=q, euler_rad=e),
        "attitude": AttitudeEstimate(**common, variant="madgwick", quat_wxyz=q, euler_rad=e,
                                     input_seq=i, input_t_device_ns=i * 10_000_000,
                                     input_t_host_ns=1_000 + i, latency_s=0.001),
    }


def key_of(kind: str) -> str:
    return keys.attitude(RIG, "madgwick") if kind == "attitude" else \
        getattr(keys, kind)(RIG)


def test_a_recording_decodes_with_an_independent_ros2_decoder(tmp_path):
    """What the recorder writes of the bus (the CDR bytes as they arrived) is read by
    mcap-ros2-support's decoder from the file's own ros2msg schemas."""
    log = RotatingLog(tmp_path, prefix="cdr")
    core = RecorderCore(log)
    sent = {k: [] for k in ("imu", "encoder", "reference", "attitude")}
    for start in range(0, 60, 20):
        for kind in sent:
            msgs = [samples(i)[kind] for i in range(start, start + 20)]
            sent[kind] += msgs
            payload = codec.encode(codec.from_messages(msgs))
            assert core.handle(key_of(kind), payload, 5_000 + start)
    log.close()
    (path,) = log.files
    seen: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _message, decoded in reader.iter_decoded_messages():
            if "derived_from" in channel.metadata:
                continue
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            assert schema.name.startswith("triax_msgs/msg/")
            seen.setdefault(channel.topic, []).extend(decoded.samples)
            assert decoded.rig == RIG and decoded.count == len(decoded.samples)
    imu = seen[keys.imu(RIG)]
    assert [r.seq for r in imu] == list(range(60))
    assert [list(r.gyr_rad_s) for r in imu] == [list(m.gyr_rad_s) for m in sent["imu"]]
    assert all(np.isnan(r.temp_c) == (m.temp_c is None) for r, m in zip(imu, sent["imu"],
                                                                         strict=True))
    att = seen[keys.attitude(RIG, "madgwick")]
    assert [list(r.quat_wxyz) for r in att] == [list(m.quat_wxyz) for m in sent["attitude"]]
    assert [r.counts[0] for r in seen[keys.encoder(RIG)]] == list(range(60))


def old_recording(path, n: int = 300) -> None:
    """Singles for the first half, JSON batches of 10 for the second, a stream end, as the
    JSON recorder wrote them."""
    items = []
    for i in range(n // 2):
        for kind, msg in samples(i).items():
            items.append((key_of(kind), msg, 10_000 + i))
    for start in range(n // 2, n, 10):
        for kind in ("imu", "encoder", "reference", "attitude"):
            msgs = [samples(i)[kind] for i in range(start, start + 10)]
            items.append((key_of(kind), type(msgs[0]).BATCH.from_samples(msgs), 10_000 + start))
    items.append((keys.imu(RIG), StreamEnd(rig=RIG, t_host_ns=1, samples=n, next_seq=n),
                  20_000))
    write_json_recording(path, items)


def test_an_old_json_recording_reads_inspects_and_reports(tmp_path):
    path = tmp_path / "old.mcap"
    old_recording(path)
    reader = LogReader(path)
    records = list(reader)
    assert not reader.defects and {r.message_encoding for r in records} == {"json"}
    summary, _ = inspect_log(path)
    imu = summary["topics"][keys.imu(RIG)]
    assert (imu["schema"], imu["count"], imu["gaps"]) == ("triax.ImuSample", 300, 0)
    assert summary["topics"][keys.attitude(RIG, "madgwick")]["count"] == 300
    data = collect(path)
    t, q_est, q_ref = join(data.estimates[(RIG, "madgwick")], data.reference[RIG])
    assert len(t) == 300 and np.allclose(q_est, q_ref)
    r = subprocess.run(triax_cmd("inspect", str(path), "--json"), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["topics"][keys.imu(RIG)]["count"] == 300


def test_an_old_json_recording_replays_as_cdr_batches(tmp_path):
    path = tmp_path / "old.mcap"
    old_recording(path, 200)
    plan = list(replay_plan(path))
    assert all(isinstance(item.message, codec.Columns) for item in plan)
    ep = f"tcp/127.0.0.1:{free_port()}"
    got: list = []
    with open_bus(BusSettings(listen=(ep,))) as sub_bus, \
            open_bus(BusSettings(connect=(ep,))) as pub_bus:
        sub = sub_bus.subscribe(ImuSample, keys.imu("fmt2"), got.append, batches=True,
                                all_sources=True)
        replayer = Replayer(pub_bus, rig="fmt2", match_wait_s=5.0)
        assert replayer.run(plan) == 3 * 200  # imu, encoder, reference (not attitude)
        assert wait_for(lambda: sum(len(b) for b in got) >= 200, 20)
        sub.close()
    seqs = np.concatenate([b.seq for b in got]).tolist()
    assert seqs == list(range(200)) and sub.invalid == 0
    # the singles went out gathered into batches, not one message each
    assert len(got) < 60
