"""``triax inspect``: what a recording holds — topics, schemas, counts, rates, span, seq gaps.

:func:`inspect_log` returns the JSON contract
``{"file", "topics": {TOPIC: {"schema", "count", "rate_hz", "gaps", "restarts"}}, "start_ns",
"end_ns", "finalized", "truncated", "defects", "messages_lost"}``:
``rate_hz`` = (count − 1) / (last − first sample time: a single message's log time; a batch's
samples at its log time less how much earlier each was taken, by their host times); ``gaps`` =
missing ``seq`` values of the stream (forward jumps only; a jump backwards starts counting again)
plus one for each restart of its producer whose seq starts again (``restarts`` counts the new
sessions: what a restarted evaluator would have scored while it was away is lost, however much
that was).
Bus messages use their ``seq``, except attitude estimates, which use ``input_seq``: their gaps
are IMU samples that got no estimate — also across a restart of the estimator, whose own seq
starts again at 0. The error stream, thinned for display, counts on its own ``seq``. A batch
record (``triax.ImuBatch`` …, what the live bus carries) counts its samples, each with its
seq; a stream end (``triax.StreamEnd``) is no sample. ``schema`` is the message's (a key's
batches are its messages). Derived and foreign channels use the MCAP sequence field (a
variant's derived channels: its error stream's ``seq``; the reference's and ``/tf/static``: a
counter of their own). ``start_ns`` / ``end_ns`` are the first and last log time (None for an
empty file).

The summary also says ``file``, ``finalized`` (a valid footer), ``truncated`` (cut short, e.g.
by a kill: read up to its last complete chunk), ``defects`` (damaged chunks and records, each
``{"offset", "what", "detail", "messages"}``, skipped — see :class:`triax.recording.LogReader`)
and ``messages_lost`` (messages known to be in them; None when the file cannot tell).
"""

from __future__ import annotations

import json

import numpy as np
from triax.schemas import ALL_SCHEMAS, BUS_SCHEMAS, Batch, StreamEnd

from triax.recording import LogReader


class _Stream:
    __slots__ = ("schema", "count", "first", "last", "last_seq", "gaps", "session", "restarts")

    def __init__(self, schema: str) -> None:
        self.schema = schema
        self.count = 0
        self.first: int | None = None
        self.last: int | None = None
        self.last_seq: int | None = None
        self.gaps = 0
        self.session: str | None = None
        self.restarts = 0

    def add(self, log_time: int, seq: int | None, session: str | None = None) -> None:
        self.count += 1
        if self.first is None or log_time < self.first:
            self.first = log_time
        if self.last is None or log_time > self.last:
            self.last = log_time
        if seq is None:
            return
        restarted = session is not None and self.session is not None and session != self.session
        if session is not None:
            self.session = session
        self.restarts += restarted
        if self.last_seq is not None and seq > self.last_seq + 1:
            self.gaps += seq - self.last_seq - 1
        elif restarted and self.last_seq is not None and seq <= self.last_seq:
            self.gaps += 1  # a new producer counting from 0 again: a gap of unknown size
        self.last_seq = seq

    def as_dict(self) -> dict:
        span = (self.last - self.first) * 1e-9 if self.count > 1 else 0.0
        rate = (self.count - 1) / span if span > 0 else 0.0
        return {"schema": self.schema, "count": self.count, "rate_hz": rate, "gaps": self.gaps,
                "restarts": self.restarts}


_SEQ_FIELD = {"triax.AttitudeEstimate": "input_seq", "triax.AttitudeBatch": "input_seq"}
#: batch schema name → its message's
_BATCHES = {name: s.SAMPLE.SCHEMA_NAME for name, s in BUS_SCHEMAS.items()
            if isinstance(s, type) and issubclass(s, Batch)}


def _samples(record) -> tuple[list[tuple[int, int | None]], str | None]:
    """(time, seq) of each sample in the record (seq None where it cannot be read; [] for a
    stream end) and the session that sent it (None when not a bus message). A batch's samples
    are at its log time less how much earlier each was taken (their host times), a single
    message at its log time."""
    name = record.schema_name
    t = record.log_time_ns
    if not record.is_bus or (name not in ALL_SCHEMAS and name not in _BATCHES):
        return ([] if name == StreamEnd.SCHEMA_NAME else [(t, record.sequence)]), None
    field = _SEQ_FIELD.get(name, "seq")
    try:
        if record.is_cdr:
            cols = record.decode()
            seqs, host = np.asarray(getattr(cols, field)).tolist(), cols.t_host_ns.tolist()
            session = cols.session_id or None
        else:
            m = json.loads(record.data)
            session = m.get("session_id") or None
            if name not in _BATCHES:
                return [(t, int(m[field]))], session
            seqs, host = [int(v) for v in m[field]], [int(v) for v in m["t_host_ns"]]
    except (ValueError, KeyError, TypeError, AttributeError):
        return [(t, None)], None
    last = host[-1]
    return [(t + h - last, s) for h, s in zip(host, seqs, strict=True)], session


def inspect_log(path) -> tuple[dict, LogReader]:
    """The summary dict (JSON contract above) of one file, and its reader."""
    reader = LogReader(path)
    streams: dict[str, _Stream] = {}
    start = end = None
    for rec in reader:
        samples, session = _samples(rec)
        if not samples:  # a stream end
            continue
        s = streams.get(rec.topic)
        if s is None:
            s = streams[rec.topic] = _Stream(_BATCHES.get(rec.schema_name, rec.schema_name))
        for t, seq in samples:
            s.add(t, seq, session)
        start = rec.log_time_ns if start is None else min(start, rec.log_time_ns)
        end = rec.log_time_ns if end is None else max(end, rec.log_time_ns)
    summary = {"file": str(path), "topics": {t: s.as_dict() for t, s in streams.items()},
               "start_ns": start, "end_ns": end, "finalized": reader.finalized,
               "truncated": reader.truncated, "defects": [d.as_dict() for d in reader.defects],
               "messages_lost": reader.messages_lost}
    return summary, reader


def format_summary(path, summary: dict, reader: LogReader) -> str:
    """Human-readable table."""
    bad = sum(d.what.startswith("chunk") for d in reader.defects)
    lines = [f"{path}: {reader.size} bytes, {reader.chunks} chunks"
             + (f" (+ {bad} damaged)" if bad else "")]
    if reader.truncated:
        lines.append(f"  TRUNCATED ({reader.error}): read up to the last complete chunk")
    lines += [f"  DAMAGED {line}" for line in reader.problems()]
    if reader.unchecked_chunks:
        lines.append(f"  note: {reader.unchecked_chunks} chunks carry no CRC (damage in them "
                     "cannot be seen)")
    start, end = summary["start_ns"], summary["end_ns"]
    if start is not None:
        lines.append(f"  span {(end - start) * 1e-9:.3f} s (log time {start} … {end} ns)")
    rows = [("topic", "schema", "count", "rate_hz", "gaps")]
    for topic, t in summary["topics"].items():
        rows.append((topic, t["schema"] or "-", str(t["count"]), f"{t['rate_hz']:.2f}",
                     str(t["gaps"])))
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    for i, r in enumerate(rows):
        lines.append("  " + "  ".join(c.ljust(w) if j < 2 else c.rjust(w)
                                      for j, (c, w) in enumerate(zip(r, widths, strict=True))))
        if i == 0:
            lines.append("  " + "-" * (sum(widths) + 8))
    return "\n".join(lines)
