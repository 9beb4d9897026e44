"""The ingest service: serial bytes → typed messages on the bus.

The bytes are decoded by the ``--format``'s decoder (:mod:`triax.services.ingest.formats`: the
rig's framed protocol, the thesis log, CSV, MAVLink, VectorNav …); its records — IMU samples,
the rig's encoders, the source's own attitude (published as variant ``board``) — are what the
rest of this module turns into messages, whatever the format.

:class:`IngestCore` is pure (records → messages, no bus, no port). :class:`IngestService` is
the loop around it: open the port (pyserial: a device, a pty, or a URL such as
``socket://host:port``), read, decode, publish; reconnect with exponential backoff when the port
disappears; publish its health (:mod:`triax.health`: rates, counters, state) about once a
second, also while disconnected. No input stops it. Every message carries the bus's source
(:mod:`triax.sources`).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import serial
from triax.schemas import (
    MAX_BATCH,
    AttitudeBatch,
    AttitudeEstimate,
    Batch,
    EncoderBatch,
    EncoderSample,
    ImuBatch,
    ImuSample,
    MagCalibrationState,
    ReferenceAttitude,
    ReferenceBatch,
    keys,
)
from triax.schemas.base import Message
from triax.schemas.imu import MISSING_MAG
from triax.services.ingest import formats
from triax.services.ingest.adis16405 import DEFAULT_SCALES, AdisScales
from triax.services.ingest.encoders import counts_to_rad, table_quat
from triax.services.ingest.formats.transport import open_port
from triax.services.ingest.magcal import AutoCalibrator, MagCalibration
from triax.services.ingest.protocol import EncoderRecord, ImuRecord
from triax.services.ingest.records import BOARD_VARIANT, BoardAttitudeRecord

from triax.conventions import quat_to_euler
from triax.flow import Service
from triax.health import BAD_INPUT, SAMPLES, HealthFields
from triax.sources import Source

log = logging.getLogger("triax.ingest")
SERVICE = "ingest"


@dataclass(frozen=True)
class IngestConfig:
    port: str
    baud: int = 115200
    rig: str = "rig1"
    input_format: str = formats.DEFAULT  #: a name in formats.FORMATS
    #: the format's own options (its module's ``options(args)``); None: its defaults
    format_options: object | None = None
    scales: AdisScales = DEFAULT_SCALES
    mag_cal: MagCalibration | AutoCalibrator | None = None  #: a file's, self-calibrating, none
    text_rate_hz: float = 100.0
    backoff_min_s: float = 0.1
    backoff_max_s: float = 2.0
    health_period_s: float = 1.0
    read_timeout_s: float = 0.05
    stall_after_s: float = 1.0
    #: publish what was read at most this often (one batch per stream): fewer, larger messages
    #: at high rates for at most this much delay; a slower stream goes out sample by sample
    batch_s: float = 0.005
    #: at stop, wait at most this long for the board's estimate of the last sample read (it
    #: follows its sample by the filter's run time, well under a millisecond on the board)
    tail_s: float = 0.05


class IngestCore:
    """Decoded records → messages of kind "imu", "encoder", "reference" and "magcal": as
    batches (one per kind and read, the service's form; :meth:`batches`) or one message per
    sample (:meth:`convert`). ``mag_cal``: a fixed calibration (a file's), an
    :class:`AutoCalibrator` (fed every raw field; its calibration applied from the sample it is
    accepted at, within a batch too), or None (the field raw). The calibration's state goes out
    as a MagCalibrationState when it changes and every :data:`MAGCAL_PERIOD_NS` of sensor
    time (after the batch of the sample it is due at)."""

    MAGCAL_PERIOD_NS = 1_000_000_000

    def __init__(self, rig: str, mag_cal: MagCalibration | AutoCalibrator | None = None,
                 source: Source | None = None) -> None:
        self.rig = rig
        self.mag_cal = mag_cal
        self.auto = mag_cal if isinstance(mag_cal, AutoCalibrator) else None
        self._source = (source or Source()).fields  # stamped on every message
        self._magcal_seq = 0
        self._magcal_due = True
        self._magcal_last_ns: int | None = None
        self._refusals_seen = 0
        self._refusal_logged: str | None = None  #: the kind of refusal last logged
        self.applied_from_seq: int | None = None if mag_cal is None or (
            self.auto is not None and not self.auto.resumed) else 0
        self._board_seq = 0
        self._board_input: int | None = None  # the IMU seq of the last board estimate
        self._last_imu_host: tuple[int, int] = (-1, 0)  # (seq, t_host_ns) of the latest sample

    def imu_message(self, rec: ImuRecord, t_host_ns: int) -> ImuSample:
        return self._imu_batch([rec], [t_host_ns])[0].samples()[0]

    def _mags(self, imu: list[ImuRecord], t_host_ns: list[int]
              ) -> tuple[np.ndarray, list[bool], list[MagCalibrationState]]:
        """The batch's magnetometer rows (calibrated as each sample's calibration says),
        whether each is calibrated, and the magcal messages due in it (each the state at its
        sample)."""
        raw = np.array([r.reading.mag_gauss for r in imu], dtype=float).reshape(-1, 3)
        auto = self.auto
        states: list[MagCalibrationState] = []
        if auto is None:
            calibrated = self.mag_cal is not None
            mag = raw if self.mag_cal is None else self.mag_cal.apply(raw)
            for rec, t_host in zip(imu, t_host_ns, strict=True):
                if self._magcal_now(rec.t_device_ns):
                    states.append(self.magcal_message(rec.t_device_ns, t_host))
            return mag, [calibrated] * len(imu), states
        mag = raw.copy()
        flags: list[bool] = []
        for i, (rec, t_host) in enumerate(zip(imu, t_host_ns, strict=True)):
            self._feed_auto(rec)  # the calibrator takes every sample, in order
            cal = auto.calibration
            if cal is not None:
                mag[i] = cal.apply(raw[i])
            flags.append(cal is not None)
            if self._magcal_now(rec.t_device_ns):
                states.append(self.magcal_message(rec.t_device_ns, t_host))
        return mag, flags, states

    def _feed_auto(self, rec: ImuRecord) -> None:
        auto = self.auto
        if auto.add(rec.reading.mag_gauss, rec.t_device_ns):
            self.applied_from_seq = rec.seq
            self._magcal_due = True
            self._refusal_logged = None  # a refusal after this is news again
            c = auto.calibration
            # the first fit is news; the refinements that follow every few seconds are not
            # (each is on triax/<rig>/magcal and the dashboard)
            log.log(logging.INFO if auto.fits == 1 else logging.DEBUG,
                    "magnetometer calibrated from seq %d (fit %d): offset %s G, field %.4f G, "
                    "residual %.2f mG (%d samples, %.0f %% of the sphere)%s", rec.seq, auto.fits,
                    np.round(c.offset_gauss, 4), c.field_gauss, c.rms_residual_gauss * 1e3,
                    c.n_points, 100 * auto.coverage,
                    "; later, better-determined fits replace it quietly" if auto.fits == 1
                    else "")
        if auto.refusals != self._refusals_seen:
            self._refusals_seen = auto.refusals
            self._magcal_due = True
            # a state change is news, the same refusal every refit_s is not (the bus and
            # health carry the count and the latest reason)
            if auto.last_refusal_kind != self._refusal_logged:
                self._refusal_logged = auto.last_refusal_kind
                log.info("magnetometer fit refused: %s (%d so far; said again only when the "
                         "reason changes)", auto.last_refusal, auto.refusals)

    def _imu_batch(self, imu: list[ImuRecord], t_host_ns: list[int]
                   ) -> tuple[ImuBatch, list[MagCalibrationState]]:
        """The batch, and the magcal messages due in it."""
        readings = [r.reading for r in imu]
        mag, calibrated, states = self._mags(imu, t_host_ns)
        # a source without a magnetometer: "not measured" (zeros and the flag on the wire)
        no_mag = ~np.isfinite(mag).all(axis=1)
        missing = [0] * len(imu)
        if no_mag.any():
            mag[no_mag] = 0.0
            missing = [MISSING_MAG if m else 0 for m in no_mag.tolist()]
            calibrated = [c and not m for c, m in zip(calibrated, no_mag, strict=True)]
        self._last_imu_host = (imu[-1].seq, t_host_ns[-1])
        return ImuBatch(
            rig=self.rig, **self._source, seq=[r.seq for r in imu],
            t_device_ns=[r.t_device_ns for r in imu], t_host_ns=t_host_ns,
            gyr_rad_s=np.array([r.gyr_rad_s for r in readings], dtype=float).tolist(),
            acc_m_s2=np.array([r.acc_m_s2 for r in readings], dtype=float).tolist(),
            mag_gauss=mag.tolist(), temp_c=[r.temp_c for r in readings],
            supply_v=[r.supply_v for r in readings],
            aux_adc_v=[0.0 if r.aux_adc_v is None else r.aux_adc_v for r in readings],
            stale=[r.stale for r in readings], alarm=[r.alarm for r in readings],
            nd_mask=[r.nd_mask for r in readings], ea_mask=[r.ea_mask for r in readings],
            mag_calibrated=calibrated, missing=missing), states

    def _board_batch(self, recs: list[BoardAttitudeRecord], t_host_ns: list[int]
                     ) -> AttitudeBatch:
        """The source's own estimates, as an estimator's: variant ``board``, ``input_seq``
        the IMU sample's (its host time when that sample is the latest one published)."""
        quats = np.array([r.quat_wxyz for r in recs], dtype=float).reshape(-1, 4)
        last_seq, last_host = self._last_imu_host
        inputs_host = [last_host if r.seq == last_seq else t for r, t in
                       zip(recs, t_host_ns, strict=True)]
        seqs = list(range(self._board_seq, self._board_seq + len(recs)))
        self._board_seq += len(recs)
        gaps = []  # the board skipped IMU samples (it estimates at a lower rate, or lost some)
        for r in recs:
            gaps.append(self._board_input is not None and r.seq != self._board_input + 1)
            self._board_input = r.seq
        return AttitudeBatch(
            rig=self.rig, **self._source, variant=BOARD_VARIANT, seq=seqs,
            t_device_ns=[r.t_device_ns for r in recs], t_host_ns=t_host_ns,
            quat_wxyz=quats.tolist(), euler_rad=quat_to_euler(quats).tolist(),
            flags=[r.flags for r in recs], input_seq=[r.seq for r in recs],
            input_t_device_ns=[r.t_device_ns for r in recs], input_t_host_ns=inputs_host,
            latency_s=[max(0.0, (t - h) * 1e-9) for t, h in zip(t_host_ns, inputs_host,
                                                              strict=True)],
            gap=gaps)

    def _encoder_batches(self, enc: list[EncoderRecord],
                         t_host_ns: list[int]) -> tuple[EncoderBatch, ReferenceBatch]:
        # the attitude math, vectorised over the chunk
        angles = counts_to_rad(np.array([r.counts_unwrapped for r in enc]))
        quats = table_quat(angles)
        eulers = quat_to_euler(quats)
        common = dict(rig=self.rig, **self._source, seq=[r.seq for r in enc],
                      t_device_ns=[r.t_device_ns for r in enc],
                      t_host_ns=t_host_ns)
        return (EncoderBatch(**common, counts=[r.counts for r in enc],
                             counts_unwrapped=[r.counts_unwrapped for r in enc],
                             angles_rad=angles.tolist()),
                ReferenceBatch(**common, quat_wxyz=quats.tolist(), euler_rad=eulers.tolist(),
                               source="turntable-encoders"))

    def batches(self, records: list[ImuRecord | EncoderRecord | BoardAttitudeRecord],
                t_host_ns: int | list[int]) -> list[tuple[str, Batch | Message]]:
        """The records as batches of at most ``MAX_BATCH`` samples each: imu (each followed
        by the magcal messages due in it), then encoder and reference (the encoders'
        attitude), then the source's own estimates ("board"). ``t_host_ns``: when the records
        were read (one time for all, or one per record)."""
        hosts = t_host_ns if isinstance(t_host_ns, list) else [t_host_ns] * len(records)
        by_kind: dict[type, list] = {ImuRecord: [], EncoderRecord: [], BoardAttitudeRecord: []}
        for r, t in zip(records, hosts, strict=True):
            by_kind[type(r)].append((r, t))
        imu, enc, board = by_kind.values()
        out: list[tuple[str, Batch | Message]] = []
        for i in range(0, len(imu), MAX_BATCH):
            part = imu[i:i + MAX_BATCH]
            batch, states = self._imu_batch([r for r, _ in part], [t for _, t in part])
            out.append(("imu", batch))
            out += [("magcal", m) for m in states]
        for i in range(0, len(enc), MAX_BATCH):
            part = enc[i:i + MAX_BATCH]
            e, r = self._encoder_batches([r for r, _ in part], [t for _, t in part])
            out += [("encoder", e), ("reference", r)]
        for i in range(0, len(board), MAX_BATCH):
            part = board[i:i + MAX_BATCH]
            out.append(("board", self._board_batch([r for r, _ in part], [t for _, t in part])))
        return out

    def magcal_message(self, t_device_ns: int, t_host_ns: int) -> MagCalibrationState:
        """The calibration's state now."""
        auto, cal = self.auto, self.mag_cal
        fields: dict = dict(mode="off", state="off")
        if auto is not None:
            cal = auto.calibration
            fields = dict(mode="auto", state="collecting" if cal is None else "applied",
                          coverage=min(1.0, auto.coverage), min_coverage=auto.s.min_coverage,
                          n_points=auto.n_points, fits=auto.fits, refusals=auto.refusals,
                          disturbed=auto.disturbed, last_refusal=auto.last_refusal)
            if auto.offset_sd is not None:
                fields["offset_sd_gauss"] = tuple(float(v) for v in auto.offset_sd)
        elif cal is not None:
            fields = dict(mode="file", state="applied")
        if cal is not None:
            fields.update(method=cal.method, applied_from_seq=self.applied_from_seq,
                          offset_gauss=tuple(float(v) for v in cal.offset_gauss),
                          matrix=tuple(tuple(float(v) for v in row) for row in cal.matrix),
                          field_gauss=cal.field_gauss,
                          rms_residual_gauss=cal.rms_residual_gauss)
            fields.setdefault("n_points", cal.n_points)
        msg = MagCalibrationState(rig=self.rig, seq=self._magcal_seq, t_device_ns=t_device_ns,
                                  t_host_ns=t_host_ns, **self._source, **fields)
        self._magcal_seq += 1
        return msg

    def _magcal_now(self, t_device_ns: int) -> bool:
        due = self._magcal_due or self._magcal_last_ns is None or \
            not 0 <= t_device_ns - self._magcal_last_ns < self.MAGCAL_PERIOD_NS
        if due:
            self._magcal_due = False
            self._magcal_last_ns = t_device_ns
        return due

    def convert(self, records: list[ImuRecord | EncoderRecord],
                t_host_ns: int) -> list[tuple[str, Message]]:
        """One message per sample, in record order (an encoder record gives its encoder
        sample, then its reference; an imu sample, the magcal message due at it; a board
        attitude, its estimate)."""
        samples: dict[str, list[Message]] = {}
        magcal: list[MagCalibrationState] = []
        for kind, batch in self.batches(records, t_host_ns):
            if kind == "magcal":
                magcal.append(batch)
            else:
                samples.setdefault(kind, []).extend(batch.samples())
        per_kind = {k: iter(v) for k, v in samples.items()}
        out: list[tuple[str, Message]] = []
        for rec in records:
            if isinstance(rec, ImuRecord):
                out.append(("imu", next(per_kind["imu"])))
                while magcal and magcal[0].t_device_ns == rec.t_device_ns:
                    out.append(("magcal", magcal.pop(0)))
            elif isinstance(rec, BoardAttitudeRecord):
                out.append(("board", next(per_kind["board"])))
            else:
                out += [(k, next(per_kind[k])) for k in ("encoder", "reference")]
        return out


#: Bytes taken from the port per read at most.
READ_LIMIT = 1 << 16


def _pending(port) -> bool:
    """Bytes waiting at the port now (a port that cannot say: none)."""
    try:
        return port.in_waiting > 0
    except Exception:  # noqa: BLE001 — a closed or odd port: publish what we have
        return False


class PortReader:
    """``read()`` → the bytes the port has now: waits up to the port's timeout for the first,
    then takes everything else that is there in the same call.

    A device or pty reports how much is waiting (``in_waiting``). pyserial's ``socket://``
    reports only 0 or 1, so after the first byte the rest is taken with a non-blocking read
    (timeout 0, pyserial's documented non-blocking mode) — one read per chunk instead of one
    per byte.
    """

    def __init__(self, port, url: str = "") -> None:
        self.port = port
        self.drain = url.startswith(("socket://", "tcp:"))
        self.reads = 0  #: calls that returned bytes

    def __call__(self, timeout: float | None = None) -> bytes:
        """``timeout``: wait at most this long for the first byte (default: the port's)."""
        port = self.port
        waiting = port.in_waiting
        if waiting > 0:
            data = port.read(min(waiting, READ_LIMIT))
        elif timeout is not None and timeout < port.timeout:
            saved = port.timeout
            port.timeout = timeout
            try:
                data = port.read(1)
            finally:
                port.timeout = saved
        else:
            data = port.read(1)
        if data and self.drain:
            timeout = port.timeout
            port.timeout = 0
            try:
                data += port.read(READ_LIMIT - len(data))
            finally:
                port.timeout = timeout
        if data:
            self.reads += 1
        return data


class IngestService(Service):
    """The loop (:class:`triax.flow.Service`, with a port's read loop instead of
    subscriptions). ``bus`` is a :class:`triax.bus.Bus` (or anything with ``publisher``)."""

    name = SERVICE
    ready_state = "connecting"

    def __init__(self, config: IngestConfig, bus,
                 opener: Callable[..., serial.SerialBase] | None = None) -> None:
        super().__init__(bus, config.rig, queue_samples=1,
                         health_period_s=config.health_period_s, logger=log)
        self.cfg = config
        self.bus = bus
        self.format = formats.module(config.input_format)
        self.decoder = self.format.decoder(config)
        self.bad_input = getattr(self.format, "BAD_INPUT", ())
        self.opener = opener or self._open
        self.core = IngestCore(config.rig, config.mag_cal, source=bus.source)
        self.pubs = {
            "imu": bus.publisher(ImuSample, keys.imu(config.rig)),
            "encoder": bus.publisher(EncoderSample, keys.encoder(config.rig)),
            "reference": bus.publisher(ReferenceAttitude, keys.reference(config.rig)),
            "magcal": bus.publisher(MagCalibrationState, keys.magcal(config.rig)),
        }
        self.counters = {"reconnects": 0, "open_failures": 0, "port_errors": 0,
                         "convert_errors": 0}
        self.published = {"imu": 0, "encoder": 0, "reference": 0, "magcal": 0}
        self.board_key = keys.attitude(config.rig, BOARD_VARIANT)
        self._last_byte_time = time.monotonic()
        self._at_last_report = (0, 0)  # bytes in, frames published: for the no-frames state

    def _open(self, url: str, baud: int, timeout: float):
        """The format's port (MAVLink's talks back), else a plain one (formats.transport)."""
        opener = getattr(self.format, "open", None)
        if opener is not None:
            return opener(url, baud, timeout, self.decoder)
        return open_port(url, baud, timeout)

    def _publisher(self, kind: str):
        """The kind's publisher; the board's estimates get theirs when the first comes (a
        source without its own attitude never announces one)."""
        pub = self.pubs.get(kind)
        if pub is None and kind == "board":
            pub = self.pubs["board"] = self.bus.publisher(AttitudeEstimate, self.board_key)
            self.published["board"] = 0
        return pub

    # ---- health --------------------------------------------------------------------------
    @property
    def last_error(self) -> str | None:
        return self.health.last_error

    def fields(self) -> HealthFields:
        dc = self.decoder.counters_dict()
        frames = self.published["imu"] + self.published["encoder"]
        state = self.state
        if state == "running":
            if time.monotonic() - self._last_byte_time > self.cfg.stall_after_s:
                state = "stalled"
            elif dc["bytes_in"] > self._at_last_report[0] and frames == self._at_last_report[1]:
                state = "no-frames"
        self._at_last_report = (dc["bytes_in"], frames)
        counters = {**dc, **self.counters, "published": sum(self.published.values()),
                    BAD_INPUT: sum(dc.get(k, 0) for k in self.bad_input),
                    **{f"published_{k}": v for k, v in self.published.items()},
                    **self._magcal_counters()}
        return HealthFields(state, counters, {SAMPLES: self.published["imu"], **self.published,
                                              "bytes": dc["bytes_in"]})

    def _magcal_counters(self) -> dict[str, int]:
        auto = self.core.auto
        if auto is None:
            return {"magcal_applied": int(self.core.mag_cal is not None)}
        return {"magcal_applied": int(auto.calibration is not None),
                "magcal_resumed": int(auto.resumed),
                "magcal_coverage_pct": int(100 * auto.coverage), "magcal_points": auto.n_points,
                "magcal_fits": auto.fits, "magcal_refusals": auto.refusals,
                "magcal_disturbed": auto.disturbed}

    def _sleep(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while not self.stop_event.is_set():
            left = end - time.monotonic()
            if left <= 0:
                return
            self.stop_event.wait(min(left, 0.05))
            self.health.tick()

    # ---- data ----------------------------------------------------------------------------
    def handle_bytes(self, data: bytes, t_host_ns: int | None = None) -> None:
        self._publish(self.decoder.feed(data), t_host_ns)

    def _publish(self, records, t_host_ns: int | list[int] | None = None) -> None:
        if not records:
            return
        t_host_ns = time.time_ns() if t_host_ns is None else t_host_ns
        try:
            batches = self.core.batches(records, t_host_ns)
        except Exception as exc:  # noqa: BLE001 — a record we cannot type is counted
            self.counters["convert_errors"] += 1
            self.health.error(f"could not convert records: {exc!r}", "convert")
            return
        for kind, batch in batches:  # one message per kind and read
            self._publisher(kind).put(batch)
            self.published[kind] += len(batch) if isinstance(batch, Batch) else 1

    def _read_loop(self, port) -> None:
        """Read and scan for frames; decode and publish what has been read as soon as the
        port has nothing more pending (adaptive batching: one sample's latency when the
        reader keeps up), and at the latest ``batch_s`` after the oldest unpublished frame
        was read (under load, batches grow up to that). Each sample's ``t_host_ns`` is when
        its last byte was read."""
        read = PortReader(port, self.cfg.port)
        window = self.cfg.batch_s
        frames: list = []
        hosts: list[int] = []
        oldest = 0.0  # when the oldest unpublished frame was read

        def publish() -> None:
            self._publish(self.decoder.records(frames, hosts), hosts)
            frames.clear()
            hosts.clear()

        try:
            while not self.stop_event.is_set():
                wait = None
                if frames:
                    wait = max(0.0, oldest + window - time.monotonic())
                data = read(wait)
                if data:
                    self._last_byte_time = time.monotonic()
                    t_host = time.time_ns()
                    got = self.decoder.scan(data)
                    if got and not frames:
                        oldest = self._last_byte_time
                    frames += got
                    hosts += [t_host] * len(got)
                if frames and (not _pending(port) or time.monotonic() - oldest >= window):
                    publish()
                self.health.tick()
            self._read_tail(read, frames, hosts)
        finally:
            publish()

    def _read_tail(self, read, frames: list, hosts: list[int]) -> None:
        """Stopped between a sample and the board's estimate of it: read on until the estimate
        has come (at most ``tail_s``; the rig decoder's ``estimate_due``), so the stream ends with
        every sample's pair."""
        deadline = time.monotonic() + self.cfg.tail_s
        while self.decoder.estimate_due and (
                left := deadline - time.monotonic()) > 0:
            data = read(left)
            if data:
                frames += (got := self.decoder.scan(data))
                hosts += [time.time_ns()] * len(got)

    def end_streams(self) -> None:
        """Say on every data key what was published (:class:`StreamEnd`), after the last
        sample (the magnetometer's calibration state is not a data stream: it has no end)."""
        for pub in self.pubs.values():
            if not pub.data:
                continue
            try:
                pub.end(self.cfg.rig)
            except Exception as exc:  # noqa: BLE001 — the bus is closing
                self.health.error(f"could not end {pub.key}: {exc!r}", "end")

    def loop(self) -> None:
        """Open the port, read, reconnect with backoff, until stopped."""
        backoff = self.cfg.backoff_min_s
        first = True
        while not self.stop_event.is_set():
            self.state = "connecting"
            try:
                port = self.opener(self.cfg.port, self.cfg.baud, self.cfg.read_timeout_s)
            except Exception as exc:  # noqa: BLE001 — any failure to open means: retry
                self.counters["open_failures"] += 1
                self.state = "disconnected"
                self.health.error(f"cannot open {self.cfg.port}: {exc}", "open")
                self.health.tick()
                self._sleep(backoff)
                backoff = min(backoff * 2, self.cfg.backoff_max_s)
                continue
            if not first:
                self.counters["reconnects"] += 1
            first = False
            log.info("ingest: reading %s", self.cfg.port)
            self.state = "running"
            self._last_byte_time = time.monotonic()
            backoff = self.cfg.backoff_min_s
            try:
                self._read_loop(port)
            except Exception as exc:  # noqa: BLE001 — port vanished or misbehaved
                self.counters["port_errors"] += 1
                self.state = "disconnected"
                self.health.error(f"port {self.cfg.port} failed: {exc}", "port")
            finally:
                with contextlib.suppress(Exception):
                    port.close()
                self._publish(self.decoder.reset_stream())
            self.health.report()
            self._sleep(backoff)

    def finish(self) -> None:
        self.end_streams()

