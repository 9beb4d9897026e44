"""The recorder: everything on ``triax/**`` into MCAP files (layout in :mod:`triax.recording`).

:class:`RecorderCore` is pure (key + payload + receive time → a validated message of the
recorded source written to a sink; counters; no bus). :class:`RotatingLog` is the sink: one
:class:`~triax.recording.LogWriter` at a time in the output directory, a new file when the
current one exceeds ``max_bytes`` or ``max_seconds``. :class:`RecorderService` is the loop: a raw
subscription to ``triax/**`` (the Zenoh callback writes under a lock — a slow disk slows the
bus instead of losing samples), a periodic chunk flush so a kill loses at most ``flush_s`` of
data, rotation by duration, and its health (:mod:`triax.health`) on
``triax/<rig>/health/recorder`` about once a second.

Health counters: ``received``, ``written`` (and ``written_<kind>`` per stream kind: imu,
encoder, reference, attitude, eval, health, unknown), ``invalid``, ``foreign``, ``unknown_keys``,
``write_errors``, ``lost``, ``after_stop``, ``files``, ``bytes``, ``handler_errors``.

Nothing accepted is lost silently: payloads that fail validation count in ``invalid``, messages
of another source (another run, a second producer on a key: :mod:`triax.sources`) are not
recorded and count in ``foreign``, keys without a known schema are recorded on a schema-less
channel (``unknown_keys``). A write that fails (disk full, file system read-only) ends the
recording: the file is cut back to its last complete chunk and closed with a footer, the
messages of the open chunk count in ``lost``, every message not written in ``write_errors``,
health says ``error`` and the service stops (``triax record`` exits 1 with a one-line summary).
Messages still arriving while the recorder stops count in ``after_stop`` — not errors.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from triax.schemas import MagCalibrationState, StreamEnd, keys, schema_for_key
from triax.schemas.base import MAX_PAYLOAD_BYTES
from triax.schemas.codec import Columns

from triax.bus import Receiver
from triax.flow import Service
from triax.health import SAMPLES, EndAcks, HealthFields
from triax.recording import DEFAULT_CHUNK_SIZE, LogWriter
from triax.recording.writer import MAX_CHUNKS_PER_FILE
from triax.sources import SourceGuard

log = logging.getLogger("triax.recorder")
SERVICE = "recorder"
SUBSCRIPTION = f"{keys.PREFIX}/**"
_MAX_KEYS = 4096  # keys (and key × session) the recorder keeps counts for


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
    queue_payloads: int = 16384  #: payloads queued at most (then the bus waits)


class RecordingFailed(RuntimeError):
    """The recording ended on a write error; the text says which file and why."""


class RecordingFinished(RuntimeError):
    """A write after :meth:`RotatingLog.close`."""


class RotatingLog:
    """Files ``<prefix>_<start time>_<NNNN>.mcap`` in ``out_dir``, rotated by size/duration.

    An ``OSError`` while writing ends the recording cleanly (:meth:`LogWriter.abort`): from
    then on every write raises :class:`RecordingFailed`, ``failure`` says why, ``lost`` counts
    the messages of the chunk that was given up.
    """

    def __init__(self, out_dir, *, prefix: str = "triax", max_bytes: int | None = None,
                 max_seconds: float | None = None, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 compression: str = "zstd", derived: bool = True,
                 clock=time.monotonic, max_chunks: int = MAX_CHUNKS_PER_FILE) -> None:
        self.out_dir = Path(out_dir)
        self.max_chunks = max_chunks  #: chunks per file at most (the writer's index memory)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.max_bytes = max_bytes
        self.max_seconds = max_seconds
        self.chunk_size = chunk_size
        self.compression = compression
        self.derived = derived
        self._clock = clock
        self.stamp = time.strftime("%Y%m%dT%H%M%S")
        self.files: list[Path] = []
        self.bytes_closed = 0
        self.messages_closed = 0  #: bus messages in the files already finished
        self.writer: LogWriter | None = None
        self.closed = False
        self.failure: str | None = None
        self.lost = 0
        self._opened_at = 0.0

    def _open(self) -> LogWriter:
        index = len(self.files)
        path = self.out_dir / f"{self.prefix}_{self.stamp}_{index:04d}.mcap"
        while path.exists():  # two recorders started in the same second
            self.stamp += "x"
            path = self.out_dir / f"{self.prefix}_{self.stamp}_{index:04d}.mcap"
        self.files.append(path)
        self.writer = LogWriter(path, chunk_size=self.chunk_size,
                                compression=self.compression, derived=self.derived,
                                metadata={"file_index": str(index),
                                          "started_ns": str(time.time_ns())})
        self._opened_at = self._clock()
        log.info("recording to %s", path)
        return self.writer

    def _guarded(self, work, *args) -> None:
        """Run a writing step; an OSError ends the recording cleanly."""
        if self.failure is not None:
            raise RecordingFailed(self.failure)
        if self.closed:
            raise RecordingFinished("recording already finished")
        try:
            work(*args)
        except OSError as exc:
            self._fail(exc)
            raise RecordingFailed(self.failure) from exc

    def _fail(self, exc: OSError) -> None:
        w = self.writer
        where = w.path if w is not None else (self.files[-1] if self.files else self.out_dir)
        self.failure = f"write failed: {exc.strerror or exc} ({where})"
        if w is not None:
            ended = w.abort()
            self.bytes_closed += w.bytes_written
            self.messages_closed += w.messages_on_disk
            self.lost += w.messages - w.messages_on_disk
            self.writer = None
            log.warning("%s; the file ends at its last complete chunk%s", self.failure,
                        " (with a footer)" if ended else " (no room for a footer)")

    def _current(self) -> LogWriter:
        return self.writer if self.writer is not None else self._open()

    def write(self, key: str, message, log_time_ns: int, data: bytes) -> None:
        self._guarded(self._write, key, message, log_time_ns, data)

    def _write(self, key: str, message, log_time_ns: int, data: bytes) -> None:
        self._current().write(key, message, log_time_ns, data)
        self._maybe_rotate()

    def write_unknown(self, key: str, payload: bytes, log_time_ns: int) -> None:
        self._guarded(self._write_unknown, key, payload, log_time_ns)

    def _write_unknown(self, key: str, payload: bytes, log_time_ns: int) -> None:
        self._current().write_unknown(key, payload, log_time_ns)
        self._maybe_rotate()

    def _maybe_rotate(self) -> None:
        w = self.writer
        if w is None:
            return
        too_big = (self.max_bytes is not None and w.bytes_written >= self.max_bytes) or \
            w.chunks >= self.max_chunks
        too_old = (self.max_seconds is not None
                   and self._clock() - self._opened_at >= self.max_seconds)
        if too_big or too_old:
            self._rotate()

    def _rotate(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.bytes_closed += self.writer.bytes_written
            self.messages_closed += self.writer.messages_on_disk
            self.writer = None

    def rotate(self) -> None:
        """Finish the current file; the next message opens a new one."""
        self._guarded(self._rotate)

    def tick(self) -> None:
        """Periodic: close the open chunk (bounded loss on a kill when messages trickle in)
        and rotate by duration even when nothing arrives."""
        self._guarded(self._tick)

    def _tick(self) -> None:
        if self.writer is not None:
            self.writer.flush_chunk()
        self._maybe_rotate()

    @property
    def bytes_written(self) -> int:
        return self.bytes_closed + (self.writer.bytes_written if self.writer else 0)

    @property
    def messages_on_disk(self) -> int:
        return self.messages_closed + (self.writer.messages_on_disk if self.writer else 0)

    def close(self) -> None:
        """Finish the current file (after a failure there is nothing left to finish)."""
        if self.closed:
            return
        if self.failure is None:
            try:
                self._rotate()
            except OSError as exc:
                self._fail(exc)
        self.closed = True


class RecorderCore:
    """Bus samples → messages of the recorded source on the sink. Counters for health.
    ``guard``: which source to record per key (default: a guard outside any run).

    Every payload goes through the bus's one receive path (:class:`triax.bus.Receiver`: the
    size, the wire codec's checks of a batch or the schema's of a JSON message, the names,
    the source guard) and is written as the bytes that arrived.
    """

    def __init__(self, sink, guard: SourceGuard | None = None, on_calibration=None) -> None:
        self.sink = sink
        self.receiver = Receiver(guard or SourceGuard(), name=SERVICE)
        self.guard = self.receiver.guard
        #: called with each MagCalibrationState written (the service saves fitted ones)
        self.on_calibration = on_calibration
        self.counters = {"received": 0, "written": 0, "invalid": 0, "unknown_keys": 0,
                         "write_errors": 0, "after_stop": 0, "ends": 0}
        self.by_key: dict[str, int] = {}  #: samples written per key
        self.taken: dict[tuple[str, str], int] = {}  #: samples written per (key, session)
        self.acks = EndAcks()
        self.acks.watch(self)
        self.ack_pending = False  #: a stream end was recorded: report health now
        self.last_error: str | None = None

    @property
    def failed(self) -> bool:
        return getattr(self.sink, "failure", None) is not None

    def handle(self, key: str, payload: bytes, t_receive_ns: int,
               encoding: str | None = None) -> bool:
        """Record one payload (``encoding``, the sender's claim, is not needed: the payload
        says what it is); True when it was written."""
        self.counters["received"] += 1
        if getattr(self.sink, "closed", False) and not self.failed:
            self.counters["after_stop"] += 1
            return False
        schema = schema_for_key(key)
        try:
            if schema is None:
                if len(payload) > MAX_PAYLOAD_BYTES:
                    return self._invalid(key, f"payload of {len(payload)} bytes > "
                                         f"{MAX_PAYLOAD_BYTES}")
                self.counters["unknown_keys"] += 1
                self.sink.write_unknown(key, payload, t_receive_ns)
                self._count(key, "", 1)
                return True
            invalid = self.receiver.invalid
            message = self.receiver.receive(key, payload, schema)
            if message is None:
                if self.receiver.invalid != invalid:
                    return self._invalid(key, self.receiver.last_invalid or "invalid")
                return False  # foreign (the guard counted it)
            self.sink.write(key, message, t_receive_ns, payload)
        except Exception as exc:  # noqa: BLE001 — a write failure is counted, never fatal
            self.counters["write_errors"] += 1
            self.last_error = str(exc) if isinstance(exc, RecordingFailed) else \
                f"{key}: write failed: {exc!r}"
            return False
        if isinstance(message, StreamEnd):
            self.counters["ends"] += 1
            self.acks.done(key, message, self.taken.get((key, message.session_id), 0))
            self.ack_pending = True
            return True
        if self.on_calibration is not None and isinstance(message, MagCalibrationState):
            self.on_calibration(message)
        self._count(key, message.session_id, len(message) if isinstance(message, Columns)
                    else 1)
        return True

    def _count(self, key: str, session_id: str, n: int) -> None:
        self.counters["written"] += n
        kind = f"written_{keys.kind(key) or 'unknown'}"
        self.counters[kind] = self.counters.get(kind, 0) + n
        if key in self.by_key or len(self.by_key) < _MAX_KEYS:
            self.by_key[key] = self.by_key.get(key, 0) + n
        src = (key, session_id)
        if src in self.taken or len(self.taken) < _MAX_KEYS:
            self.taken[src] = self.taken.get(src, 0) + n

    def _invalid(self, key: str, why: str) -> bool:
        self.counters["invalid"] += 1
        self.last_error = why if why.startswith(key) else f"{key}: {why}"
        return False


class RecorderService(Service):
    """The loop around :class:`RecorderCore` (:class:`triax.flow.Service`): a raw
    subscription to ``triax/**`` into the bounded queue (a slow disk makes the bus wait),
    drained in runs into the file. ``bus`` is a :class:`triax.bus.Bus`."""

    name = SERVICE
    batch_samples = 512  #: payloads written in one go at most

    def __init__(self, config: RecorderConfig, bus) -> None:
        super().__init__(bus, config.rig, queue_samples=config.queue_payloads,
                         health_period_s=config.health_period_s, logger=log)
        self.cfg = config
        self.log = RotatingLog(config.out_dir, prefix=config.prefix,
                               max_bytes=config.max_bytes, max_seconds=config.max_seconds,
                               chunk_size=config.chunk_size, compression=config.compression,
                               derived=config.derived)
        self.core = RecorderCore(self.log, bus.guard(), self._save_calibration)
        self._saved_fits: dict[str, int] = {}
        self.calibration_files: list[Path] = []
        self.lock = threading.Lock()
        self.health.watch(self.core.guard)
        self.sub = None
        self._last_flush = time.monotonic()

    def setup(self) -> None:
        self.sub = self.subscribe_raw(SUBSCRIPTION)

    def process(self, items: list) -> None:
        with self.lock:
            handle = self.core.handle
            for t, key, payload in items:
                handle(key, payload, t)

    def _save_calibration(self, msg: MagCalibrationState) -> None:
        """A self-fitted magnetometer calibration, saved beside the recording (the file
        ``triax ingest --mag-cal FILE`` and ``triax up --mag-cal FILE`` take), each time ingest
        accepts a better one."""
        content = msg.file()
        if msg.mode != "auto" or content is None or self._saved_fits.get(msg.rig) == msg.fits:
            return
        content["run_id"] = msg.run_id  # a restarted ingest of this run resumes from it
        path = self.log.out_dir / f"{self.log.prefix}_{self.log.stamp}_magcal_{msg.rig}.json"
        tmp = path.with_suffix(".json.tmp")
        try:
            tmp.write_text(json.dumps(content, indent=2) + "\n")
            tmp.replace(path)
        except OSError as exc:
            self.core.counters["write_errors"] += 1
            self.core.last_error = f"{path}: cannot save the magnetometer calibration: {exc}"
            return
        self._saved_fits[msg.rig] = msg.fits
        if path not in self.calibration_files:
            self.calibration_files.append(path)
        log.info("magnetometer calibration (fit %d) saved to %s", msg.fits, path)

    def fields(self) -> HealthFields:
        with self.lock:
            c = dict(self.core.counters)
            files = len(self.log.files)
            nbytes = self.log.bytes_written
            lost = self.log.lost
            err = self.core.last_error
        if err is not None and err != self.health.last_error:
            # logged once per key; a failure was logged where it happened
            self.health.error(err, err.split(":", 1)[0], log=not self.core.failed)
        sub = self.sub
        if sub is not None:
            c["invalid"] += sub.too_large  # refused by the subscription before any copy
        with self.lock:
            acks = self.core.acks.counters()
        c.pop("after_stop", None)
        c["after_stop"] = self.core.counters["after_stop"] + self.queue.after_close
        return HealthFields(
            "error" if self.core.failed else self.state,
            {**c, "lost": lost, "files": files, "bytes": nbytes,
             "handler_errors": sub.handler_errors if sub else 0, **acks},
            {SAMPLES: c["written"], "written": c["written"]})

    def periodic(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.cfg.flush_s:
            with self.lock:
                try:
                    self.log.tick()
                except RecordingFailed as exc:
                    self.core.last_error = str(exc)
            self._last_flush = now
        if self.core.ack_pending:  # a stream end is on disk: say so at once
            self.core.ack_pending = False
            self.health.report(reliable=True)

    def loop(self) -> None:
        while not self.stop_event.is_set():
            self.drain(self.tick_s)
            self._guarded(self.periodic)
            if self.core.failed:
                break  # the recording ended on a write error: report it and stop
            self.health.tick()

    def finish(self) -> None:
        with self.lock:
            self.log.close()
            if self.log.failure is not None:
                self.core.last_error = self.log.failure
        if self.core.failed:
            self.state = "error"

    def summary(self) -> str:
        """One line: what is on disk, and what went wrong."""
        c = self.core.counters
        with self.lock:
            kept, files, lost = self.log.messages_on_disk, len(self.log.files), self.log.lost
            failure = self.log.failure
        invalid = c["invalid"] + (self.sub.too_large if self.sub else 0)
        text = (f"{kept} messages in {files} file(s); invalid {invalid}, "
                f"foreign {self.core.guard.foreign}, write errors {c['write_errors']}")
        if failure is not None:
            text = (f"{failure}; recording stopped, the file closed at its last complete "
                    f"chunk: {text}, lost {lost} (the open chunk)")
        return text
