"""The ingest service on real pseudo-terminals and a real Zenoh session: bad ports and bad
bytes leave it running and reporting."""

from __future__ import annotations

import os
import threading
import time
import tty

import numpy as np
import pytest
from support import free_port, wait_for
from triax.schemas import ImuSample, ReferenceAttitude, ServiceHealth, keys
from triax.services.ingest.adis16405 import encode_burst
from triax.services.ingest.magcal import MagCalibration
from triax.services.ingest.protocol import (
    EncoderRecord,
    ImuRecord,
    RigStreamDecoder,
    encode_encoder_frame,
    encode_imu_frame,
)
from triax.services.ingest.service import IngestConfig, IngestCore, IngestService

from triax.bus import BusSettings, open_bus

RIG = "svc"


class Pty:
    """A pty whose slave is reachable through ``link`` (like the sim's)."""

    def __init__(self, link: str):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        os.close(slave)
        if os.path.lexists(link):
            os.unlink(link)
        os.symlink(self.path, link)
        self.link = link

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def vanish(self) -> None:
        os.close(self.master)
        os.unlink(self.link)


def frames(seqs, gyr_x=0.1):
    w = encode_burst([gyr_x, 0, 0], [0, 0, -9.81], [0.2, 0, 0.4])
    return b"".join(encode_imu_frame(s, s * 10_000, w) + encode_encoder_frame(s, s * 10_000,
                                                                              [32000, 32000,
                                                                               32000 + s])
                    for s in seqs)


@pytest.fixture
def rig(tmp_path):
    bus = open_bus(BusSettings(listen=(f"tcp/127.0.0.1:{free_port()}",)))
    got = {"imu": [], "ref": [], "health": []}
    bus.subscribe(ImuSample, keys.imu(RIG), got["imu"].append)
    bus.subscribe(ReferenceAttitude, keys.reference(RIG), got["ref"].append)
    bus.subscribe(ServiceHealth, keys.health(RIG, "ingest"), got["health"].append)
    link = str(tmp_path / "port")
    services = []

    def start(**kw):
        cfg = IngestConfig(port=link, rig=RIG, health_period_s=0.2, stall_after_s=0.4,
                           backoff_min_s=0.05, backoff_max_s=0.2, **kw)
        svc = IngestService(cfg, bus)
        th = threading.Thread(target=svc.run, daemon=True)
        th.start()
        services.append((svc, th))
        return svc, th

    yield link, got, start
    for svc, th in services:
        svc.stop()
        th.join(5)
        assert not th.is_alive()
    bus.close()


def last_health(got):
    return got["health"][-1] if got["health"] else None


def test_core_converts_records_and_applies_mag_calibration():
    dec = RigStreamDecoder()
    recs = dec.feed(frames([0, 1]))
    cal = MagCalibration(np.array([0.1, 0.0, 0.0]), np.eye(3) * 2.0)
    out = IngestCore("r", cal).convert(recs, 123)
    kinds = [k for k, _ in out]
    # the calibration's state goes with the first sample (then once a second of sensor time)
    assert kinds == ["imu", "magcal", "encoder", "reference", "imu", "encoder", "reference"]
    state = out[1][1]
    assert (state.mode, state.state, state.applied_from_seq) == ("file", "applied", 0)
    assert state.offset_gauss == (0.1, 0.0, 0.0) and state.matrix[0] == (2.0, 0.0, 0.0)
    out = [o for o in out if o[0] != "magcal"]
    imu = out[0][1]
    assert imu.mag_calibrated and imu.mag_gauss == pytest.approx((0.2, 0.0, 0.8), abs=1e-3)
    assert imu.t_host_ns == 123 and imu.seq == 0
    ref = out[5][1]
    assert ref.seq == 1 and ref.euler_rad[2] == pytest.approx(np.deg2rad(0.036))
    assert isinstance(recs[0], ImuRecord) and isinstance(recs[1], EncoderRecord)


def test_core_calibrates_the_magnetometer_while_the_rig_turns():
    """--mag-cal auto on the simulated turntable's wire bytes: raw until the fit is accepted,
    calibrated from that sample on; the state goes out once a second and at each change."""
    from triax.services.ingest.magcal import AutoCalibrator
    from triax.services.ingest.sim import encode_sample, simulate

    r = simulate("TN2-XYZ", 100, 60, seed=0)
    core = IngestCore("r", AutoCalibrator())
    dec = RigStreamDecoder()
    imus, states = [], []
    for k in range(len(r)):
        for kind, msg in core.convert(dec.feed(encode_sample(r, k)), k):
            (imus if kind == "imu" else states if kind == "magcal" else []).append(msg)
    assert len(imus) == len(r)
    applied = [s for s in states if s.state == "applied"]
    assert applied, states[-1]
    first = applied[0].applied_from_seq
    assert 2000 < first < 5500  # once TN2-XYZ has turned through enough directions
    assert not any(m.mag_calibrated for m in imus[:first])
    assert all(m.mag_calibrated for m in imus[first:])
    # x and y within 2 mG of the simulated hard iron; z, the axis TN2-XYZ's motion determines
    # least (its 1σ ≈ 1.1 mG), within 6 mG
    err = np.abs(np.subtract(applied[-1].offset_gauss, r.hard_iron))
    assert err[0] < 2e-3 and err[1] < 2e-3 and err[2] < 6e-3, err
    assert states[0].state == "collecting" and states[0].coverage < 0.1
    assert 58 <= len(states) <= 60 + 2 * (applied[-1].fits + applied[-1].refusals)
    # calibrated, the field's magnitude no longer depends on the orientation
    after = np.linalg.norm([m.mag_gauss for m in imus[first:]], axis=1)
    before = np.linalg.norm([m.mag_gauss for m in imus[:first]], axis=1)
    assert np.std(after) < 0.3 * np.std(before)


@pytest.mark.parametrize("scenario", ["TN2-AXYZ", "TN2-XYZ"])
def test_the_self_calibration_logs_each_change_once_not_every_refit(scenario, caplog):
    """TN2-AXYZ never determines the offsets: its fits are refused every 5 s, for one reason,
    said once. TN2-XYZ's first fit is accepted and refined every few seconds: said once too
    (before, each refusal and each refinement was logged: "turn the sensor through more
    orientations" every 5 s on the simulated rig)."""
    import logging

    from triax.services.ingest.magcal import AutoCalibrator
    from triax.services.ingest.sim import encode_sample, simulate

    r = simulate(scenario, 100, 75, seed=0)
    core = IngestCore("r", AutoCalibrator())
    dec = RigStreamDecoder()
    with caplog.at_level(logging.INFO, logger="triax.ingest"):
        for k in range(len(r)):
            core.convert(dec.feed(encode_sample(r, k)), k)
    said = [rec.getMessage() for rec in caplog.records if rec.levelno >= logging.INFO]
    refused = [m for m in said if "fit refused" in m]
    calibrated = [m for m in said if "magnetometer calibrated" in m]
    auto = core.auto
    if scenario == "TN2-AXYZ":
        assert auto.calibration is None and auto.refusals >= 8
        assert len(refused) == 1 and not calibrated, said
        assert "another axis" in refused[0] and "said again only when" in refused[0]
    else:
        assert auto.fits >= 5 and auto.refusals >= 1
        assert len(calibrated) == 1 and len(refused) == 1, said


def test_self_calibration_is_the_same_in_batches_as_sample_by_sample():
    """The service publishes batches: the calibrator still takes every sample in order, a
    batch's rows before the accepted sample stay raw and the rest are calibrated, and the
    states go out after the batch they fell in — the same messages as one by one."""
    from triax.services.ingest.magcal import AutoCalibrator
    from triax.services.ingest.sim import encode_sample, simulate

    r = simulate("TN2-XYZ", 100, 60, seed=0)
    wire = [encode_sample(r, k) for k in range(len(r))]
    one, many = IngestCore("r", AutoCalibrator()), IngestCore("r", AutoCalibrator())
    dec1, dec2 = RigStreamDecoder(), RigStreamDecoder()
    want = []
    for w in wire:
        want += [(kind, m) for kind, m in one.convert(dec1.feed(w), 7) if kind in
                 ("imu", "magcal")]
    got = []
    for k in range(0, len(wire), 37):  # batches across the acceptance
        got += [(kind, m) for kind, m in many.batches(dec2.feed(b"".join(wire[k:k + 37])), 7)
                if kind in ("imu", "magcal")]
    imu_want = [m for kind, m in want if kind == "imu"]
    imu_got = [s for kind, b in got if kind == "imu" for s in b.samples()]
    assert [m.mag_gauss for m in imu_got] == [m.mag_gauss for m in imu_want]
    flags = [m.mag_calibrated for m in imu_got]
    assert flags == [m.mag_calibrated for m in imu_want] and any(flags) and not all(flags)
    assert [m for kind, m in got if kind == "magcal"] == \
        [m for kind, m in want if kind == "magcal"]


def test_missing_port_then_appears(rig):
    link, got, start = rig
    svc, th = start()
    assert wait_for(lambda: last_health(got) and last_health(got).state == "disconnected")
    assert last_health(got).counters["open_failures"] >= 1 and "cannot open" in (
        last_health(got).last_error)
    p = Pty(link)
    assert wait_for(lambda: svc.state == "running")
    time.sleep(0.2)  # pyserial flushes the input on open
    p.write(frames(range(5)))
    assert wait_for(lambda: len(got["imu"]) == 5 and len(got["ref"]) == 5)
    assert [m.seq for m in got["imu"]] == list(range(5))
    p.vanish()


def test_vanished_port_reconnects_and_gap_is_visible(rig):
    link, got, start = rig
    p = Pty(link)
    svc, th = start()
    assert wait_for(lambda: svc.state == "running")
    time.sleep(0.2)
    p.write(frames(range(3)))
    assert wait_for(lambda: len(got["imu"]) == 3)
    p.vanish()
    assert wait_for(lambda: svc.counters["port_errors"] + svc.counters["open_failures"] >= 1)
    assert th.is_alive()
    p2 = Pty(link)
    assert wait_for(lambda: svc.state == "running" and svc.counters["reconnects"] >= 1)
    time.sleep(0.2)
    p2.write(frames(range(10, 13)))
    assert wait_for(lambda: len(got["imu"]) == 6)
    assert [m.seq for m in got["imu"]] == [0, 1, 2, 10, 11, 12]
    assert wait_for(lambda: last_health(got).counters["lost_frames"] >= 7)
    assert last_health(got).counters["imu_seq_gaps"] == 1
    p2.vanish()


def test_stalled_port_reports_stalled(rig):
    link, got, start = rig
    p = Pty(link)
    svc, th = start()
    assert wait_for(lambda: svc.state == "running")
    time.sleep(0.2)
    p.write(frames([0]))
    assert wait_for(lambda: last_health(got) and last_health(got).state == "stalled", 5)
    assert th.is_alive()
    p.write(frames([1]))
    assert wait_for(lambda: len(got["imu"]) == 2)
    assert wait_for(lambda: last_health(got).state == "running")
    p.vanish()


def test_garbage_only_port_keeps_running_and_counts(rig):
    link, got, start = rig
    p = Pty(link)
    svc, th = start()
    assert wait_for(lambda: svc.state == "running")
    time.sleep(0.2)
    rng = np.random.default_rng(0)
    def said() -> bool:  # a health report has said no-frames, and counted enough bytes
        return any(h.state == "no-frames" for h in got["health"]) and (
            last_health(got).counters["skipped_bytes"] > 5000)

    end = time.monotonic() + 30.0  # garbage until health has said so (or 30 s)
    while time.monotonic() < end and not said():
        p.write(rng.integers(0, 256, 500, dtype=np.uint8).tobytes() + b"\xa5\x5a\x1f\x01")
        time.sleep(0.02)
    assert said()
    states = {h.state for h in got["health"]}
    assert "no-frames" in states
    assert got["imu"] == [] and th.is_alive()
    c = last_health(got).counters
    assert c["crc_errors"] + c["truncated"] + c["bad_header"] > 0
    p.vanish()


GOOD_LINE = b"0 0 0 10 20 30 0 0 -1000 250 10 400 32000 32000 32250\n"


def _text_service(rig) -> tuple[Pty, dict]:
    """A pty and an ingest service reading it as a thesis text log, running."""
    link, got, start = rig
    p = Pty(link)
    svc, _ = start(input_format="thesis-text")
    assert wait_for(lambda: svc.state == "running")
    time.sleep(0.2)
    return p, got


def test_thesis_text_input(rig):
    p, got = _text_service(rig)
    p.write(GOOD_LINE * 4 + b"rubbish\n")
    assert wait_for(lambda: len(got["imu"]) == 4 and len(got["ref"]) == 4)
    assert got["imu"][0].gyr_rad_s == pytest.approx((0.01, 0.02, 0.03))
    assert got["imu"][0].temp_c is None
    assert got["ref"][0].euler_rad[2] == pytest.approx(np.pi / 20)  # 250 counts = 9°
    assert wait_for(lambda: last_health(got).counters.get("rejected_lines") == 1)
    p.vanish()


def test_thesis_text_with_huge_numbers_loses_no_good_line(rig):
    """Words too big for any reading are rejected lines — not a port failure that reconnects
    and drops the lines around them."""
    p, got = _text_service(rig)
    bad = b"0 0 0 10 20 30 0 0 -1000 250 10 400 99999999999999999999 1 1\n"
    for i in range(400):
        p.write(GOOD_LINE + (bad if i % 40 == 20 else b""))
    assert wait_for(lambda: len(got["imu"]) == 400, timeout=10)
    assert wait_for(lambda: last_health(got).counters.get("rejected_lines") == 10)
    c = last_health(got).counters
    assert (c["port_errors"], c["reconnects"]) == (0, 0)
    assert [m.seq for m in got["imu"]] == list(range(400))
    p.vanish()


def test_stop_between_a_sample_and_the_boards_estimate_of_it_waits_for_the_estimate(rig):
    from triax.schemas import AttitudeEstimate
    from triax.services.ingest.protocol import encode_board_attitude_frame

    link, got, start = rig
    board = []
    svc, th = start(read_timeout_s=0.02, tail_s=2.0)
    bus = svc.bus
    bus.subscribe(AttitudeEstimate, keys.attitude(RIG, "board"), board.append)
    p = Pty(link)
    assert wait_for(lambda: svc.state == "running")
    time.sleep(0.2)
    estimate = [encode_board_attitude_frame(s, s * 10_000, s, (1.0, 0.0, 0.0, 0.0))
                for s in range(4)]
    p.write(b"".join(frames([s]) + estimate[s] for s in range(3)) + frames([3]))
    assert wait_for(lambda: len(got["imu"]) == 4 and len(board) == 3)
    svc.stop()
    time.sleep(0.3)  # the read loop has seen the stop (its reads time out after 20 ms)
    p.write(estimate[3])
    th.join(5)
    assert wait_for(lambda: len(board) == 4)
    assert [m.input_seq for m in board] == [m.seq for m in got["imu"]]
    p.vanish()


def test_the_end_of_a_run_ends_the_data_streams_and_sends_nothing_invalid(tmp_path):
    """At stop ingest ends its streams. The magnetometer's calibration state is no data
    stream: a StreamEnd on its key was read as a MagCalibrationState and counted invalid by
    every recorder and dashboard ("invalid 1" at the end of each `triax up`)."""
    from triax.schemas import MagCalibrationState

    bus = open_bus(BusSettings(listen=(f"tcp/127.0.0.1:{free_port()}",)))
    try:
        magcal = bus.subscribe(MagCalibrationState, keys.magcal(RIG), lambda m: None)
        imu = bus.subscribe(ImuSample, keys.imu(RIG), lambda m: None)
        svc = IngestService(IngestConfig(port=str(tmp_path / "none"), rig=RIG), bus)
        with pytest.raises(TypeError, match="no stream end"):
            svc.pubs["magcal"].end(RIG)
        assert svc.pubs["magcal"].wait_matched(5.0) and svc.pubs["imu"].wait_matched(5.0)
        svc.end_streams()
        assert wait_for(lambda: imu.ends == 1)
        time.sleep(0.3)
        assert (magcal.invalid, magcal.ends) == (0, 0)
        assert svc.health.last_error is None
    finally:
        bus.close()


@pytest.mark.parametrize("name", ["binary", "thesis-text", "csv", "mavlink", "vectornav"])
def test_every_formats_decoder_answers_the_read_loops_one_path(name):
    """The read loop calls ``records(items, host_ns)`` and reads ``estimate_due`` on whatever
    decoder the format gives (services/ingest/decoder.py): each format's, built with its
    default options, takes both — and its records from two samples' bytes, given the host times
    they were read at, are the ones it decodes without them."""
    import argparse

    from triax.services.ingest import formats
    from triax.services.ingest.decoder import DecoderBase

    if name == "mavlink":
        pytest.importorskip("pymavlink")
    assert set(formats.names()) == {"binary", "thesis-text", "csv", "mavlink", "vectornav"}
    mod = formats.module(name)
    parser = argparse.ArgumentParser()
    if hasattr(mod, "add_arguments"):
        mod.add_arguments(parser)
    args = parser.parse_args([])
    opts = mod.options(args) if hasattr(mod, "options") else None
    make = lambda: mod.decoder(IngestConfig(port="x", input_format=name,  # noqa: E731
                                            format_options=opts))
    dec = make()
    assert isinstance(dec, DecoderBase) and dec.estimate_due is False
    data = _two_samples(name)
    items = dec.scan(data)
    got = dec.records(items, [1_000 * (i + 1) for i in range(len(items))])
    plain = make().feed(data)
    assert len(got) == len(plain) >= 1, name
    assert [type(r) for r in got] == [type(r) for r in plain]


def _two_samples(name: str) -> bytes:
    """Two IMU samples in the format's own bytes: this file's rig frames and thesis lines, a CSV
    sketch's lines, VectorNav's manual's example, MAVLink packed by pymavlink."""
    if name == "binary":
        return frames([0, 1])
    if name == "thesis-text":
        return GOOD_LINE * 2
    if name == "csv":
        return b"t_ms,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n5,0,0,-1,0,0,0\n"
    if name == "vectornav":
        from test_formats_vectornav import YMR_27  # VectorNav's manual's example response

        return (YMR_27 + b"\r\n") * 2
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None, srcSystem=1, srcComponent=1)
    return b"".join(mav.highres_imu_encode(10_000 * i, 0.0, 0.0, -9.8, 0.0, 0.0, 0.0, 0.2, 0.0,
                                           0.4, 1013, 0, 0, 20.0, 0x1FF, 0).pack(mav)
                    for i in range(2))
