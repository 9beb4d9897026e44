"""Writing MCAP recordings (layout: :mod:`triax.recording`): :class:`LogWriter`, one file —
bus messages on their key's channel (a data stream's batches as the CDR bytes that arrived,
``ros2msg``/``cdr``; anything else its JSON, ``jsonschema``/``json``), the derived Foxglove
channels beside them, an unbuffered file and a clean end on a failed write (:meth:`abort`)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from triax import __version__
from triax.derived import ChannelSpec, Deriver, batch_channel, bus_channel, unknown_channel
from triax.schemas import StreamEnd, codec
from triax.schemas.base import Message
from triax.schemas.base import Schema as BusSchema
from triax.schemas.codec import Columns

#: A modest chunk: a kill loses at most this much (plus what arrived since the last flush).
DEFAULT_CHUNK_SIZE = 64 * 1024
#: Memory the writer keeps per chunk until the file is closed (its chunk index; measured).
CHUNK_INDEX_BYTES = 800
#: A file is finished and the next one begun after this many chunks (its index in memory
#: then ~13 MB): a recorder's memory stays bounded however long it runs (at 1 kHz with the
#: pipeline's ~25 channels and 64 KiB chunks, ~20 chunks a second: a file every ~14 minutes).
MAX_CHUNKS_PER_FILE = 16384
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


def is_data(schema) -> bool:
    """A data stream's message (it is written as a batch in the wire codec)."""
    return issubclass(schema, Message) and schema.BATCH is not None and \
        schema.BATCH.SCHEMA_NAME in codec.LAYOUTS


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

    def write(self, key: str, message, log_time_ns: int, data: bytes | None = None) -> None:
        """A bus message (columns of a batch, a stream end, a message) on channel ``key``;
        ``data`` = its bus bytes (default: encoded again). A batch's publish time is its log
        time and its sequence its first sample's seq."""
        if is_data(type(message)):  # a data stream's sample: a batch of one
            message = codec.from_messages([message])
        if isinstance(message, Columns):
            publish, sequence = log_time_ns, int(message.seq[0])
            if data is None:
                data = codec.encode(message)
            ch = self._batch_channel(key, message.layout)
        else:
            if isinstance(message, StreamEnd):
                publish, sequence = message.t_host_ns, message.next_seq
            else:
                publish, sequence = message.t_host_ns, message.seq
            if data is None:
                data = message.to_json()
            ch = self._bus_channel(key, type(message))
        before = self._file.count
        self.messages += 1  # accepted: on disk once its chunk is, else counted as lost
        try:
            self._add(ch, log_time_ns, data, publish, sequence)
            if self.derived:
                self._write_derived(key, message, log_time_ns)
        finally:  # a write that fails after a whole chunk reached the file leaves it there
            self._note_flushed(before)

    def _batch_channel(self, key: str, lay) -> _ChannelInfo:
        return self._channels.get((key, lay.ros_name)) or self._channel(batch_channel(key, lay))

    def _note_flushed(self, before: int) -> None:
        """A chunk was written during the last call: every message so far is on disk."""
        if self._file.count != before:
            self.messages_on_disk = self.messages

    @property
    def chunks(self) -> int:
        """Chunks written so far (each keeps a chunk index in memory until the file closes)."""
        return len(getattr(self._writer, "_Writer__chunk_indices", ()))

    @property
    def index_bytes(self) -> int:
        """About what the writer holds in memory for the summary it writes at the end: one
        chunk index per chunk written (~800 bytes with 20 channels, measured with
        tracemalloc), so what a long recording costs until its file is closed."""
        return self.chunks * CHUNK_INDEX_BYTES

    def write_unknown(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """A payload on a key with no known schema: kept, on a schema-less channel."""
        before = self._file.count
        ch = self._channel(unknown_channel(key))
        self.messages += 1
        try:
            self._add(ch, log_time_ns, payload, log_time_ns, ch.count)
        finally:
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
