"""The ingest service: serial bytes → typed messages on the bus.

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
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import serial
from triax.schemas import EncoderSample, ImuSample, MagCalibrationState, ReferenceAttitude, keys
from triax.schemas.base import Message
from triax.services.ingest.adis16405 import DEFAULT_SCALES, AdisScales
from triax.services.ingest.encoders import counts_to_rad, table_quat
from triax.services.ingest.magcal import AutoCalibrator, MagCalibration
from triax.services.ingest.protocol import EncoderRecord, ImuRecord, RigStreamDecoder
from triax.services.ingest.thesis_log import ThesisLogDecoder

from triax.conventions import quat_to_euler
from triax.health import SAMPLES, HealthFields, HealthReporter
from triax.sources import Source

log = logging.getLogger("triax.ingest")
SERVICE = "ingest"


@dataclass(frozen=True)
class IngestConfig:
    port: str
    baud: int = 115200
    rig: str = "rig1"
    input_format: str = "binary"  # or "thesis-text"
    scales: AdisScales = DEFAULT_SCALES
    mag_cal: MagCalibration | AutoCalibrator | None = None  #: a file's, self-calibrating, none
    text_rate_hz: float = 100.0
    backoff_min_s: float = 0.1
    backoff_max_s: float = 2.0
    health_period_s: float = 1.0
    read_timeout_s: float = 0.05
    stall_after_s: float = 1.0


class IngestCore:
    """Decoded records → (kind, message) with kind in {"imu", "encoder", "reference",
    "magcal"}. ``mag_cal``: a fixed calibration (a file's), an :class:`AutoCalibrator` (fed
    every raw field; its calibration applied from the sample it is accepted at), or None (the
    field raw). The calibration's state goes out as a MagCalibrationState when it changes and
    every :data:`MAGCAL_PERIOD_NS` of sensor time."""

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
        self.applied_from_seq: int | None = None if self.auto is not None or mag_cal is None \
            else 0

    def _mag(self, rec: ImuRecord) -> tuple[object, bool]:
        raw = rec.reading.mag_gauss
        auto = self.auto
        if auto is None:
            return (raw, False) if self.mag_cal is None else (self.mag_cal.apply(raw), True)
        if auto.add(raw, rec.t_device_ns):
            self.applied_from_seq = rec.seq
            self._magcal_due = True
            c = auto.calibration
            log.info("magnetometer calibrated from seq %d: offset %s G, field %.4f G, residual "
                     "%.2f mG (%d samples, %.0f %% of the sphere)", rec.seq,
                     np.round(c.offset_gauss, 4), c.field_gauss, c.rms_residual_gauss * 1e3,
                     c.n_points, 100 * auto.coverage)
        if auto.refusals != self._refusals_seen:
            self._refusals_seen = auto.refusals
            self._magcal_due = True
            log.info("magnetometer fit refused: %s", auto.last_refusal)
        return auto.apply(raw), auto.calibration is not None

    def imu_message(self, rec: ImuRecord, t_host_ns: int) -> ImuSample:
        r = rec.reading
        mag, calibrated = self._mag(rec)
        return ImuSample(
            rig=self.rig, seq=rec.seq, t_device_ns=rec.t_device_ns, t_host_ns=t_host_ns,
            **self._source, gyr_rad_s=tuple(float(v) for v in r.gyr_rad_s),
            acc_m_s2=tuple(float(v) for v in r.acc_m_s2),
            mag_gauss=tuple(float(v) for v in mag),
            temp_c=r.temp_c, supply_v=r.supply_v,
            aux_adc_v=0.0 if r.aux_adc_v is None else r.aux_adc_v,
            stale=r.stale, alarm=r.alarm, nd_mask=r.nd_mask, ea_mask=r.ea_mask,
            mag_calibrated=calibrated,
        )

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
        out: list[tuple[str, Message]] = []
        enc = [r for r in records if isinstance(r, EncoderRecord)]
        if enc:  # the attitude math, vectorised over the chunk
            angles = counts_to_rad(np.array([r.counts_unwrapped for r in enc]))
            quats = table_quat(angles)
            eulers = quat_to_euler(quats)
            enc_msgs = iter(zip(enc, angles, quats, eulers, strict=True))
        for rec in records:
            if isinstance(rec, ImuRecord):
                out.append(("imu", self.imu_message(rec, t_host_ns)))
                if self._magcal_now(rec.t_device_ns):
                    out.append(("magcal", self.magcal_message(rec.t_device_ns, t_host_ns)))
                continue
            _, a, q, e = next(enc_msgs)
            common = dict(rig=self.rig, seq=rec.seq, t_device_ns=rec.t_device_ns,
                          t_host_ns=t_host_ns, **self._source)
            out.append(("encoder", EncoderSample(
                **common, counts=rec.counts, counts_unwrapped=rec.counts_unwrapped,
                angles_rad=tuple(float(v) for v in a))))
            out.append(("reference", ReferenceAttitude(
                **common, quat_wxyz=tuple(float(v) for v in q),
                euler_rad=tuple(float(v) for v in e), source="turntable-encoders")))
        return out


class IngestService:
    """The loop. ``bus`` is a :class:`triax.bus.Bus` (or anything with ``publisher``)."""

    def __init__(self, config: IngestConfig, bus,
                 opener: Callable[..., serial.SerialBase] | None = None) -> None:
        self.cfg = config
        self.bus = bus
        self.opener = opener or (lambda url, baud, timeout: serial.serial_for_url(
            url, baudrate=baud, timeout=timeout))
        self.core = IngestCore(config.rig, config.mag_cal, source=bus.source)
        self.decoder = self._new_decoder()
        self.pubs = {
            "imu": bus.publisher(ImuSample, keys.imu(config.rig)),
            "encoder": bus.publisher(EncoderSample, keys.encoder(config.rig)),
            "reference": bus.publisher(ReferenceAttitude, keys.reference(config.rig)),
            "magcal": bus.publisher(MagCalibrationState, keys.magcal(config.rig)),
        }
        self.health = HealthReporter(bus, config.rig, SERVICE, self._health_fields,
                                     period_s=config.health_period_s, logger=log)
        self.stop_event = threading.Event()
        self.state = "starting"
        self.counters = {"reconnects": 0, "open_failures": 0, "port_errors": 0,
                         "convert_errors": 0}
        self.published = {"imu": 0, "encoder": 0, "reference": 0, "magcal": 0}
        self._last_byte_time = time.monotonic()
        self._at_last_report = (0, 0)  # bytes in, frames published: for the no-frames state

    def _new_decoder(self):
        if self.cfg.input_format == "thesis-text":
            return ThesisLogDecoder(self.cfg.text_rate_hz)
        if self.cfg.input_format != "binary":
            raise ValueError(f"unknown input format {self.cfg.input_format!r}")
        return RigStreamDecoder(self.cfg.scales)

    # ---- health --------------------------------------------------------------------------
    @property
    def last_error(self) -> str | None:
        return self.health.last_error

    def _health_fields(self) -> HealthFields:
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
                    **{f"published_{k}": v for k, v in self.published.items()},
                    **self._magcal_counters()}
        return HealthFields(state, counters, {SAMPLES: self.published["imu"], **self.published,
                                              "bytes": dc["bytes_in"]})

    def _magcal_counters(self) -> dict[str, int]:
        auto = self.core.auto
        if auto is None:
            return {"magcal_applied": int(self.core.mag_cal is not None)}
        return {"magcal_applied": int(auto.calibration is not None),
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

    def _publish(self, records, t_host_ns: int | None = None) -> None:
        if not records:
            return
        t_host_ns = time.time_ns() if t_host_ns is None else t_host_ns
        try:
            messages = self.core.convert(records, t_host_ns)
        except Exception as exc:  # noqa: BLE001 — a record we cannot type is counted
            self.counters["convert_errors"] += 1
            self.health.error(f"could not convert records: {exc!r}", "convert")
            return
        for kind, msg in messages:
            self.pubs[kind].put(msg)
            self.published[kind] += 1

    def _read_loop(self, port) -> None:
        while not self.stop_event.is_set():
            waiting = port.in_waiting
            data = port.read(waiting if waiting > 0 else 1)
            if data:
                self._last_byte_time = time.monotonic()
                self.handle_bytes(data)
            self.health.tick()

    def run(self) -> None:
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
        self.state = "stopped"
        self.health.report(final=True)

    def stop(self) -> None:
        self.stop_event.set()
