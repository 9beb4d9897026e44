"""`triax foxglove`: the pure core (bus message → channels and payloads, hostile input counted),
the layout in docs/, and a real Foxglove WebSocket client against the running pipeline."""

from __future__ import annotations

import asyncio
import base64
import json
import re
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from support import UpRun, decode_with_schema
from triax.schemas import (
    AngleRms,
    AttitudeEstimate,
    EvaluationStats,
    ImuSample,
    ReferenceAttitude,
    keys,
)
from triax.services.estimate import VARIANTS
from triax.services.evaluate.foxglove_bridge import BridgeCore
from triax.services.evaluate.foxglove_layout import layout, layout_variants

from triax.conventions import euler_to_quat
from triax.sources import SourceGuard

ROOT = Path(__file__).resolve().parents[1]
RIG = "fx"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _att(cls, i: int, **kw):
    e = (0.1, -0.2, 0.01 * i)
    q = tuple(float(v) for v in euler_to_quat(np.array(e)))
    return cls(rig=RIG, seq=i, t_device_ns=i * 10_000_000, t_host_ns=1_000 + i, quat_wxyz=q,
               euler_rad=e, **kw)


def _est(variant: str, i: int, yaw_offset: float = 0.0) -> AttitudeEstimate:
    e = (0.1, -0.2, 0.01 * i + yaw_offset)
    q = tuple(float(v) for v in euler_to_quat(np.array(e)))
    return AttitudeEstimate(rig=RIG, seq=i, t_device_ns=i * 10_000_000, t_host_ns=2_000 + i,
                            variant=variant, quat_wxyz=q, euler_rad=e, input_seq=i,
                            input_t_device_ns=i * 10_000_000, input_t_host_ns=i)


def _stats(variant: str, yaw: float, decl: float = 0.0) -> EvaluationStats:
    rms = AngleRms(roll_deg=0.1, pitch_deg=0.2, yaw_deg=yaw, total_deg=1.0, heading_deg=1.0,
                   inclination_deg=0.2)
    return EvaluationStats(rig=RIG, seq=0, t_device_ns=1, t_host_ns=1, variant=variant,
                           run=rms, window=rms, window_s=10.0, n_run=5, n_window=5,
                           declination_deg=decl)


def _feed(core: BridgeCore, key: str, msg) -> list:
    return core.handle(key, msg.to_json(), time.time_ns())


def _decoded(out) -> dict:
    c = out.channel
    return decode_with_schema(c.schema_name, c.schema_encoding, c.schema_data, out.data)


def test_core_puts_each_message_on_the_recordings_channels():
    core = BridgeCore(RIG)
    out = _feed(core, keys.reference(RIG), _att(ReferenceAttitude, 3))
    assert [o.channel.topic for o in out] == [keys.reference(RIG), "/tf/static",
                                              f"/tf/{RIG}/reference", f"/euler_deg/{RIG}/reference"]
    by = {o.channel.topic: o for o in out}
    bus = by[keys.reference(RIG)]
    assert (bus.channel.message_encoding, bus.channel.schema_encoding,
            bus.channel.schema_name) == ("json", "jsonschema", "triax.ReferenceAttitude")
    assert json.loads(bus.channel.schema_data) == json.loads(
        json.dumps(ReferenceAttitude.json_schema()))
    assert bus.data == _att(ReferenceAttitude, 3).to_json()  # the bus's bytes, unchanged
    tf = _decoded(by[f"/tf/{RIG}/reference"])
    assert tf["parent_frame_id"] == "ned" and tf["child_frame_id"] == "imu_reference"
    assert by[f"/tf/{RIG}/reference"].channel.schema_encoding == "protobuf"
    assert _decoded(by[f"/euler_deg/{RIG}/reference"])["yaw_deg"] == pytest.approx(
        np.degrees(0.03))
    # an estimate of that sample: its transform, angles and its error against the reference
    out = _feed(core, keys.attitude(RIG, "madgwick"), _est("madgwick", 3, np.radians(2.0)))
    by = {o.channel.topic: o for o in out}
    assert set(by) == {keys.attitude(RIG, "madgwick"), f"/tf/{RIG}/madgwick",
                       f"/euler_deg/{RIG}/madgwick", f"/euler_err_deg/{RIG}/madgwick"}
    err = _decoded(by[f"/euler_err_deg/{RIG}/madgwick"])
    assert err["yaw_deg"] == pytest.approx(2.0) and abs(err["roll_deg"]) < 1e-9
    # the evaluator's declination is added to the heading, as it scores
    _feed(core, keys.evaluation(RIG, "madgwick"), _stats("madgwick", 1.0, decl=-2.0))
    _feed(core, keys.reference(RIG), _att(ReferenceAttitude, 4))
    out = _feed(core, keys.attitude(RIG, "madgwick"), _est("madgwick", 4, np.radians(2.0)))
    err = _decoded(next(o for o in out if o.channel.topic.startswith("/euler_err")))
    assert err["yaw_deg"] == pytest.approx(0.0, abs=1e-9)
    # an estimate before its reference (another publisher, another path): the error comes with
    # the reference
    out = _feed(core, keys.attitude(RIG, "madgwick"), _est("madgwick", 99, np.radians(1.0)))
    assert not any(o.channel.topic.startswith("/euler_err") for o in out)
    out = _feed(core, keys.reference(RIG), _att(ReferenceAttitude, 99))
    (err,) = [_decoded(o) for o in out if o.channel.topic.startswith("/euler_err")]
    assert err["yaw_deg"] == pytest.approx(-1.0) and err["seq"] == 99


def _batch(cls, msgs):
    return cls.BATCH.from_samples(msgs)


def _khz(cls, i: int, **kw):
    """A 1 kHz sample (reference or estimate, by ``cls``)."""
    m = _att(cls, i, **kw) if cls is ReferenceAttitude else _est("madgwick", i)
    t = i * 1_000_000
    if cls is ReferenceAttitude:
        return m.model_copy(update={"t_device_ns": t})
    return m.model_copy(update={"t_device_ns": t, "input_t_device_ns": t})


def test_core_takes_batches_and_thins_the_derived_channels_above_100_hz():
    """What the live bus carries: a batch on its key's channel of the batch schema (its bytes),
    a stream end shown nowhere; at 1 kHz the derived channels keep every 10th seq — the same
    seqs for estimate and reference, so every kept estimate has its error."""
    from triax.schemas import StreamEnd

    from triax.bus import encoding_text

    core = BridgeCore(RIG)
    refs = _batch(ReferenceAttitude, [_khz(ReferenceAttitude, i) for i in range(0, 4)])
    payload = refs.to_json()
    out = core.handle(keys.reference(RIG), payload, time.time_ns(),
                      encoding_text(type(refs)))
    bus = out[0]
    assert bus.channel.topic == keys.reference(RIG) and bus.data == payload
    assert bus.channel.schema_name == "triax.ReferenceBatch"
    assert json.loads(bus.channel.schema_data) == json.loads(
        json.dumps(ReferenceAttitude.BATCH.json_schema()))
    assert core.deriver.stride(RIG) == 10  # learnt from the batch's seqs over its device times
    assert [_decoded(o)["seq"] for o in out if o.channel.topic.startswith("/euler_deg")] == [0]
    seen = {"ref": [], "err": [], "est": []}
    for start in range(4, 200, 7):  # batches of 7 that do not line up with the stride
        seqs = range(start, min(start + 7, 200))
        for cls, name in ((ReferenceAttitude, "ref"), (AttitudeEstimate, "est")):
            b = _batch(cls, [_khz(cls, i) for i in seqs])
            key = keys.reference(RIG) if name == "ref" else keys.attitude(RIG, "madgwick")
            for o in core.handle(key, b.to_json(), time.time_ns(), encoding_text(type(b))):
                t = o.channel.topic
                if t.startswith("/euler_err_deg"):
                    seen["err"].append(_decoded(o)["seq"])
                elif t.startswith("/euler_deg"):
                    seen[name].append(_decoded(o)["seq"])
    assert seen["ref"] == list(range(10, 200, 10))
    assert seen["est"] == seen["err"] == list(range(10, 200, 10))
    end = StreamEnd(rig=RIG, t_host_ns=1, samples=200, next_seq=200)
    assert core.handle(keys.reference(RIG), end.to_json(), 1, encoding_text(StreamEnd)) == []
    assert core.counters["ends"] == 1 and core.counters["invalid"] == 0
    assert core.counters["samples"] == 4 + 2 * 196  # every sample of every batch forwarded
    # at 100 Hz nothing is thinned
    slow = BridgeCore(RIG)
    b = _batch(ReferenceAttitude, [_att(ReferenceAttitude, i) for i in range(5)])
    out = slow.handle(keys.reference(RIG), b.to_json(), 1, encoding_text(type(b)))
    assert slow.deriver.stride(RIG) == 1
    assert [_decoded(o)["seq"] for o in out if o.channel.topic.startswith("/euler_deg")] == \
        list(range(5))


def test_core_builds_one_rms_table_of_every_variant():
    core = BridgeCore(RIG)
    _feed(core, keys.evaluation(RIG, "madgwick"), _stats("madgwick", 3.0))
    out = _feed(core, keys.evaluation(RIG, "ekf_dcm"), _stats("ekf_dcm", 2.0))
    table = _decoded(next(o for o in out if o.channel.topic == f"/rms/{RIG}"))
    assert [(r["variant"], r["window_yaw_deg"]) for r in table["rows"]] == [
        ("ekf_dcm", 2.0), ("madgwick", 3.0)]


def test_core_counts_hostile_input_and_bounds_its_channels():
    core = BridgeCore(RIG, SourceGuard("run-a"), max_topics=12)
    imu = ImuSample(rig=RIG, seq=0, t_device_ns=0, t_host_ns=0, run_id="run-a",
                    gyr_rad_s=(0, 0, 0), acc_m_s2=(0, 0, -9.8), mag_gauss=(0.2, 0, 0.4))
    assert core.handle(keys.imu(RIG), imu.to_json(), 0)
    assert core.handle(keys.imu(RIG), b"{not json", 0) == []
    assert core.handle(keys.imu(RIG), b" " * 70_000, 0) == []
    assert core.handle(keys.imu("other"), imu.to_json(), 0) == []
    assert core.handle(f"triax/{RIG}/bogus", b"{}", 0) == []
    foreign = imu.model_copy(update={"run_id": "run-b"})
    assert core.handle(keys.imu(RIG), foreign.to_json(), 0) == []
    # an estimate on another variant's key
    wrong = _est("madgwick", 1).model_copy(update={"run_id": "run-a"})
    assert core.handle(keys.attitude(RIG, "vqf"), wrong.to_json(), 0) == []
    assert core.counters["invalid"] == 3 and core.counters["unknown_keys"] == 2
    assert core.guard.foreign == 1
    # channels are bounded: hundreds of invented variants make no more than max_topics
    for i in range(300):
        est = _est(f"v{i}", 1).model_copy(update={"run_id": "run-a"})
        core.handle(keys.attitude(RIG, f"v{i}"), est.to_json(), 0)
    assert len(core.topics) == 12 and core.counters["ignored_topics"] > 0


def test_docs_layout_is_the_generated_one_and_names_only_real_topics():
    text = (ROOT / "docs" / "foxglove-layout.json").read_text()
    variants = layout_variants()
    assert variants[:-1] == list(VARIANTS) and variants[-1] == "board"
    assert text == layout("rig1", variants), "regenerate: triax foxglove --layout " \
        "docs/foxglove-layout.json"
    doc = json.loads(text)
    # every topic the layout shows is one the bridge (and the recorder) produces
    core = BridgeCore("rig1")
    topics = set()
    for v in variants:
        core.rig = "rig1"
        ref = _att(ReferenceAttitude, 1).model_copy(update={"rig": "rig1"})
        est = _est(v, 1).model_copy(update={"rig": "rig1"})
        st = _stats(v, 1.0).model_copy(update={"rig": "rig1"})
        for key, msg in ((keys.reference("rig1"), ref), (keys.attitude("rig1", v), est),
                         (keys.evaluation("rig1", v), st)):
            topics |= {o.channel.topic for o in core.handle(key, msg.to_json(), 1)}
    shown = set(re.findall(r'"(?:value|topicPath)": "(/[^".]+)\.', text))
    assert shown and shown <= topics, shown - topics
    panels = re.findall(r'"panelType": "(\w+)"', text)
    assert panels.count("ThreeDee") == 1 and panels.count("Table") == 1
    assert panels.count("Plot") == 6
    frames = doc["content"]["items"][0]["content"]["items"][0]["content"]["config"]["transforms"]
    assert set(frames) == {"frame:imu_reference", *(f"frame:imu_{v}" for v in variants)}


# ---------------------------------------------------------------------------------------------
# A real client, speaking the protocol, against the running pipeline


async def _client(url: str, wanted: set[str], enough, timeout_s: float = 120.0):
    """Connect, wait until every topic in ``wanted`` is advertised, subscribe to them, and
    collect the binary message frames until ``enough(got)`` (a count, not a time: under load
    fewer arrive in a fixed window), at most ``timeout_s``. Returns (subprotocol, server info,
    advertised channels by topic, payloads by topic)."""
    import websockets

    async with websockets.connect(url, subprotocols=SUBPROTOCOLS, compression=None,
                                  proxy=None, max_size=None) as ws:
        channels: dict[str, dict] = {}
        info = None
        deadline = time.monotonic() + timeout_s
        while not wanted <= set(channels):
            left = deadline - time.monotonic()
            assert left > 0, f"never advertised: {sorted(wanted - set(channels))}"
            msg = await asyncio.wait_for(ws.recv(), left)
            if isinstance(msg, str):
                d = json.loads(msg)
                if d["op"] == "serverInfo":
                    info = d
                elif d["op"] == "advertise":
                    channels.update({c["topic"]: c for c in d["channels"]})
        subs = {i: channels[t] for i, t in enumerate(sorted(wanted))}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": c["id"]} for i, c in subs.items()]}))
        got: dict[str, list[tuple[int, bytes]]] = {t: [] for t in wanted}
        while not enough(got):
            left = deadline - time.monotonic()
            assert left > 0, f"not enough within {timeout_s:g} s: " + str(
                {t: len(m) for t, m in got.items()})
            msg = await asyncio.wait_for(ws.recv(), left)
            if isinstance(msg, bytes):
                opcode, sub_id, t_ns = struct.unpack_from("<BIQ", msg)
                assert opcode == 1  # message data
                got[subs[sub_id]["topic"]].append((t_ns, msg[13:]))
        return ws.subprotocol, info, channels, got


def _schema_bytes(ch: dict) -> bytes:
    if ch["schemaEncoding"] == "protobuf":
        return base64.b64decode(ch["schema"])
    return ch["schema"].encode()


@pytest.mark.slow
def test_a_websocket_client_sees_every_variant_live(tmp_path):
    up = UpRun(tmp_path / "rec", RIG, "--sim", "TN2-XYZ", "--variants", ",".join(VARIANTS))
    try:
        up.wait_running()
        port = up.ports["--foxglove-port"]
        assert f"Foxglove/Lichtblick on ws://127.0.0.1:{port}" in up.text
        wanted = {keys.imu(RIG), f"/tf/{RIG}/reference", "/tf/static", f"/rms/{RIG}",
                  *(f"/tf/{RIG}/{v}" for v in VARIANTS),
                  *(keys.attitude(RIG, v) for v in VARIANTS),
                  *(f"/euler_err_deg/{RIG}/{v}" for v in VARIANTS)}
        per_sample = wanted - {"/tf/static", f"/rms/{RIG}"}

        def enough(got) -> bool:  # 7 s of the stream on every per-sample topic, and the rest
            return all(len(got[t]) >= 700 for t in per_sample) and all(got.values())
        proto, info, channels, got = asyncio.run(_client(f"ws://127.0.0.1:{port}", wanted,
                                                         enough))
    finally:
        assert up.stop() == 0, up.text[-3000:]
    assert proto in SUBPROTOCOLS and info["name"] == f"triax {RIG}"
    for v in VARIANTS:
        ch = channels[f"/tf/{RIG}/{v}"]
        assert (ch["encoding"], ch["schemaName"]) == ("protobuf", "foxglove.FrameTransform")
    # messages decode against the schema their channel advertised (100 of each topic, spread
    # over what arrived: a JSON Schema validation costs ~ms, and there are ~20 000)
    for topic, msgs in got.items():
        ch = channels[topic]
        for _, data in msgs[::max(1, len(msgs) // 100)]:
            doc = decode_with_schema(ch["schemaName"], ch["schemaEncoding"], _schema_bytes(ch),
                                     data)
            if topic.startswith(f"/tf/{RIG}/"):
                name = topic.rsplit("/", 1)[1]
                assert doc["child_frame_id"] == f"imu_{name}"
    # the stream is the rig's, 100 Hz by its own clock, with an estimate per sample and variant
    # (checked by content: how fast messages arrive depends on the machine's load; issue 20)
    print("foxglove client:", {t: len(m) for t, m in sorted(got.items())})
    # the bus topics carry batches (more samples each under load): count their samples
    imu = [json.loads(d) for _, d in got[keys.imu(RIG)]]
    seq = [s for d in imu for s in np.atleast_1d(d["seq"]).tolist()]
    t_dev = [t for d in imu for t in np.atleast_1d(d["t_device_ns"]).tolist()]
    assert seq == list(range(seq[0], seq[0] + len(seq)))  # every sample, in order
    assert (len(t_dev) - 1) / ((t_dev[-1] - t_dev[0]) * 1e-9) == pytest.approx(100, rel=0.02)
    # the estimates' topics are stamped as they come (an estimator lags under load): each
    # has enough messages (enough()), and the estimates follow the IMU samples one by one
    for topic in (keys.attitude(RIG, v) for v in VARIANTS):
        seqs = [s for _, d in got[topic]  # batches or single estimates: one per IMU sample
                for s in np.atleast_1d(json.loads(d)["input_seq"]).tolist()]
        assert seqs == sorted(set(seqs)) and seqs[-1] - seqs[0] < 1.05 * len(seqs), topic
    assert got["/tf/static"] and got[f"/rms/{RIG}"]
