"""Reading MCAP recordings (layout: :mod:`triax.recording`): :class:`LogReader` streams a
file's messages checking every chunk's CRC, tolerating damage and a cut-off end;
:class:`LogRecord` decodes one — a data stream's batch in CDR (this version's files) or JSON
(older files: single messages and batches), anything else as its JSON."""

from __future__ import annotations

import bisect
import io
import mmap
import os
import sys
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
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

from triax.schemas import BUS_SCHEMAS, codec
from triax.schemas.base import Batch, Message
from triax.schemas.base import Schema as BusSchema
from triax.schemas.codec import Columns


@dataclass(frozen=True)
class LogRecord:
    topic: str
    #: the triax schema (``triax.ImuBatch`` …, also for a CDR channel, whose MCAP schema is
    #: the ROS type); "" for a channel without schema
    schema_name: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    channel_metadata: dict[str, str] = field(default_factory=dict)
    message_encoding: str = "json"

    @property
    def is_bus(self) -> bool:
        """A bus message (not a derived Foxglove channel)."""
        return "derived_from" not in self.channel_metadata

    @property
    def is_cdr(self) -> bool:
        return self.message_encoding == "cdr"

    def decode(self) -> BusSchema | Columns:
        """The triax message: a batch in CDR as :class:`~triax.schemas.codec.Columns` (checked
        as at receipt), anything else its pydantic model. Raises KeyError for a non-triax
        schema, ValueError when it fails its schema."""
        if self.is_cdr:
            return codec.decode(self.data, codec.LAYOUTS[self.schema_name].sample)
        return BUS_SCHEMAS[self.schema_name].model_validate_json(self.data)

    def messages(self) -> list[Message]:
        """The bus messages in the record: one, or each sample of a batch; none for a stream
        end. Raises KeyError for a non-triax schema, ValueError when it fails its schema."""
        msg = self.decode()
        if isinstance(msg, (Batch, Columns)):
            return msg.samples()
        return [msg] if isinstance(msg, Message) else []

    def batch(self) -> Columns | None:
        """The record's samples as columns — a CDR batch, or an older file's JSON batch or
        single message — or None for anything that has no batch form or fails its schema."""
        try:
            msg = self.decode()
        except (KeyError, ValueError):
            return None
        if isinstance(msg, Columns):
            return msg
        if isinstance(msg, Batch):
            return codec.from_batch(msg)
        if isinstance(msg, Message) and msg.BATCH is not None and \
                msg.BATCH.SCHEMA_NAME in codec.LAYOUTS:
            return codec.from_messages([msg])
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
        name = sch.name if sch else ""
        if ch.message_encoding == "cdr":
            lay = codec.ROS_LAYOUTS.get(name)
            name = lay.schema if lay is not None else name
        return LogRecord(ch.topic, name, rec.log_time, rec.publish_time, rec.sequence,
                         rec.data, dict(ch.metadata), ch.message_encoding)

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
