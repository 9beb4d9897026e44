"""MCAP recordings: the one place that writes and reads them (record, import, replay, inspect,
report, and any service that needs a file).

Layout of a triax MCAP file (docs/recording.md):

- one channel per bus key and schema (``triax/<rig>/imu`` …) holding the exact bytes that were
  on the bus: a data stream's batches in CDR (message encoding ``cdr``, schema encoding
  ``ros2msg`` with the ``.msg`` definitions the codec generates, schema name the ROS type
  ``triax_msgs/msg/ImuBatch`` …: :mod:`triax.schemas.codec`), anything else JSON (``json``,
  ``jsonschema`` with the model's JSON Schema, schema name ``SCHEMA_NAME``); channel metadata
  ``{"key": KEY}``. Files of earlier versions hold JSON throughout (single messages and
  batches); the reader reads both;
- log time = host receive time, publish time = the message's ``t_host_ns``, MCAP sequence = the
  message's ``seq`` (mod 2³²);
- derived channels for Foxglove/Lichtblick (channel metadata ``{"derived_from": KEY}``), the
  same that ``triax foxglove`` streams live (:mod:`triax.derived`): ``/tf/<rig>/<variant>``,
  ``/tf/<rig>/reference`` and ``/tf/static`` (the SDK's ``foxglove.FrameTransform``, protobuf),
  ``/euler_deg/…``, ``/euler_err_deg/…`` (``triax.EulerDeg``) and ``/rms/<rig>``
  (``triax.RmsTable``), from the evaluator's error stream and statistics.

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

The writer (:mod:`triax.recording.writer`) and the reader (:mod:`triax.recording.reader`) are
apart; everything is importable from here.
"""

from triax.recording.reader import (
    MCAP_MAGIC,
    Defect,
    LogReader,
    LogRecord,
    NotMcapError,
    inputs,
    read_log,
    unreadable,
    warn,
)
from triax.recording.writer import (
    COMPRESSIONS,
    DEFAULT_CHUNK_SIZE,
    LogWriter,
    writable_dir_error,
)

__all__ = ["COMPRESSIONS", "DEFAULT_CHUNK_SIZE", "MCAP_MAGIC", "Defect", "LogReader",
           "LogRecord", "LogWriter", "NotMcapError", "inputs", "read_log", "unreadable",
           "warn", "writable_dir_error"]
