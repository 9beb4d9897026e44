"""The recorder: a `triax record` process on a loopback bus, stopped by SIGINT or killed by
SIGKILL; the core's rotation by size; what MCAP holds (channels, JSON Schemas, Foxglove)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from support import decode_with_schema, free_port, wait_for, wire
from support import triax_cmd as _triax
from triax.schemas import (
    AttitudeError,
    AttitudeEstimate,
    EncoderSample,
    ImuSample,
    ReferenceAttitude,
    ServiceHealth,
    codec,
    keys,
)
from triax.services.evaluate.recorder import RecorderCore, RotatingLog

from triax.bus import BusSettings, open_bus
from triax.conventions import Q_ENU_FROM_NED, euler_to_quat
from triax.recording import LogReader, LogWriter, read_log

RIG = "rec"
VARIANTS = ("madgwick", "ekf_dcm_ext")


def messages(n: int, rig: str = RIG, errors: bool = False) -> list[tuple[str, object]]:
    """n samples of each stream (imu, encoder, reference, one estimate per variant; with
    ``errors``, the evaluator's error stream of each variant too)."""
    out = []
    for i in range(n):
        e = (0.01 * i, -0.005 * i, 0.02 * i)
        q = tuple(float(v) for v in euler_to_quat(np.array(e)))
        common = dict(rig=rig, seq=i, t_device_ns=i * 10_000_000, t_host_ns=1_000 + i)
        out.append((keys.imu(rig), ImuSample(**common, gyr_rad_s=(0.1 + i / 3, 0.0, 1e-7),
                                             acc_m_s2=(0.0, 0.0, -9.81),
                                             mag_gauss=(0.2, 0.01, 0.4))))
        out.append((keys.encoder(rig), EncoderSample(**common, counts=(i, 2, 3),
                                                     counts_unwrapped=(i, 2, 3),
                                                     angles_rad=(0.1, 0.2, 0.3))))
        out.append((keys.reference(rig), ReferenceAttitude(**common, quat_wxyz=q, euler_rad=e)))
        for v in VARIANTS:
            out.append((keys.attitude(rig, v), AttitudeEstimate(
                **common, variant=v, quat_wxyz=q, euler_rad=e, input_seq=i,
                input_t_device_ns=i * 10_000_000, input_t_host_ns=i)))
        if errors:
            deg = tuple(float(x) for x in np.degrees(e))
            for v in VARIANTS:
                out.append((keys.error(rig, v), AttitudeError(
                    **common, variant=v, input_seq=i, quat_wxyz=q, ref_quat_wxyz=q,
                    euler_deg=deg, ref_euler_deg=deg, error_deg=(0.0, 0.0, 0.0),
                    total_deg=0.0, heading_deg=0.0, inclination_deg=0.0)))
    return out


def bus_messages(records) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for r in records:
        if r.is_bus:
            out.setdefault(r.topic, []).append(r.data)
    return out


class Recorder:
    """A `triax record` subprocess listening on its own loopback endpoint."""

    def __init__(self, out: Path, *extra: str):
        self.ep = f"tcp/127.0.0.1:{free_port()}"
        self.proc = subprocess.Popen(
            _triax("record", "--out", str(out), "--listen", self.ep, "--rig", RIG,
                   "--log-level", "warning", *extra),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.bus = open_bus(BusSettings(connect=(self.ep,)))
        self.health: list[ServiceHealth] = []
        self.pubs: dict = {}
        self.bus.subscribe(ServiceHealth, keys.health(RIG, "recorder"), self.health.append)
        assert wait_for(lambda: self.health or self.proc.poll() is not None, 20), "no health"
        assert self.proc.poll() is None, self.proc.communicate()
        time.sleep(0.3)  # our publishers' routes to the recorder's subscription

    def stamped(self, items):
        """``items`` as this test's bus sends them (its source in every message)."""
        return [(key, msg.model_copy(update=self.bus.source.fields)) for key, msg in items]

    def publish(self, items) -> None:
        pubs = self.pubs
        for key, msg in items:
            if key not in pubs:
                pubs[key] = self.bus.publisher(type(msg), key)
            pubs[key].put(msg)

    def stop(self, sig=signal.SIGINT, timeout=20) -> tuple[str, str]:
        self.proc.send_signal(sig)
        try:
            out, err = self.proc.communicate(timeout=timeout)
        finally:
            self.bus.close()
        return out, err


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_stop_finalises_with_channels_schemas_foxglove_and_every_message_once(tmp_path, sig):
    rec = Recorder(tmp_path)
    sent = rec.stamped(messages(300, errors=True))
    rec.publish(sent)
    assert wait_for(lambda: rec.health and rec.health[-1].counters.get("written_attitude", 0)
                    >= 600)
    out, err = rec.stop(sig)
    assert rec.proc.returncode == 0, err
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 1 and out.split() == [str(files[0])]

    records, reader = read_log(files[0])
    assert reader.finalized and not reader.truncated
    got = bus_messages(records)
    # every message exactly once, in order, byte for byte as published
    expected: dict[str, list[bytes]] = {}
    for key, msg in sent:
        expected.setdefault(key, []).append(wire(msg))
    for key, payloads in expected.items():
        assert got[key] == payloads, key
    health_key = keys.health(RIG, "recorder")
    assert set(got) - set(expected) <= {health_key}

    # one channel per key: a data stream's CDR with its generated .msg (ros2msg), via the
    # indexed reader
    from mcap.reader import make_reader

    with open(files[0], "rb") as f:
        summary = make_reader(f).get_summary()
    by_topic = {c.topic: c for c in summary.channels.values()}
    assert len(by_topic) == len(summary.channels)  # one channel per topic
    for key, msg in sent[:5]:
        ch = by_topic[key]
        schema = summary.schemas[ch.schema_id]
        lay = codec.layout(type(msg))
        assert ch.message_encoding == "cdr" and schema.encoding == "ros2msg"
        assert schema.name == lay.ros_name and schema.data == lay.msg.encode()
        assert summary.statistics.channel_message_counts[ch.id] == len(expected[key])

    # Foxglove: a FrameTransform per variant and for the reference, the SDK's protobuf type,
    # from the evaluator's error stream
    from foxglove.messages import FrameTransform

    def decoded(topic):
        ch = by_topic[topic]
        schema = summary.schemas[ch.schema_id]
        return [decode_with_schema(schema.name, schema.encoding, schema.data, r.data)
                for r in records if r.topic == topic]

    sdk = FrameTransform.get_schema()
    for name in (*VARIANTS, "reference"):
        ch = by_topic[f"/tf/{RIG}/{name}"]
        schema = summary.schemas[ch.schema_id]
        assert (schema.name, schema.encoding, ch.message_encoding) == \
            ("foxglove.FrameTransform", "protobuf", "protobuf")
        assert schema.data == sdk.data
        assert summary.statistics.channel_message_counts[ch.id] == 300
    tfs = decoded(f"/tf/{RIG}/madgwick")
    q = sent[3 + 7 * 7][1].quat_wxyz  # the 8th madgwick estimate
    assert tfs[7]["parent_frame_id"] == "ned" and tfs[7]["child_frame_id"] == "imu_madgwick"
    assert [tfs[7]["rotation"][k] for k in "wxyz"] == pytest.approx(list(q), abs=1e-15)
    assert tfs[7]["timestamp"].endswith("Z")  # a google.protobuf.Timestamp: the log time
    static = decoded("/tf/static")
    assert static and static[0]["parent_frame_id"] == "world"
    assert static[0]["child_frame_id"] == "ned"
    assert [static[0]["rotation"][k] for k in "wxyz"] == pytest.approx(list(Q_ENU_FROM_NED))
    deg = decoded(f"/euler_deg/{RIG}/reference")
    assert deg[100]["yaw_deg"] == pytest.approx(np.degrees(0.02 * 100))
    # estimate − reference of the same sample: here the same angles, so zero
    err = decoded(f"/euler_err_deg/{RIG}/madgwick")
    assert len(err) == 300 and all(abs(e["yaw_deg"]) < 1e-9 for e in err)

    # times: publish time = t_host_ns, log time = receive time (now-ish)
    imu = [r for r in records if r.topic == keys.imu(RIG)]
    assert [r.publish_time_ns for r in imu] == [r.log_time_ns for r in imu]  # a batch's
    assert abs(imu[0].log_time_ns - time.time_ns()) < 120e9
    assert rec.health[-1].counters["write_errors"] == 0


def test_sigkill_leaves_every_complete_chunk_readable(tmp_path):
    rec = Recorder(tmp_path, "--chunk-size", "4k", "--flush-seconds", "0.2")
    sent = rec.stamped(messages(400))
    rec.publish(sent)
    assert wait_for(lambda: rec.health and rec.health[-1].counters.get("written_attitude", 0)
                    >= 800)
    time.sleep(0.8)  # > flush period: the last chunk is closed and on disk
    rec.stop(signal.SIGKILL)
    assert rec.proc.returncode == -signal.SIGKILL
    (path,) = tmp_path.glob("*.mcap")

    records, reader = read_log(path)  # stream mode: no summary, no footer
    assert not reader.finalized and reader.truncated
    got = bus_messages(records)
    for key in {k for k, _ in sent}:
        assert got[key] == [wire(m) for k, m in sent if k == key]

    # cut the file inside a chunk: everything of the chunks before it, nothing invented
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap.part"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    part, r2 = read_log(cut)
    assert r2.truncated and 0 < r2.chunks < reader.chunks
    assert 0 < len(part) < len(records)
    assert part == records[: len(part)]

    from mcap.reader import NonSeekingReader

    with open(cut, "rb") as f:  # the mcap package's own stream-mode reader agrees
        n = 0
        try:
            for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                n += 1
        except Exception:  # noqa: BLE001 — it raises at the cut
            pass
    assert n == len(part)


def test_sigkill_mid_run_leaves_a_readable_prefix_of_every_stream(tmp_path):
    rec = Recorder(tmp_path, "--chunk-size", "4k", "--flush-seconds", "0.2")
    sent = rec.stamped(messages(3000))
    stop = threading.Event()

    def publish():
        for k in range(0, len(sent), 50):
            if stop.is_set():
                return
            rec.publish(sent[k:k + 50])
            time.sleep(0.005)

    t = threading.Thread(target=publish, daemon=True)
    t.start()
    assert wait_for(lambda: rec.health and rec.health[-1].counters.get("written_imu", 0) > 300)
    rec.proc.kill()  # SIGKILL while messages are arriving
    rec.proc.wait(10)
    stop.set()
    t.join(10)
    rec.bus.close()
    (path,) = tmp_path.glob("*.mcap")
    records, reader = read_log(path)
    assert reader.truncated and not reader.finalized and reader.chunks > 5
    got = bus_messages(records)
    for key in {k for k, _ in sent}:
        want = [wire(m) for k, m in sent if k == key]
        assert 50 < len(got[key]) < len(want)
        assert got[key] == want[: len(got[key])]  # in order, once, nothing corrupt


def test_rotation_by_size_splits_files_that_together_hold_every_message(tmp_path):
    log = RotatingLog(tmp_path, max_bytes=20_000, chunk_size=4096)
    core = RecorderCore(log)
    sent = messages(400)
    for i, (key, msg) in enumerate(sent):
        assert core.handle(key, wire(msg), 10_000 + i)
    log.close()
    assert len(log.files) >= 3
    got: dict[str, list[bytes]] = {}
    for f in log.files:
        records, reader = read_log(f)
        assert reader.finalized
        for r in records:
            if r.is_bus:
                got.setdefault(r.topic, []).append(r.data)
        assert {r.topic for r in records if r.is_bus}  # no empty file
    for key in {k for k, _ in sent}:
        assert got[key] == [wire(m) for k, m in sent if k == key]
    assert core.counters["written"] == len(sent) and core.counters["write_errors"] == 0
    assert core.handle(sent[0][0], wire(sent[0][1]), 0) is False  # closed: counted
    assert core.counters["after_stop"] == 1 and core.counters["write_errors"] == 0


def test_rotation_by_duration(tmp_path):
    clock = [0.0]
    log = RotatingLog(tmp_path, max_seconds=1.0, clock=lambda: clock[0])
    core = RecorderCore(log)
    for i, (key, msg) in enumerate(messages(10)):
        clock[0] = i * 0.1
        core.handle(key, wire(msg), i)
    clock[0] = 6.0
    log.tick()  # nothing arrives, the file is still closed on time
    assert log.writer is None
    log.close()
    # 50 messages 0.1 s apart, a new file once the open one is ≥ 1 s old
    assert len(log.files) == 5
    assert sum(r.is_bus for f in log.files for r in read_log(f)[0]) == 50


def test_core_counts_invalid_and_keeps_unknown_keys(tmp_path):
    path = tmp_path / "x.mcap"
    w = LogWriter(path)
    core = RecorderCore(w)
    assert not core.handle(keys.imu(RIG), b'{"rig": "x"}', 1)
    assert core.handle("triax/rec/something/else/deeper", b"hello", 2)
    w.close()
    assert core.counters["invalid"] == 1 and core.counters["unknown_keys"] == 1
    assert "triax/rec/imu: invalid triax.StreamEnd" in core.last_error  # JSON on a data key
    records = list(LogReader(path))
    assert [(r.topic, r.schema_name, r.data) for r in records] == [
        ("triax/rec/something/else/deeper", "", b"hello")]


def test_record_cli_flags():
    from triax.cli import build_parser

    args = build_parser().parse_args(["record", "--out", "d", "--max-bytes", "10M",
                                      "--max-seconds", "60", "--chunk-size", "32k",
                                      "--compression", "lz4"])
    assert args.max_bytes == 10 << 20 and args.max_seconds == 60.0
    assert args.chunk_size == 32 << 10 and args.compression == "lz4"
    if os.name == "posix":
        with pytest.raises(SystemExit):
            build_parser().parse_args(["record", "--out", "d", "--max-bytes", "0"])


def test_a_fitted_magnetometer_calibration_is_saved_beside_the_recording(tmp_path):
    from triax.schemas import MagCalibrationState
    from triax.services.ingest.magcal import MagCalibration

    rec = Recorder(tmp_path)
    common = dict(rig=RIG, t_device_ns=0, t_host_ns=0, mode="auto")
    collecting = MagCalibrationState(**common, seq=0, state="collecting", coverage=0.1)
    applied = [MagCalibrationState(**common, seq=1 + i, state="applied", fits=1 + i,
                                   coverage=0.3, offset_gauss=(0.025, 0.025, 0.01 + i * 1e-3),
                                   matrix=((1.01, 0, 0), (0, 0.99, 0), (0, 0, 1)),
                                   field_gauss=0.44, rms_residual_gauss=0.0013, n_points=2000)
               for i in range(2)]
    rec.publish(rec.stamped([(keys.magcal(RIG), m) for m in (collecting, applied[0])]))
    assert wait_for(lambda: list(tmp_path.glob("*_magcal_*.json")), 10)
    rec.publish(rec.stamped([(keys.magcal(RIG), applied[1])]))  # a better fit replaces it
    assert wait_for(lambda: rec.health and rec.health[-1].counters.get("written_magcal") == 3)
    out, err = rec.stop()
    assert rec.proc.returncode == 0, err
    (saved,) = tmp_path.glob("*_magcal_*.json")
    mcap = next(tmp_path.glob("*.mcap"))
    assert saved.name == mcap.name.replace("_0000.mcap", f"_magcal_{RIG}.json")
    assert str(saved) in out.split()
    cal = MagCalibration.load(saved)  # the file triax ingest --mag-cal FILE takes
    assert json.loads(saved.read_text())["run_id"] == rec.bus.source.run_id  # whose fit
    assert cal.offset_gauss == pytest.approx([0.025, 0.025, 0.011])
    assert cal.matrix[0, 0] == pytest.approx(1.01) and cal.n_points == 2000
    # and the calibration's state is in the recording
    records, _ = read_log(mcap)
    assert len(bus_messages(records)[keys.magcal(RIG)]) == 3


def test_a_file_is_rolled_after_max_chunks_so_the_writers_index_stays_bounded(tmp_path):
    """The MCAP writer keeps one chunk index per chunk until its file is closed (~800 bytes
    each): a recorder running for hours rolls files by chunk count, every file complete."""
    log = RotatingLog(tmp_path, chunk_size=1024, max_chunks=5)
    core = RecorderCore(log)
    sent = messages(200)
    for i, (key, msg) in enumerate(sent):
        assert core.handle(key, wire(msg), 10_000 + i)
    log.close()
    assert len(log.files) >= 3
    got = 0
    for f in log.files:
        _, reader = read_log(f)
        assert reader.finalized and reader.chunks <= 5 + 1
        got += reader.messages
    assert got >= len(sent)  # every message, besides the derived channels
