"""`triax foxglove`: the pure core (bus message → channels and payloads, hostile input counted),
the layout in docs/, and a real Foxglove WebSocket client against the running pipeline."""

from __future__ import annotations

import asyncio
import base64
import json
import re
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from support import UpRun, decode_with_schema, triax_cmd, wire
from triax.schemas import (
    AngleRms,
    AttitudeError,
    AttitudeEstimate,
    EvaluationStats,
    ImuSample,
    ReferenceAttitude,
    codec,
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
    return core.handle(key, wire(msg), time.time_ns())


def _decoded(out) -> dict:
    c = out.channel
    return decode_with_schema(c.schema_name, c.schema_encoding, c.schema_data, out.data)


def _errors(variant: str, seqs, yaw_err_deg: float = 0.0, rig: str = RIG):
    """The evaluator's error stream of ``variant`` for these reference seqs (columns)."""
    msgs = []
    for i in seqs:
        e = (0.1, -0.2, 0.01 * i)
        q = tuple(float(v) for v in euler_to_quat(np.array(e)))
        deg = tuple(float(v) for v in np.degrees(e))
        msgs.append(AttitudeError(rig=rig, seq=i, t_device_ns=i * 10_000_000,
                                  t_host_ns=3_000 + i, variant=variant, input_seq=i,
                                  quat_wxyz=q, ref_quat_wxyz=q, euler_deg=deg,
                                  ref_euler_deg=deg, error_deg=(0.0, 0.0, yaw_err_deg),
                                  total_deg=abs(yaw_err_deg), heading_deg=yaw_err_deg,
                                  inclination_deg=0.0))
    return codec.from_messages(msgs)


def test_core_shows_the_evaluators_error_stream_on_the_recordings_channels():
    """The bridge pairs nothing: the error stream (CDR on its key's channel, its bytes) gives
    each variant's transform, angles and the evaluator's error, and the reference's once per
    reference sample."""
    core = BridgeCore(RIG)
    payload = codec.encode(_errors("madgwick", [3, 4], yaw_err_deg=2.0))
    out = core.handle(keys.error(RIG, "madgwick"), payload, time.time_ns())
    topics = [o.channel.topic for o in out]
    assert topics[:2] == [keys.error(RIG, "madgwick"), "/tf/static"]
    assert set(topics) == {keys.error(RIG, "madgwick"), "/tf/static", f"/tf/{RIG}/madgwick",
                           f"/euler_deg/{RIG}/madgwick", f"/euler_err_deg/{RIG}/madgwick",
                           f"/tf/{RIG}/reference", f"/euler_deg/{RIG}/reference"}
    bus = out[0]
    lay = codec.layout(AttitudeError)
    assert (bus.channel.message_encoding, bus.channel.schema_encoding,
            bus.channel.schema_name) == ("cdr", "ros2msg", lay.ros_name)
    assert bus.channel.schema_data == lay.msg.encode() and bus.data == payload
    assert [r["input_seq"] for r in _decoded(bus)["samples"]] == [3, 4]
    by = {}
    for o in out:
        by.setdefault(o.channel.topic, []).append(o)
    tf = _decoded(by[f"/tf/{RIG}/reference"][0])
    assert tf["parent_frame_id"] == "ned" and tf["child_frame_id"] == "imu_reference"
    assert by[f"/tf/{RIG}/reference"][0].channel.schema_encoding == "protobuf"
    assert _decoded(by[f"/euler_deg/{RIG}/reference"][0])["yaw_deg"] == pytest.approx(
        np.degrees(0.03))
    err = [_decoded(o) for o in by[f"/euler_err_deg/{RIG}/madgwick"]]
    assert [(e["seq"], e["yaw_deg"]) for e in err] == [(3, 2.0), (4, 2.0)]
    # another variant's errors of the same samples: its channels, the reference not again
    out = core.handle(keys.error(RIG, "vqf"), codec.encode(_errors("vqf", [3, 4])), 1)
    topics = {o.channel.topic for o in out}
    assert f"/tf/{RIG}/vqf" in topics and f"/tf/{RIG}/reference" not in topics
    # nothing is derived from the full-rate streams (no pairing here)
    assert _feed(core, keys.reference(RIG), _att(ReferenceAttitude, 5))[1:] == []
    assert _feed(core, keys.attitude(RIG, "madgwick"), _est("madgwick", 5))[1:] == []


def test_core_takes_batches_and_stream_ends():
    """A batch goes on its key's channel as its bytes; a stream end is shown nowhere."""
    from triax.schemas import StreamEnd

    core = BridgeCore(RIG)
    refs = codec.from_messages([_att(ReferenceAttitude, i) for i in range(4)])
    payload = codec.encode(refs)
    (bus,) = core.handle(keys.reference(RIG), payload, time.time_ns())
    assert bus.channel.topic == keys.reference(RIG) and bus.data == payload
    assert bus.channel.schema_name == "triax_msgs/msg/ReferenceBatch"
    end = StreamEnd(rig=RIG, t_host_ns=1, samples=4, next_seq=4)
    assert core.handle(keys.reference(RIG), end.to_json(), 1) == []
    assert core.counters["ends"] == 1 and core.counters["invalid"] == 0
    assert core.counters["samples"] == 4


def test_only_thinned_streams_are_subscribed_by_default():
    from triax.services.evaluate.foxglove_bridge import viewer_keys

    wanted = viewer_keys(RIG)
    assert keys.error(RIG, "*") in wanted and keys.evaluation(RIG, "*") in wanted
    assert not {keys.imu(RIG), keys.reference(RIG), keys.attitude(RIG, "*")} & set(wanted)
    assert viewer_keys(RIG, full_rate=True) == [f"triax/{RIG}/**"]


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
    assert core.handle(keys.imu(RIG), wire(imu), 0)
    assert core.handle(keys.imu(RIG), b"{not json", 0) == []
    assert core.handle(keys.imu(RIG), b" " * 70_000, 0) == []
    assert core.handle(keys.imu("other"), wire(imu), 0) == []
    assert core.handle(f"triax/{RIG}/bogus", b"{}", 0) == []
    foreign = imu.model_copy(update={"run_id": "run-b"})
    assert core.handle(keys.imu(RIG), wire(foreign), 0) == []
    # an estimate on another variant's key
    wrong = _est("madgwick", 1).model_copy(update={"run_id": "run-a"})
    assert core.handle(keys.attitude(RIG, "vqf"), wire(wrong), 0) == []
    assert core.counters["invalid"] == 3 and core.counters["unknown_keys"] == 2
    assert core.guard.foreign == 1
    # channels are bounded: hundreds of invented variants make no more than max_topics
    for i in range(300):
        est = _est(f"v{i}", 1).model_copy(update={"run_id": "run-a"})
        core.handle(keys.attitude(RIG, f"v{i}"), wire(est), 0)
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
        err = codec.encode(_errors(v, [1], rig="rig1"))
        st = _stats(v, 1.0).model_copy(update={"rig": "rig1"})
        topics |= {o.channel.topic for o in core.handle(keys.error("rig1", v), err, 1)}
        topics |= {o.channel.topic for o in core.handle(keys.evaluation("rig1", v),
                                                        st.to_json(), 1)}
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
        by_channel = {c["id"]: i for i, c in subs.items()}
        await _subscribe(ws, subs)
        got: dict[str, list[tuple[int, bytes]]] = {t: [] for t in wanted}
        refused: list[str] = []
        while not enough(got):
            try:
                msg = await asyncio.wait_for(ws.recv(), max(0.0, deadline - time.monotonic()))
            except TimeoutError:
                raise AssertionError(f"not enough within {timeout_s:g} s: " + str(
                    {t: len(m) for t, m in got.items()}) + f"; refused: {refused}") from None
            if isinstance(msg, str):
                again = _refused_channel(json.loads(msg), by_channel)
                if again is not None:
                    refused.append(subs[again]["topic"])
                    assert len(refused) <= 20, f"subscriptions refused again and again: {refused}"
                    await asyncio.sleep(0.1)
                    await _subscribe(ws, {again: subs[again]})
            elif isinstance(msg, bytes):
                opcode, sub_id, t_ns = struct.unpack_from("<BIQ", msg)
                assert opcode == 1  # message data
                got[subs[sub_id]["topic"]].append((t_ns, msg[13:]))
        return ws.subprotocol, info, channels, got


async def _subscribe(ws, subs: dict[int, dict]) -> None:
    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": i, "channelId": c["id"]} for i, c in subs.items()]}))


def _refused_channel(op: dict, by_channel: dict[int, int]) -> int | None:
    """The subscription id the server refused as an unknown channel, if ``op`` says so.

    The SDK sends a channel's advertisement before it adds the channel to the client's map
    (connected_client.rs ``advertise_channels`` in foxglove-sdk 0.26's source; 0.30.3 refused
    /rms so in a run), so a client that subscribes at once can be refused a channel it was just
    told of; asking again is the remedy."""
    m = re.fullmatch(r"Unknown channel ID: (\d+)", str(op.get("message", "")))
    if op.get("op") != "status" or m is None:
        return None
    return by_channel.get(int(m.group(1)))


def test_a_refused_subscription_is_read_off_the_sdks_own_status_message():
    import foxglove
    import websockets

    async def ask(url: str):
        async with websockets.connect(url, subprotocols=SUBPROTOCOLS, proxy=None) as ws:
            await _subscribe(ws, {7: {"id": 424242}})
            while True:
                d = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if d["op"] == "status":
                    return d

    ctx = foxglove.Context()
    server = foxglove.start_server(host="127.0.0.1", port=0, context=ctx)
    try:
        status = asyncio.run(ask(f"ws://127.0.0.1:{server.port}"))
    finally:
        server.stop()
    assert _refused_channel(status, {424242: 7}) == 7
    assert _refused_channel(status, {1: 7}) is None
    assert _refused_channel({"op": "advertise", "channels": []}, {424242: 7}) is None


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
        wanted = {f"/tf/{RIG}/reference", "/tf/static", f"/rms/{RIG}",
                  *(f"/tf/{RIG}/{v}" for v in VARIANTS),
                  *(keys.error(RIG, v) for v in VARIANTS),
                  *(f"/euler_err_deg/{RIG}/{v}" for v in VARIANTS)}
        # one message per scored pair; the raw error channels carry a batch of pairs per
        # message (as many as a publish tick gathered: fewer, larger ones on a loaded host), so
        # they are counted by their rows below, not by their messages
        per_sample = wanted - {"/tf/static", f"/rms/{RIG}", *(keys.error(RIG, v)
                                                               for v in VARIANTS)}

        def enough(got) -> bool:  # 7 s of the (thinned, 50 Hz) stream on every per-pair
            return all(len(got[t]) >= 350 for t in per_sample) and all(got.values())  # topic
        try:
            proto, info, channels, got = asyncio.run(_client(f"ws://127.0.0.1:{port}", wanted,
                                                             enough))
        except AssertionError as exc:  # with what the run said (the bridge's drops, a stall)
            status = subprocess.run(triax_cmd("status", "--rig", RIG, "--connect",
                                              f"tcp/127.0.0.1:{up.bus_port}"),
                                    capture_output=True, text=True, timeout=60)
            raise AssertionError(f"{exc}\n{status.stdout}\n{up.text[-3000:]}") from None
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
    # the counts follow the error stream: the 100 Hz rig thinned to 50 Hz (every 2nd seq),
    # one transform and one error per scored pair and variant, the reference's once
    print("foxglove client:", {t: len(m) for t, m in sorted(got.items())})
    first = got[f"/tf/{RIG}/reference"]
    span_s = (first[-1][0] - first[0][0]) * 1e-9
    assert len(first) >= 350 and len(first) / span_s == pytest.approx(50, rel=0.2)
    for v in VARIANTS:
        ch = channels[keys.error(RIG, v)]
        batches = [len(decode_with_schema(ch["schemaName"], "ros2msg", _schema_bytes(ch),
                                          d)["samples"]) for _, d in got[keys.error(RIG, v)]]
        rows = sum(batches)
        # the bridge sends a batch, then a transform and an error per row of it: the client
        # stops mid-stream, so the last batch's rows may be partly in (a batch holds what one
        # publish tick gathered: more rows on a loaded host), and the first may have begun
        # before the subscription
        for derived in (f"/tf/{RIG}/{v}", f"/euler_err_deg/{RIG}/{v}"):
            assert rows - batches[-1] - 8 <= len(got[derived]) <= rows + 8, (v, derived,
                                                                              batches[-3:])
        assert abs(rows - len(first)) <= batches[-1] + 0.1 * len(first), (v, rows, len(first))
    assert got["/tf/static"] and got[f"/rms/{RIG}"]
