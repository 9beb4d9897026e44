"""The recorder: everything on ``triax/**`` into MCAP files (layout in :mod:`triax.recording`).

:class:`RecorderCore` is pure (key + payload + receive time → a validated message written to a
sink; counters; no bus). :class:`RotatingLog` is the sink: one
:class:`~triax.recording.LogWriter` at a
time in the output directory, a new file when the current one exceeds ``max_bytes`` or
``max_seconds``. :class:`RecorderService` is the loop: a raw subscription to ``triax/**`` (the
Zenoh callback writes under a lock — a slow disk slows the bus instead of losing samples), a
periodic chunk flush so a kill loses at most ``flush_s`` of data, rotation by duration, and
:class:`ServiceHealth` on ``triax/<rig>/health/recorder`` about once a second.

Health counters: ``received``, ``written`` (and ``written_<kind>`` per stream kind: imu,
encoder, reference, attitude, eval, health, unknown), ``invalid``, ``unknown_keys``,
``write_errors``, ``files``, ``bytes``, ``handler_errors``.

Nothing accepted is lost silently: payloads that fail validation count in ``invalid``, keys
without a known schema are recorded on a schema-less channel (``unknown_keys``), and a message
that could not be written counts in ``write_errors`` (with ``last_error``).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError
from triax.schemas import ServiceHealth, keys, schema_for_key
from triax.schemas.base import Message

from triax.recording import DEFAULT_CHUNK_SIZE, LogWriter

log = logging.getLogger("triax.recorder")
SERVICE = "recorder"
SUBSCRIPTION = f"{keys.PREFIX}/**"


@dataclass(frozen=True)
class RecorderConfig:
    out_dir: Path
    rig: str = "rig1"  #: the <rig> of the recorder's own health key
    prefix: str = "triax"
    max_bytes: int | None = None
    max_seconds: float | None = None
    chunk_size: int = DEFAULT_CHUNK_SIZE
    compression: str = "zstd"
    flush_s: float = 1.0
    health_period_s: float = 1.0
    derived: bool = True


class RotatingLog:
    """Files ``<prefix>_<start time>_<NNNN>.mcap`` in ``out_dir``, rotated by size/duration."""

    def __init__(self, out_dir, *, prefix: str = "triax", max_bytes: int | None = None,
                 max_seconds: float | None = None, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 compression: str = "zstd", derived: bool = True,
                 clock=time.monotonic) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.max_bytes = max_bytes
        self.max_seconds = max_seconds
        self.chunk_size = chunk_size
        self.compression = compression
        self.derived = derived
        self._clock = clock
        self._stamp = time.strftime("%Y%m%dT%H%M%S")
        self.files: list[Path] = []
        self.bytes_closed = 0
        self.writer: LogWriter | None = None
        self.closed = False
        self._opened_at = 0.0

    def _open(self) -> LogWriter:
        index = len(self.files)
        path = self.out_dir / f"{self.prefix}_{self._stamp}_{index:04d}.mcap"
        while path.exists():  # two recorders started in the same second
            self._stamp += "x"
            path = self.out_dir / f"{self.prefix}_{self._stamp}_{index:04d}.mcap"
        self.writer = LogWriter(path, chunk_size=self.chunk_size,
                                compression=self.compression, derived=self.derived,
                                metadata={"file_index": str(index),
                                          "started_ns": str(time.time_ns())})
        self.files.append(path)
        self._opened_at = self._clock()
        log.info("recording to %s", path)
        return self.writer

    def _current(self) -> LogWriter:
        if self.closed:
            raise RuntimeError("recording already finished")
        return self.writer if self.writer is not None else self._open()

    def write(self, key: str, message: Message, log_time_ns: int, data: bytes) -> None:
        self._current().write(key, message, log_time_ns, data)
        self._maybe_rotate()

    def write_unknown(self, key: str, payload: bytes, log_time_ns: int) -> None:
        self._current().write_unknown(key, payload, log_time_ns)
        self._maybe_rotate()

    def _maybe_rotate(self) -> None:
        w = self.writer
        if w is None:
            return
        too_big = self.max_bytes is not None and w.bytes_written >= self.max_bytes
        too_old = (self.max_seconds is not None
                   and self._clock() - self._opened_at >= self.max_seconds)
        if too_big or too_old:
            self.rotate()

    def rotate(self) -> None:
        """Finish the current file; the next message opens a new one."""
        if self.writer is not None:
            self.writer.close()
            self.bytes_closed += self.writer.bytes_written
            self.writer = None

    def tick(self) -> None:
        """Periodic: rotation by duration even when nothing arrives."""
        self._maybe_rotate()

    def flush_chunk(self) -> None:
        if self.writer is not None:
            self.writer.flush_chunk()

    @property
    def bytes_written(self) -> int:
        return self.bytes_closed + (self.writer.bytes_written if self.writer else 0)

    def close(self) -> None:
        self.rotate()
        self.closed = True


class RecorderCore:
    """Bus samples → validated messages on the sink. Counters for health."""

    def __init__(self, sink) -> None:
        self.sink = sink
        self.counters = {"received": 0, "written": 0, "invalid": 0, "unknown_keys": 0,
                         "write_errors": 0}
        self.by_key: dict[str, int] = {}
        self.last_error: str | None = None

    def handle(self, key: str, payload: bytes, t_receive_ns: int) -> bool:
        """Record one sample; True when it was written."""
        self.counters["received"] += 1
        schema = schema_for_key(key)
        try:
            if schema is None:
                self.counters["unknown_keys"] += 1
                self.sink.write_unknown(key, payload, t_receive_ns)
            else:
                try:
                    message = schema.model_validate_json(payload)
                except ValidationError as exc:
                    self.counters["invalid"] += 1
                    self.last_error = f"{key}: invalid {schema.SCHEMA_NAME}: " \
                        f"{str(exc).splitlines()[0]}"
                    return False
                self.sink.write(key, message, t_receive_ns, payload)
        except Exception as exc:  # noqa: BLE001 — a write failure is counted, never fatal
            self.counters["write_errors"] += 1
            self.last_error = f"{key}: write failed: {exc!r}"
            return False
        self.counters["written"] += 1
        kind = f"written_{keys.kind(key) or 'unknown'}"
        self.counters[kind] = self.counters.get(kind, 0) + 1
        self.by_key[key] = self.by_key.get(key, 0) + 1
        return True


class RecorderService:
    """The loop around :class:`RecorderCore`. ``bus`` is a :class:`triax.bus.Bus`."""

    def __init__(self, config: RecorderConfig, bus) -> None:
        self.cfg = config
        self.bus = bus
        self.log = RotatingLog(config.out_dir, prefix=config.prefix,
                               max_bytes=config.max_bytes, max_seconds=config.max_seconds,
                               chunk_size=config.chunk_size, compression=config.compression,
                               derived=config.derived)
        self.core = RecorderCore(self.log)
        self.lock = threading.Lock()
        self.stop_event = threading.Event()
        self.health_pub = bus.publisher(ServiceHealth, keys.health(config.rig, SERVICE),
                                        data=False)
        self.sub = None
        self.state = "starting"
        self._health_seq = 0
        self._t_start = time.monotonic()
        self._last_health = self._t_start
        self._last_written = 0
        self._last_error_logged: str | None = None

    def _on_sample(self, key: str, payload: bytes) -> None:
        t = time.time_ns()
        with self.lock:
            self.core.handle(key, payload, t)

    def health(self) -> ServiceHealth:
        now = time.monotonic()
        dt = now - self._last_health
        c = self.core.counters
        with self.lock:
            files = len(self.log.files)
            nbytes = self.log.bytes_written
        msg = ServiceHealth.stamped(
            rig=self.cfg.rig, seq=self._health_seq, service=SERVICE, state=self.state,
            started_s=self._t_start,
            rates_hz={"written": (c["written"] - self._last_written) / dt if dt > 0 else 0.0},
            counters={**c, "files": files, "bytes": nbytes,
                      "handler_errors": self.sub.handler_errors if self.sub else 0},
            last_error=self.core.last_error)
        self._health_seq += 1
        self._last_health = now
        self._last_written = c["written"]
        return msg

    def _publish_health(self) -> None:
        try:
            self.health_pub.put(self.health())
        except Exception as exc:  # noqa: BLE001 — health never stops recording
            log.warning("health publish failed: %r", exc)
        err = self.core.last_error
        if err and err != self._last_error_logged:
            log.warning("%s", err)
            self._last_error_logged = err

    def run(self) -> None:
        self.sub = self.bus.subscribe_raw(SUBSCRIPTION, self._on_sample)
        self.state = "running"
        last_flush = time.monotonic()
        try:
            while not self.stop_event.wait(0.05):
                now = time.monotonic()
                if now - last_flush >= self.cfg.flush_s:
                    with self.lock:
                        self.log.flush_chunk()
                        self.log.tick()
                    last_flush = now
                if now - self._last_health >= self.cfg.health_period_s:
                    self._publish_health()
        finally:
            self.sub.close()
            with self.lock:
                self.log.close()
            self.state = "stopped"
            self._publish_health()

    def stop(self) -> None:
        self.stop_event.set()
