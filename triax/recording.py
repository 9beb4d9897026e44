"""MCAP recordings: the one place that writes and reads them (record, import, replay, inspect,
report, and any service that needs a file).

Layout of a triax MCAP file (docs/recording.md):

- one channel per bus key (``triax/<rig>/imu`` …), message encoding ``json`` (the exact bytes
  that were on the bus), schema encoding ``jsonschema`` with the model's JSON Schema, schema name
  = ``SCHEMA_NAME`` (``triax.ImuSample`` …); channel metadata ``{"key": KEY}``;
- log time = host receive time, publish time = the message's ``t_host_ns``, MCAP sequence = the
  message's ``seq`` (mod 2³²);
- derived channels for Foxglove/Lichtblick (channel metadata ``{"derived_from": KEY}``), the
  same that ``triax foxglove`` streams live (:mod:`triax.derived`): ``/tf/<rig>/<variant>``,
  ``/tf/<rig>/reference`` and ``/tf/static`` (the SDK's ``foxglove.FrameTransform``, protobuf),
  ``/euler_deg/…``, ``/euler_err_deg/…`` (``triax.EulerDeg``) and ``/rms/<rig>``
  (``triax.RmsTable``).

Writing fails cleanly: when the disk is full or turns read-only, :meth:`LogWriter.abort` cuts
the file back to its last complete record and ends it with a footer (no summary), so it stays a
valid MCAP file holding every completed chunk; ``messages_on_disk`` says how many bus messages
that is.

Reading checks what the file lets it check: :class:`LogReader` streams records from the start,
verifies every chunk's CRC (and the data section's, and the summary's), skips a damaged chunk
or record and lists it in ``defects`` (never silently), and goes on at the next good chunk. A
file cut short by a kill yields every message of its complete chunks (``truncated`` tells); the
summary section, when the file has a valid one, only helps (channels whose definition was in a
damaged chunk, the chunk offsets to resume at, the message count to tell what was lost). A file
that is not MCAP raises :class:`NotMcapError`.
"""

from __future__ import annotations

import bisect
import contextlib
import io
import mmap
import os
import sys
import tempfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.records import Message as McapMessage
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from triax import __version__
from triax.derived import ChannelSpec, Deriver, bus_channel, unknown_channel
from triax.schemas import BUS_SCHEMAS, StreamEnd, keys
from triax.schemas.base import Batch, Message
from triax.schemas.base import Schema as BusSchema

#: A modest chunk: a kill loses at most this much (plus what arrived since the last flush).
DEFAULT_CHUNK_SIZE = 64 * 1024
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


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
                              compression=COMPRESSIONS[compression], enable_data_crcs=True)
        self._writer.start(profile="", library=f"triax {__version__}")
        if metadata:
            self._writer.add_metadata("triax", {k: str(v) for k, v in metadata.items()})
        self._schemas: dict[tuple, int] = {}
        #: by (topic, schema name): a bus key that carries several schemas (a message, its
        #: batch form, its stream end) has one channel per schema
        self._channels: dict[tuple[str, str], _ChannelInfo] = {}
        self.messages = 0  #: bus messages written
        self.messages_on_disk = 0  #: of those, the ones in completed chunks
        self.derived_messages = 0
        self.first_log_ns: int | None = None
        self.last_log_ns: int | None = None
        self._deriver = Deriver()
        self._closed = False
        self.aborted = False

    # ---- registry ---------------------------------------------------------------------------
    def _channel(self, spec: ChannelSpec) -> _ChannelInfo:
        ch = self._channels.get((spec.topic, spec.schema_name))
        if ch is None:
            sid = 0
            if spec.schema_name:
                skey = (spec.schema_name, spec.schema_encoding, spec.schema_data)
                sid = self._schemas.get(skey)
                if sid is None:
                    sid = self._schemas[skey] = self._writer.register_schema(
                        spec.schema_name, spec.schema_encoding, spec.schema_data)
            cid = self._writer.register_channel(spec.topic, spec.message_encoding, sid,
                                                dict(spec.metadata))
            ch = self._channels[(spec.topic, spec.schema_name)] = _ChannelInfo(cid)
        return ch

    def _bus_channel(self, key: str, schema: type[BusSchema]) -> _ChannelInfo:
        return self._channels.get((key, schema.SCHEMA_NAME)) or \
            self._channel(bus_channel(key, schema))

    @property
    def topics(self) -> dict[str, int]:
        """Messages written per topic."""
        out: dict[str, int] = {}
        for (topic, _), c in self._channels.items():
            out[topic] = out.get(topic, 0) + c.count
        return out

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

    def write(self, key: str, message: BusSchema, log_time_ns: int,
              data: bytes | None = None) -> None:
        """A bus message on channel ``key``; ``data`` = its bus bytes (default: its JSON).
        A batch's publish time is its log time and its sequence its first sample's seq; its
        derived channels get its last sample."""
        if isinstance(message, Batch):
            publish, sequence = log_time_ns, message.seq[0]
        elif isinstance(message, StreamEnd):
            publish, sequence = message.t_host_ns, message.next_seq
        else:
            publish, sequence = message.t_host_ns, message.seq
        before = self._file.count
        self._add(self._bus_channel(key, type(message)), log_time_ns,
                  message.to_json() if data is None else data, publish, sequence)
        self.messages += 1
        if self.derived:
            self._write_derived(key, message, log_time_ns)
        self._note_flushed(before)

    def wants_derived(self, key: str, payload: bytes) -> bool:
        """Whether a batch payload on ``key`` holds a sample for the derived channels (see
        :meth:`triax.derived.Deriver.wants`)."""
        return self.derived and self._deriver.wants(keys.kind(key), payload)

    def write_encoded(self, key: str, schema: type[BusSchema], data: bytes, log_time_ns: int,
                      sequence: int) -> None:
        """A message's bus bytes as they are, on channel ``key`` of ``schema``, not decoded
        (no derived channels; publish time = log time)."""
        before = self._file.count
        self._add(self._bus_channel(key, schema), log_time_ns, data, log_time_ns, sequence)
        self.messages += 1
        self._note_flushed(before)

    def _note_flushed(self, before: int) -> None:
        """A chunk was written during the last call: every message so far is on disk."""
        if self._file.count != before:
            self.messages_on_disk = self.messages

    def write_unknown(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """A payload on a key with no known schema: kept, on a schema-less channel."""
        before = self._file.count
        ch = self._channel(unknown_channel(key))
        self._add(ch, log_time_ns, payload, log_time_ns, ch.count)
        self.messages += 1
        self._note_flushed(before)

    def _write_derived(self, key: str, message, log_time_ns: int) -> None:
        for out in self._deriver.derive(key, message, log_time_ns):
            self._add(self._channel(out.channel), log_time_ns, out.data,
                      out.publish_time_ns, out.sequence)
            self.derived_messages += 1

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

    def decode(self) -> BusSchema:
        """The triax message (raises KeyError for a non-triax schema)."""
        return BUS_SCHEMAS[self.schema_name].model_validate_json(self.data)

    def messages(self) -> list[Message]:
        """The bus messages in the record: one, or each sample of a batch; none for a stream
        end. Raises KeyError for a non-triax schema, ValueError when it fails its schema."""
        msg = self.decode()
        if isinstance(msg, Batch):
            return msg.samples()
        return [msg] if isinstance(msg, Message) else []

    def batch(self) -> Batch | None:
        """The record's samples as a batch (a single message as a batch of one), or None for
        anything that has no batch form or fails its schema."""
        schema = BUS_SCHEMAS.get(self.schema_name)
        try:
            msg = schema.model_validate_json(self.data) if schema is not None else None
        except ValueError:
            return None
        if isinstance(msg, Batch):
            return msg
        if isinstance(msg, Message) and msg.BATCH is not None:
            return msg.BATCH.from_samples([msg])
        return None


class NotMcapError(ValueError):
    """The file is not an MCAP recording (empty, or another kind of file)."""


@dataclass(frozen=True)
class Defect:
    """Damage found while reading: where, what, and how many messages it cost (when the file's
    own index says; None when unknown)."""

    offset: int  #: byte offset in the file
    what: str  #: "chunk 12", "record", "summary", "data section", "messages"
    detail: str
    messages: int | None = None

    def __str__(self) -> str:
        lost = "" if self.messages is None else \
            f" — {self.messages} message{'s' * (self.messages != 1)} skipped"
        return f"{self.what} at byte {self.offset}: {self.detail}{lost}"

    def as_dict(self) -> dict[str, Any]:
        return {"offset": self.offset, "what": self.what, "detail": self.detail,
                "messages": self.messages}


MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP = {"header": 0x01, "footer": 0x02, "schema": 0x03, "channel": 0x04, "message": 0x05,
       "chunk": 0x06, "message_index": 0x07, "chunk_index": 0x08, "attachment": 0x09,
       "attachment_index": 0x0A, "statistics": 0x0B, "metadata": 0x0C,
       "metadata_index": 0x0D, "summary_offset": 0x0E, "data_end": 0x0F}
_RECORD_TYPES = {_OP["header"]: Header, _OP["schema"]: Schema, _OP["channel"]: Channel,
                 _OP["message_index"]: MessageIndex, _OP["chunk_index"]: ChunkIndex,
                 _OP["attachment"]: Attachment, _OP["attachment_index"]: AttachmentIndex,
                 _OP["statistics"]: Statistics, _OP["metadata"]: Metadata,
                 _OP["metadata_index"]: MetadataIndex, _OP["summary_offset"]: SummaryOffset,
                 _OP["data_end"]: DataEnd, _OP["footer"]: Footer}
_FOOTER_LEN = 1 + 8 + 20


def _describe(head: bytes, size: int) -> str:
    if size == 0:
        return "empty file"
    if head.startswith(b"\x28\xb5\x2f\xfd"):
        return "a zstd stream"
    if all(32 <= b < 127 or b in b"\t\r\n" for b in head[:64]):
        return "a text file"
    return f"starts with bytes {head[:8].hex(' ')}"


def _parse(opcode: int, body: bytes):
    """The record of ``opcode`` in ``body``; raises on a malformed one."""
    stream = ReadDataStream(io.BytesIO(body))
    if opcode == _OP["message"]:
        rec = McapMessage.read(stream, len(body))
    elif opcode == _OP["chunk"]:
        rec = Chunk.read(stream)
    else:
        rec = _RECORD_TYPES[opcode].read(stream)
    if stream.count != len(body) and opcode in (_OP["chunk"], _OP["data_end"],
                                                 _OP["footer"], _OP["header"]):
        raise ValueError(f"{len(body) - stream.count} bytes left over in the record")
    return rec


def _chunk_records(chunk: Chunk) -> list:
    """The records inside a chunk, after checking its size and CRC; raises on damage."""
    if chunk.compression == "zstd":
        data = zstandard.ZstdDecompressor().decompress(chunk.data,
                                                       max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unknown compression {chunk.compression[:20]!r}")
    if len(data) != chunk.uncompressed_size:
        raise ValueError(f"{len(data)} bytes, the chunk says {chunk.uncompressed_size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError(f"CRC mismatch (stored {chunk.uncompressed_crc:#010x}, data "
                         f"{zlib.crc32(data):#010x})")
    out, pos = [], 0
    while pos < len(data):
        if len(data) - pos < 9:
            raise ValueError("a record cut short inside the chunk")
        opcode, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        end = pos + 9 + length
        if end > len(data):
            raise ValueError("a record runs past the end of the chunk")
        if opcode in (_OP["schema"], _OP["channel"], _OP["message"]):
            out.append(_parse(opcode, data[pos + 9:end]))
        pos = end
    return out


@dataclass
class _Summary:
    """What a finished file's summary section holds (when its CRC checks out)."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunk_starts: list[int] = field(default_factory=list)
    message_count: int | None = None


class LogReader:
    """Streams the messages of one MCAP file in file order, checking every chunk's CRC, and
    tolerating damage and a cut-off end.

    Raises :class:`NotMcapError` when iterated over a file that is not MCAP. Otherwise never
    raises on the file's content: a damaged chunk or record is skipped and listed in
    ``defects`` (with the messages it cost, from the file's message index or statistics when
    they survived), and the reading goes on at the next chunk (found through the summary's
    chunk index, or by searching for a chunk that checks out).

    After iterating: ``finalized`` (a valid footer), ``truncated`` (the file ended before its
    data section did; ``error`` says how), ``chunks`` (good chunks read), ``defects``,
    ``messages`` (messages read), ``messages_lost`` (known to be in the damaged parts, or None).
    """

    def __init__(self, path) -> None:
        self.path = Path(path)
        self.size = os.path.getsize(self.path)
        self.finalized = False
        self.truncated = False
        self.error: str | None = None
        self.chunks = 0
        self.unchecked_chunks = 0  #: chunks without a CRC (their damage cannot be seen)
        self.defects: list[Defect] = []
        self.messages = 0
        self.messages_lost: int | None = None

    @property
    def damaged(self) -> bool:
        return bool(self.defects)

    def check_magic(self) -> None:
        """Raises :class:`NotMcapError` unless the file starts (or, damaged at its start,
        ends) like an MCAP file."""
        with open(self.path, "rb") as f:
            head = f.read(64)
            f.seek(max(0, self.size - 8))
            tail = f.read(8)
        if head[:8] == MCAP_MAGIC:
            return
        if self.size > 16 and tail == MCAP_MAGIC and head[8:9] == bytes([_OP["header"]]):
            return  # a damaged magic: read it anyway (reported in defects)
        raise NotMcapError(f"{self.path}: not an MCAP file ({_describe(head, self.size)})")

    # ---- the summary ------------------------------------------------------------------------
    def _summary(self, mm) -> _Summary | None:
        size = len(mm)
        if size < 8 + _FOOTER_LEN + 8 or mm[size - 8:] != MCAP_MAGIC:
            return None
        f = size - 8 - _FOOTER_LEN
        if mm[f] != _OP["footer"] or int.from_bytes(mm[f + 1:f + 9], "little") != 20:
            return None
        footer = _parse(_OP["footer"], bytes(mm[f + 9:f + _FOOTER_LEN]))
        self.finalized = True
        start = footer.summary_start or f
        if not 8 <= start <= f:
            self._defect(f, "summary", "the footer points outside the file")
            return None
        if footer.summary_crc and zlib.crc32(mm[start:f + 25]) != footer.summary_crc:
            self._defect(start, "summary", "CRC mismatch: the file's index is damaged (the "
                         "data is read without it)")
            return None
        out = _Summary()
        pos = start
        try:
            while pos < f:
                opcode, length = mm[pos], int.from_bytes(mm[pos + 1:pos + 9], "little")
                body = bytes(mm[pos + 9:pos + 9 + length])
                if opcode == _OP["schema"]:
                    rec = _parse(opcode, body)
                    out.schemas[rec.id] = rec
                elif opcode == _OP["channel"]:
                    rec = _parse(opcode, body)
                    out.channels[rec.id] = rec
                elif opcode == _OP["chunk_index"]:
                    out.chunk_starts.append(_parse(opcode, body).chunk_start_offset)
                elif opcode == _OP["statistics"]:
                    out.message_count = _parse(opcode, body).message_count
                pos += 9 + length
        except Exception as exc:  # noqa: BLE001 — a summary that passed its CRC but not its
            self._defect(pos, "summary", f"unreadable ({type(exc).__name__})")  # parse
            return None
        out.chunk_starts.sort()
        return out

    def _defect(self, offset: int, what: str, detail: str, messages: int | None = None) -> None:
        self.defects.append(Defect(offset, what, detail, messages))

    # ---- finding the next chunk after damage --------------------------------------------------
    def _resync(self, mm, pos: int, summary: _Summary | None) -> int | None:
        """The offset of the next good chunk after ``pos``, or None."""
        if summary is not None and summary.chunk_starts:
            i = bisect.bisect_right(summary.chunk_starts, pos)
            return summary.chunk_starts[i] if i < len(summary.chunk_starts) else None
        q = pos
        while True:
            q = mm.find(bytes([_OP["chunk"]]), q + 1)
            if q < 0 or len(mm) - q < 9:
                return None
            length = int.from_bytes(mm[q + 1:q + 9], "little")
            if q + 9 + length > len(mm) or length < 8 * 3 + 4 * 2 + 8:
                continue
            try:
                _chunk_records(_parse(_OP["chunk"], bytes(mm[q + 9:q + 9 + length])))
            except Exception:  # noqa: BLE001 — not a chunk here
                continue
            return q

    # ---- reading ----------------------------------------------------------------------------
    def __iter__(self) -> Iterator[LogRecord]:
        self.check_magic()
        with open(self.path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            yield from self._read(mm)

    def _read(self, mm) -> Iterator[LogRecord]:
        size = len(mm)
        if mm[:8] != MCAP_MAGIC:
            self._defect(0, "magic", "damaged (the file's first 8 bytes)")
        summary = self._summary(mm)
        schemas = dict(summary.schemas) if summary else {}
        channels = dict(summary.channels) if summary else {}
        orphans: dict[int, int] = {}
        chunk_starts = set(summary.chunk_starts) if summary else set()
        lost_chunk: Defect | None = None  # the damaged chunk whose message index follows
        n_chunk = 0
        pos = 8
        data_end = False
        while pos < size:
            if size - pos < 9:
                self.truncated, self.error = True, "the file ends inside a record"
                break
            opcode, length = mm[pos], int.from_bytes(mm[pos + 1:pos + 9], "little")
            end = pos + 9 + length
            if opcode not in _RECORD_TYPES and opcode not in (_OP["chunk"], _OP["message"]) \
                    or end > size:
                nxt = self._resync(mm, pos, summary)
                if nxt is None and end > size and opcode in _OP.values() \
                        and not self.finalized:
                    self.truncated = True  # the usual end of a killed recorder's file
                    self.error = f"the file ends inside a record at byte {pos}"
                    break
                what = f"record type {opcode:#04x}" if end <= size else \
                    f"record of {length} bytes (past the end of the file)"
                self._defect(pos, "record", f"damaged: {what}; skipped to "
                             + (f"the next chunk at byte {nxt}" if nxt else "the end"))
                lost_chunk = None
                if nxt is None:
                    break
                pos = nxt
                continue
            body = bytes(mm[pos + 9:end])
            if opcode != _OP["chunk"] and pos in chunk_starts:
                n_chunk += 1
                lost_chunk = Defect(pos, f"chunk {n_chunk}", f"damaged: record type "
                                    f"{opcode:#04x} where the index has a chunk")
                self.defects.append(lost_chunk)
                pos = end
                continue
            if opcode in (_OP["schema"], _OP["channel"], _OP["message"]) and \
                    (n_chunk or chunk_starts):
                # a chunked file keeps these inside its (checked) chunks: one out here is a
                # damaged record type, and trusting it could rename a channel or add a message
                self._defect(pos, "record", f"damaged: record type {opcode:#04x} outside the "
                             "chunks; not used")
                pos = end
                continue
            if opcode == _OP["chunk"]:
                n_chunk += 1
                try:
                    chunk = _parse(opcode, body)
                    inner = _chunk_records(chunk)
                except Exception as exc:  # noqa: BLE001 — damage of any kind: skip the chunk
                    lost_chunk = Defect(pos, f"chunk {n_chunk}", _reason(exc), None)
                    self.defects.append(lost_chunk)
                    pos = end
                    continue
                lost_chunk = None
                self.chunks += 1
                if not chunk.uncompressed_crc:
                    self.unchecked_chunks += 1
                for rec in inner:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    else:
                        out = self._record(rec, schemas, channels, orphans)
                        if out is not None:
                            yield out
                pos = end
                continue
            try:
                rec = _parse(opcode, body)
            except Exception as exc:  # noqa: BLE001
                self._defect(pos, "record", f"damaged record type {opcode:#04x}: "
                             f"{_reason(exc)}")
                pos = end
                continue
            if isinstance(rec, MessageIndex):
                if lost_chunk is not None:  # counts the damaged chunk's messages
                    i = self.defects.index(lost_chunk)
                    lost_chunk = Defect(lost_chunk.offset, lost_chunk.what, lost_chunk.detail,
                                        (lost_chunk.messages or 0) + len(rec.records))
                    self.defects[i] = lost_chunk
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, McapMessage):
                out = self._record(rec, schemas, channels, orphans)
                if out is not None:
                    yield out
            elif isinstance(rec, DataEnd):
                data_end = True
                with memoryview(mm) as view:
                    crc_ok = not rec.data_section_crc or self.defects or \
                        zlib.crc32(view[:pos]) == rec.data_section_crc
                if not crc_ok:
                    self._defect(0, "data section", "CRC mismatch outside the chunks (an "
                                 "index or metadata record is damaged; the messages checked "
                                 "out)")
                break
            elif isinstance(rec, Footer):
                break
            pos = end
        if not data_end and not self.truncated and not self.finalized:
            self.truncated = True  # (a finished file that breaks off has its defect listed)
            self.error = self.error or "no footer"
        elif data_end and not self.finalized:
            self._defect(pos, "footer", "missing or damaged after a complete data section")
        for cid, n in orphans.items():
            self._defect(0, "messages", f"on channel {cid}, whose definition was lost", n)
        self._count_lost(summary)

    def _record(self, rec: McapMessage, schemas, channels, orphans) -> LogRecord | None:
        ch = channels.get(rec.channel_id)
        if ch is None:
            orphans[rec.channel_id] = orphans.get(rec.channel_id, 0) + 1
            return None
        self.messages += 1
        sch = schemas.get(ch.schema_id)
        return LogRecord(ch.topic, sch.name if sch else "", rec.log_time, rec.publish_time,
                         rec.sequence, rec.data, dict(ch.metadata))

    def _count_lost(self, summary: _Summary | None) -> None:
        """Messages in the file that were not read: by its statistics, else by what the
        defects know (None when some defect cannot tell)."""
        if summary is not None and summary.message_count is not None:
            self.messages_lost = max(0, summary.message_count - self.messages)
        elif all(d.messages is not None for d in self.defects
                 if d.what.startswith(("chunk", "messages"))) and \
                not any(d.what == "record" for d in self.defects):
            self.messages_lost = sum(d.messages or 0 for d in self.defects)

    def read_all(self) -> list[LogRecord]:
        return list(self)

    def problems(self) -> list[str]:
        """One line per defect, then the messages lost (for warnings)."""
        lines = [str(d) for d in self.defects]
        if self.defects and self.messages_lost != 0:
            lines.append("in all " + (f"{self.messages_lost} messages" if self.messages_lost
                                      is not None else "an unknown number of messages")
                         + " could not be read")
        return lines


def _reason(exc: Exception) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text and type(exc).__name__ not in \
        ("ValueError",) else (text or type(exc).__name__)


def unreadable(path) -> tuple[int, str] | None:
    """Why ``path`` cannot be read as a recording, as (exit code, one line) — 2 when there is
    no such file (a usage error), 1 when it is not MCAP — or None when it can."""
    path = Path(path)
    if not path.exists():
        return 2, f"no such file: {path}"
    if path.is_dir():
        return 2, f"{path} is a directory, not an MCAP file"
    try:
        LogReader(path).check_magic()
    except NotMcapError as exc:
        return 1, str(exc)
    except OSError as exc:
        return 1, f"cannot read {path}: {exc.strerror or exc}"
    return None


def inputs(verb: str, names, file=None) -> tuple[list[Path], int]:
    """For ``triax VERB FILE...``: the files that can be read as MCAP, and the exit code the
    others call for (a one-line error each on ``file``, default stderr)."""
    paths, rc = [], 0
    for name in names:
        bad = unreadable(name)
        if bad is None:
            paths.append(Path(name))
        else:
            rc = max(rc, bad[0])
            print(f"triax {verb}: {bad[1]}", file=file or sys.stderr)
    return paths, rc


def warn(verb: str, path, reader: LogReader, file=None) -> None:
    """A damaged file's defects, one warning line each (default: on stderr)."""
    for line in reader.problems():
        print(f"triax {verb}: warning: {path}: {line}", file=file or sys.stderr)


def read_log(path) -> tuple[list[LogRecord], LogReader]:
    """Every readable message of a file, and the reader (for ``truncated`` etc.)."""
    reader = LogReader(path)
    return reader.read_all(), reader

