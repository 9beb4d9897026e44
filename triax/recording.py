"""MCAP recordings: the one place that writes and reads them (record, import, replay, inspect,
report, and any service that needs a file).

Layout of a triax MCAP file (docs/recording.md):

- one channel per bus key (``triax/<rig>/imu`` …), message encoding ``json`` (the exact bytes
  that were on the bus), schema encoding ``jsonschema`` with the model's JSON Schema, schema name
  = ``SCHEMA_NAME`` (``triax.ImuSample`` …); channel metadata ``{"key": KEY}``;
- log time = host receive time, publish time = the message's ``t_host_ns``, MCAP sequence = the
  message's ``seq`` (mod 2³²);
- derived channels for Foxglove/Lichtblick (channel metadata ``{"derived_from": KEY}``):
  ``/tf/<rig>/<variant>`` and ``/tf/<rig>/reference`` (``foxglove.FrameTransform``, parent
  ``ned``, child ``imu_<variant>`` / ``imu_reference``), ``/tf/static`` (``world`` → ``ned``,
  so a z-up ``world`` display frame shows NED correctly), and ``/euler_deg/<rig>/<variant>`` /
  ``/euler_deg/<rig>/reference`` (``triax.EulerDeg``: roll/pitch/yaw in degrees).

Writing fails cleanly: when the disk is full or turns read-only, :meth:`LogWriter.abort` cuts
the file back to its last complete record and ends it with a footer (no summary), so it stays a
valid MCAP file holding every completed chunk; ``messages_on_disk`` says how many bus messages
that is.

Reading never needs the summary section: :class:`LogReader` streams records from the start and
stops at the first unreadable byte, so a file cut short by a kill yields every message of its
complete chunks (``truncated`` tells).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.records import Channel, Chunk, DataEnd, Footer, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from triax import __version__
from triax.conventions import Q_ENU_FROM_NED
from triax.schemas import ALL_SCHEMAS, AttitudeEstimate, ReferenceAttitude
from triax.schemas.base import Message

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
#: A modest chunk: a kill loses at most this much (plus what arrived since the last flush).
DEFAULT_CHUNK_SIZE = 64 * 1024
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}
#: How often (log time) the static world → ned transform is repeated.
STATIC_TF_PERIOD_NS = 1_000_000_000

PARENT_FRAME = "ned"
WORLD_FRAME = "world"
TF_STATIC_TOPIC = "/tf/static"

#: foxglove.FrameTransform, the official JSON Schema shape (foxglove-sdk
#: schemas/jsonschema/FrameTransform.json).
FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space. The transform defines "
    "the position and orientation of a child frame within a parent frame.",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
            "description": "Timestamp of transform",
        },
        "parent_frame_id": {"type": "string", "description": "Name of the parent frame"},
        "child_frame_id": {"type": "string", "description": "Name of the child frame"},
        "translation": {
            "title": "foxglove.Vector3",
            "description": "Translation component of the transform, representing the position "
            "of the child frame's origin in the parent frame.",
            "type": "object",
            "properties": {
                "x": {"type": "number", "description": "x coordinate length"},
                "y": {"type": "number", "description": "y coordinate length"},
                "z": {"type": "number", "description": "z coordinate length"},
            },
            "required": ["x", "y", "z"],
        },
        "rotation": {
            "title": "foxglove.Quaternion",
            "description": "Rotation component of the transform, representing the orientation "
            "of the child frame in the parent frame",
            "type": "object",
            "properties": {
                "x": {"type": "number", "description": "x value"},
                "y": {"type": "number", "description": "y value"},
                "z": {"type": "number", "description": "z value"},
                "w": {"type": "number", "description": "w value"},
            },
            "required": ["x", "y", "z", "w"],
        },
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}

#: Euler angles in degrees beside each attitude/reference stream (plots without a transform).
EULER_DEG_SCHEMA: dict[str, Any] = {
    "title": "triax.EulerDeg",
    "description": "Z-Y-X Euler angles of a body→NED attitude, degrees (derived by the "
    "recorder from euler_rad).",
    "type": "object",
    "properties": {
        "timestamp": FRAME_TRANSFORM_SCHEMA["properties"]["timestamp"],
        "seq": {"type": "integer", "minimum": 0, "description": "seq of the source message"},
        "roll_deg": {"type": "number"},
        "pitch_deg": {"type": "number"},
        "yaw_deg": {"type": "number"},
    },
    "required": ["timestamp", "seq", "roll_deg", "pitch_deg", "yaw_deg"],
}


def _stamp(ns: int) -> dict[str, int]:
    ns = max(0, int(ns))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def frame_transform(log_time_ns: int, parent: str, child: str, quat_wxyz) -> dict[str, Any]:
    """A foxglove.FrameTransform: the child frame's orientation in the parent frame."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    return {"timestamp": _stamp(log_time_ns), "parent_frame_id": parent,
            "child_frame_id": child, "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
            "rotation": {"x": x, "y": y, "z": z, "w": w}}


def child_frame(message: Message) -> str:
    """``imu_<variant>`` for an estimate, ``imu_reference`` for the reference."""
    if isinstance(message, AttitudeEstimate):
        return f"imu_{message.variant}"
    return "imu_reference"


class _DirectFile:
    """An unbuffered file for the MCAP writer: every record it writes reaches the OS at once,
    so a killed recorder leaves every completed chunk on disk.

    The writer hands over whole records in each :meth:`write`; ``count`` is the end of the last
    one written completely, the place to cut back to when a write fails half-way."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "wb", buffering=0)  # noqa: SIM115 — closed by LogWriter.close
        self.count = 0

    def write(self, data) -> int:
        view = memoryview(data)
        total = len(view)
        while view:
            n = self._f.write(view)
            view = view[n:]
        self.count += total
        return total

    def cut(self) -> None:
        """Drop whatever a failed write left after the last complete record."""
        os.ftruncate(self._f.fileno(), self.count)
        self._f.seek(self.count)

    def tell(self) -> int:
        return self.count

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._f.close()


@dataclass
class _ChannelInfo:
    id: int
    count: int = 0


class LogWriter:
    """One MCAP file: bus messages on their key's channel, plus the derived Foxglove channels.

    Not thread-safe (the recorder holds a lock around it).
    """

    def __init__(self, path, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 compression: str = "zstd", derived: bool = True,
                 metadata: dict[str, str] | None = None) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {sorted(COMPRESSIONS)}")
        self.path = Path(path)
        self.derived = derived
        self._file = _DirectFile(self.path)
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=COMPRESSIONS[compression])
        self._writer.start(profile="", library=f"triax {__version__}")
        if metadata:
            self._writer.add_metadata("triax", {k: str(v) for k, v in metadata.items()})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, _ChannelInfo] = {}
        self.messages = 0  #: bus messages written
        self.messages_on_disk = 0  #: of those, the ones in completed chunks
        self.derived_messages = 0
        self.first_log_ns: int | None = None
        self.last_log_ns: int | None = None
        self._last_static_ns: int | None = None
        self._closed = False
        self.aborted = False

    # ---- registry ---------------------------------------------------------------------------
    def _schema_id(self, name: str, schema: dict[str, Any] | None) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            data = json.dumps(schema, sort_keys=True).encode() if schema is not None else b""
            sid = self._writer.register_schema(name, SCHEMA_ENCODING if data else "", data)
            self._schemas[name] = sid
        return sid

    def _channel(self, topic: str, schema_name: str | None, schema: dict[str, Any] | None,
                 metadata: dict[str, str]) -> _ChannelInfo:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schema_id(schema_name, schema) if schema_name else 0
            cid = self._writer.register_channel(topic, MESSAGE_ENCODING, sid, metadata)
            ch = self._channels[topic] = _ChannelInfo(cid)
        return ch

    @property
    def topics(self) -> dict[str, int]:
        """Messages written per topic."""
        return {t: c.count for t, c in self._channels.items()}

    @property
    def bytes_written(self) -> int:
        """Bytes on disk so far (completed chunks; the open chunk is not counted)."""
        return self._file.count

    # ---- writing ----------------------------------------------------------------------------
    def _add(self, ch: _ChannelInfo, log_time_ns: int, data: bytes, publish_time_ns: int,
             sequence: int) -> None:
        self._writer.add_message(ch.id, log_time=max(0, int(log_time_ns)), data=data,
                                 publish_time=max(0, int(publish_time_ns)),
                                 sequence=int(sequence) & 0xFFFFFFFF)
        ch.count += 1
        if self.first_log_ns is None:
            self.first_log_ns = log_time_ns
        self.last_log_ns = log_time_ns

    def write(self, key: str, message: Message, log_time_ns: int,
              data: bytes | None = None) -> None:
        """A bus message on channel ``key``; ``data`` = its bus bytes (default: its JSON)."""
        before = self._file.count
        ch = self._channels.get(key)
        if ch is None:
            schema = type(message)
            ch = self._channel(key, schema.SCHEMA_NAME, schema.json_schema(), {"key": key})
        self._add(ch, log_time_ns, message.to_json() if data is None else data,
                  message.t_host_ns, message.seq)
        self.messages += 1
        if self.derived and isinstance(message, (AttitudeEstimate, ReferenceAttitude)):
            self._write_derived(key, message, log_time_ns)
        self._note_flushed(before)

    def _note_flushed(self, before: int) -> None:
        """A chunk was written during the last call: every message so far is on disk."""
        if self._file.count != before:
            self.messages_on_disk = self.messages

    def write_unknown(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """A payload on a key with no known schema: kept, on a schema-less channel."""
        before = self._file.count
        ch = self._channel(key, None, None, {"key": key, "schema": "unknown"})
        self._add(ch, log_time_ns, payload, log_time_ns, ch.count)
        self.messages += 1
        self._note_flushed(before)

    def _write_derived(self, key: str, msg: AttitudeEstimate | ReferenceAttitude,
                       log_time_ns: int) -> None:
        if self._last_static_ns is None or log_time_ns - self._last_static_ns >= \
                STATIC_TF_PERIOD_NS:
            ch = self._channel(TF_STATIC_TOPIC, "foxglove.FrameTransform",
                               FRAME_TRANSFORM_SCHEMA, {"derived_from": "static"})
            tf = frame_transform(log_time_ns, WORLD_FRAME, PARENT_FRAME, Q_ENU_FROM_NED)
            self._add(ch, log_time_ns, json.dumps(tf).encode(), log_time_ns, ch.count)
            self.derived_messages += 1
            self._last_static_ns = log_time_ns
        name = msg.variant if isinstance(msg, AttitudeEstimate) else "reference"
        meta = {"derived_from": key}
        ch = self._channel(f"/tf/{msg.rig}/{name}", "foxglove.FrameTransform",
                           FRAME_TRANSFORM_SCHEMA, meta)
        tf = frame_transform(log_time_ns, PARENT_FRAME, child_frame(msg), msg.quat_wxyz)
        self._add(ch, log_time_ns, json.dumps(tf).encode(), msg.t_host_ns, msg.seq)
        ch = self._channel(f"/euler_deg/{msg.rig}/{name}", EULER_DEG_SCHEMA["title"],
                           EULER_DEG_SCHEMA, meta)
        r, p, y = (math.degrees(v) for v in msg.euler_rad)
        deg = {"timestamp": _stamp(log_time_ns), "seq": msg.seq, "roll_deg": r,
               "pitch_deg": p, "yaw_deg": y}
        self._add(ch, log_time_ns, json.dumps(deg).encode(), msg.t_host_ns, msg.seq)
        self.derived_messages += 2

    def flush_chunk(self) -> None:
        """Close the open chunk now (bounded loss on a kill when messages trickle in)."""
        finalize = getattr(self._writer, "_Writer__finalize_chunk", None)
        if finalize is not None:
            finalize()
            self.messages_on_disk = self.messages

    def close(self) -> None:
        """Finish the file: last chunk, summary, footer."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self.messages_on_disk = self.messages
        finally:
            self._file.close()

    def abort(self) -> bool:
        """After a failed write: end the file at its last complete record with a footer (no
        summary), giving up the open chunk. True when the footer fitted; if even that fails
        the file ends at the last complete record, which :class:`LogReader` reads as
        truncated. Never raises."""
        if self._closed:
            return False
        self._closed = self.aborted = True
        ended = False
        try:
            self._file.cut()
            builder = RecordBuilder()
            DataEnd(data_section_crc=0).write(builder)  # 0: no CRC (the open chunk is gone)
            Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
            self._file.write(builder.end() + MCAP0_MAGIC)
            ended = True
        except OSError:
            with contextlib.suppress(OSError):
                self._file.cut()
        finally:
            with contextlib.suppress(OSError):
                self._file.close()
        return ended

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def writable_dir_error(path) -> str | None:
    """Why recordings cannot be written to directory ``path`` (created if missing), or None:
    a real write is tried, so a read-only or full file system shows here, before recording."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path) as f:
            f.write(b"\0" * 4096)
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        return f"cannot write to {path}: {exc.strerror or exc}"
    return None


# ---- reading --------------------------------------------------------------------------------
@dataclass(frozen=True)
class LogRecord:
    topic: str
    schema_name: str  #: "" for a channel without schema
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    channel_metadata: dict[str, str] = field(default_factory=dict)

    @property
    def is_bus(self) -> bool:
        """A bus message (not a derived Foxglove channel)."""
        return "derived_from" not in self.channel_metadata

    def decode(self) -> Message:
        """The triax message (raises KeyError for a non-triax schema)."""
        return ALL_SCHEMAS[self.schema_name].model_validate_json(self.data)


class LogReader:
    """Streams the messages of one MCAP file in file order, tolerating a cut-off end.

    After iterating: ``finalized`` (the footer was read), ``truncated`` (the file ended or broke
    before its footer), ``error`` (what stopped the reading, if anything), ``chunks`` (complete
    chunks read).
    """

    def __init__(self, path) -> None:
        self.path = Path(path)
        self.finalized = False
        self.truncated = False
        self.error: str | None = None
        self.chunks = 0
        self.size = os.path.getsize(self.path)

    def __iter__(self) -> Iterator[LogRecord]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        with open(self.path, "rb") as f:
            reader = StreamReader(f, emit_chunks=True, record_size_limit=1 << 30)
            records = reader.records
            while True:
                try:
                    record = next(records)
                    if isinstance(record, Chunk):
                        inner = breakup_chunk(record)
                        self.chunks += 1
                    else:
                        inner = [record]
                except StopIteration:
                    break
                except Exception as exc:  # noqa: BLE001 — a cut-off or corrupt end
                    self.truncated = True
                    self.error = f"{type(exc).__name__}: {exc}" if str(exc) else \
                        type(exc).__name__
                    break
                for rec in inner:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, McapMessage):
                        ch = channels.get(rec.channel_id)
                        if ch is None:
                            continue
                        sch = schemas.get(ch.schema_id)
                        yield LogRecord(ch.topic, sch.name if sch else "", rec.log_time,
                                        rec.publish_time, rec.sequence, rec.data,
                                        dict(ch.metadata))
                    elif isinstance(rec, Footer):
                        self.finalized = True
                    elif isinstance(rec, DataEnd):
                        pass
        if not self.finalized and not self.truncated:
            self.truncated = True
            self.error = self.error or "no footer"

    def read_all(self) -> list[LogRecord]:
        return list(self)


def read_log(path) -> tuple[list[LogRecord], LogReader]:
    """Every readable message of a file, and the reader (for ``truncated`` etc.)."""
    reader = LogReader(path)
    return reader.read_all(), reader

