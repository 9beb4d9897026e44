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
from triax.schemas import EncoderSample, ImuSample, ReferenceAttitude, keys
from triax.schemas.base import Message
from triax.services.ingest.adis16405 import DEFAULT_SCALES, AdisScales
from triax.services.ingest.encoders import counts_to_rad, table_quat
from triax.services.ingest.magcal import MagCalibration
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
    mag_cal: MagCalibration | None = None
    text_rate_hz: float = 100.0
    backoff_min_s: float = 0.1
    backoff_max_s: float = 2.0
    health_period_s: float = 1.0
    read_timeout_s: float = 0.05
    stall_after_s: float = 1.0


class IngestCore:
    """Decoded records → (kind, message) with kind in {"imu", "encoder", "reference"}."""

    def __init__(self, rig: str, mag_cal: MagCalibration | None = None,
                 source: Source | None = None) -> None:
        self.rig = rig
        self.mag_cal = mag_cal
        self._source = (source or Source()).fields  # stamped on every message

    def imu_message(self, rec: ImuRecord, t_host_ns: int) -> ImuSample:
        r = rec.reading
        mag = r.mag_gauss if self.mag_cal is None else self.mag_cal.apply(r.mag_gauss)
        return ImuSample(
            rig=self.rig, seq=rec.seq, t_device_ns=rec.t_device_ns, t_host_ns=t_host_ns,
            **self._source, gyr_rad_s=tuple(float(v) for v in r.gyr_rad_s),
            acc_m_s2=tuple(float(v) for v in r.acc_m_s2),
            mag_gauss=tuple(float(v) for v in mag),
            temp_c=r.temp_c, supply_v=r.supply_v,
            aux_adc_v=0.0 if r.aux_adc_v is None else r.aux_adc_v,
            stale=r.stale, alarm=r.alarm, nd_mask=r.nd_mask, ea_mask=r.ea_mask,
            mag_calibrated=self.mag_cal is not None,
        )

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
        }
        self.health = HealthReporter(bus, config.rig, SERVICE, self._health_fields,
                                     period_s=config.health_period_s, logger=log)
        self.stop_event = threading.Event()
        self.state = "starting"
        self.counters = {"reconnects": 0, "open_failures": 0, "port_errors": 0,
                         "convert_errors": 0}
        self.published = {"imu": 0, "encoder": 0, "reference": 0}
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
                    **{f"published_{k}": v for k, v in self.published.items()}}
        return HealthFields(state, counters, {SAMPLES: self.published["imu"], **self.published,
                                              "bytes": dc["bytes_in"]})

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
