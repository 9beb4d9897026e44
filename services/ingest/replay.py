"""``triax replay``: a recording's sensor and reference streams back onto the bus.

:func:`replay_plan` is pure: the file's ``imu``, ``encoder`` and ``reference`` messages (never
attitude/eval/health, which the running estimators and evaluator produce again), in file order
(= the recorder's arrival order), with their log times. :class:`Replayer` publishes them:

- ``speed=None`` (``--speed max``): as fast as the bus takes them. Lossless by flow control —
  the data publishers are reliable with blocking congestion control (:mod:`triax.bus`), so a
  slow subscriber slows the replay; nothing sleeps.
- ``speed=N``: message *k* goes out at ``start + (log_time_k − log_time_0) / N``.

``rig`` republishes under another rig id (key and ``rig`` field). ``t_host_ns`` is set to the
replay's host time (the replayer produces the message now) unless ``keep_host_time``.
Subscribers must be declared before the first message (the CLI waits ``--wait`` seconds
after joining the bus so that their declarations reach it). At the end :meth:`Replayer.end`
puts a :class:`StreamEnd` on every key (how many samples went out) and the CLI keeps the
session open until every consumer has acknowledged, in its health, having all of them (or
``--timeout`` passes, reported as loss): closing a Zenoh session drops data not yet
delivered, so no fixed linger can be right.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from triax.schemas import BUS_SCHEMAS, MAX_BATCH, StreamEnd, codec
from triax.schemas.base import Message
from triax.schemas.codec import Columns
from triax.schemas.keys import REPLAY_KINDS, rekey
from triax.schemas.keys import kind as key_kind

from triax.recording import LogReader

#: recorded batches smaller than this are gathered with the next ones of their key (an older
#: file's single messages), larger ones go out as they are
_GATHER_BELOW = 16


@dataclass(frozen=True)
class ReplayItem:
    key: str
    message: Columns  #: the record's samples (a recorded batch, or an older file's message)
    log_time_ns: int


def replay_plan(path, kinds=REPLAY_KINDS, reader_out: list | None = None,
                invalid: dict[str, int] | None = None) -> Iterator[ReplayItem]:
    """The samples to republish, record by record in file order, as columns — a CDR batch
    as recorded, an older file's JSON batch or single message the same (recorded stream ends
    are left out: the replay ends its own streams). ``reader_out`` receives the reader
    (whose ``defects`` list the damaged chunks skipped); a record that fails its schema is
    skipped and counted per key in ``invalid``."""
    reader = LogReader(path)
    if reader_out is not None:
        reader_out.append(reader)
    for rec in reader:
        if not rec.is_bus or key_kind(rec.topic) not in kinds:
            continue
        if rec.schema_name not in BUS_SCHEMAS or rec.schema_name == StreamEnd.SCHEMA_NAME:
            continue
        cols = rec.batch()
        if cols is None:
            if invalid is not None:
                invalid[rec.topic] = invalid.get(rec.topic, 0) + 1
            continue
        yield ReplayItem(rec.topic, cols, rec.log_time_ns)


class _Pending:
    """Small batches (an older file's single messages) of one key waiting to go out as one."""

    def __init__(self) -> None:
        self.batches: list[Columns] = []
        self.samples = 0
        self.shared: tuple = ()


class Replayer:
    """Publishes a plan on a :class:`triax.bus.Bus`, in batches: a recorded batch as it is,
    consecutive single messages of a key gathered into one (at most ``MAX_BATCH``; paced, only
    those already due)."""

    def __init__(self, bus, *, speed: float | None = None, rig: str | None = None,
                 keep_host_time: bool = False, sleep: Callable[[float], None] = time.sleep,
                 should_stop: Callable[[], bool] = lambda: False,
                 match_wait_s: float = 0.0) -> None:
        if speed is not None and not speed > 0:
            raise ValueError("speed must be positive (None = max)")
        self.bus = bus
        self.speed = speed
        self.rig = rig
        self.keep_host_time = keep_host_time
        self._sleep = sleep
        self._should_stop = should_stop
        self._pubs: dict[str, object] = {}
        self._pending: dict[str, _Pending] = {}
        self.published: dict[str, int] = {}  #: samples per key
        #: a new key's publisher waits this long for a matching subscriber before its first put
        self.match_wait_s = match_wait_s
        self.unmatched: list[str] = []  #: keys whose publisher found no subscriber in time

    def _publisher(self, key: str, schema: type[Message]):
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.bus.publisher(schema, key)
            if self.match_wait_s > 0 and not pub.wait_matched(self.match_wait_s):
                self.unmatched.append(key)
        return pub

    def run(self, plan) -> int:
        """Publish every item; returns the number of samples published."""
        t_start = time.monotonic()
        log0: int | None = None
        total = 0
        for item in plan:
            if self._should_stop():
                break
            if self.speed is not None:
                if log0 is None:
                    log0 = item.log_time_ns
                due = t_start + (item.log_time_ns - log0) * 1e-9 / self.speed
                ahead = due - time.monotonic()
                if ahead > 0.0005:
                    total += self.flush()  # what is due goes out before we wait
                    self._sleep(ahead)
            cols = item.message
            if len(cols) >= _GATHER_BELOW:
                total += self.flush(item.key) + self._put(item.key, cols)
                continue
            pending = self._pending.setdefault(item.key, _Pending())
            shared = (cols.rig, cols.run_id, cols.session_id, tuple(cols.shared.values()))
            if pending.batches and (shared != pending.shared
                                    or pending.samples + len(cols) > MAX_BATCH):
                total += self.flush(item.key)
            pending.shared = shared
            pending.batches.append(cols)
            pending.samples += len(cols)
        return total + self.flush()

    def flush(self, key: str | None = None) -> int:
        """Publish the gathered samples (of ``key``, or of every key); samples published."""
        total = 0
        for k in [key] if key is not None else list(self._pending):
            pending = self._pending.get(k)
            if pending is None or not pending.batches:
                continue
            batch = codec.concat(pending.batches)
            pending.batches = []
            pending.samples = 0
            total += self._put(k, batch)
        return total

    def _put(self, key: str, batch: Columns) -> int:
        update: dict = {}
        if self.rig is not None and self.rig != batch.rig:
            update["rig"] = self.rig
            key = rekey(key, self.rig)
        if not self.keep_host_time:
            update["t_host_ns"] = np.full(len(batch), time.time_ns(), dtype=np.uint64)
        if update:
            batch = batch.replace(**update)
        self._publisher(key, batch.sample).put(batch)
        self.published[key] = self.published.get(key, 0) + len(batch)
        return len(batch)

    def end(self) -> dict[str, StreamEnd]:
        """End every stream published (:class:`StreamEnd` on each key), by key."""
        return {key: pub.end() for key, pub in self._pubs.items()}

    def close(self) -> None:
        for pub in self._pubs.values():
            pub.close()
        self._pubs.clear()
