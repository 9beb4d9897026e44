"""Who published a message, and whether a consumer takes it: one source per key.

Every message carries its source — ``run_id`` (the run: ``triax up`` gives every service of a
run the same id through ``TRIAX_RUN_ID``; empty outside a run) and ``session_id`` (the bus
session of the publishing process, new at every start). :class:`SourceGuard` is the one rule
every consumer applies, per key:

- A consumer in a run (its own run id set) takes only messages of that run. A message of
  another run, or of no run (a stray ``triax ingest`` on the same bus), is *foreign*.
  Within its run, a new session on a key replaces the old one at once (a restarted service);
  the old session is retired, so two processes of one run publishing on one key do not mix
  either: the later one wins, the earlier one's messages are foreign from then on.
- A consumer outside a run locks each key onto the first source it hears, and accepts another
  source only after the current one has been silent for ``takeover_s`` (a producer restarted);
  while both publish, the second is foreign.

Foreign messages are refused (the callback never sees them), counted (``foreign``) and
reported once per key and source (:attr:`SourceGuard.last_foreign`). The check is two string
comparisons and a clock read per message.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger("triax.sources")

#: A consumer outside a run accepts a new source on a key after this much silence of the old.
DEFAULT_TAKEOVER_S = 2.0
_MAX_NOTED = 64  # foreign (key, source) pairs remembered for the log-once


@dataclass(frozen=True)
class Source:
    """The publisher of a message: its run and its bus session."""

    run_id: str = ""
    session_id: str = ""

    @property
    def fields(self) -> dict[str, str]:
        """The message fields that carry it."""
        return {"run_id": self.run_id, "session_id": self.session_id}

    def __str__(self) -> str:
        run = self.run_id or "no run"
        return f"{run}, session {self.session_id[:8] or '?'}"


def source_of(message) -> Source:
    return Source(message.run_id, message.session_id)


class _Lock:
    __slots__ = ("last_seen", "retired", "run_id", "session_id")

    def __init__(self, run_id: str, session_id: str, now: float) -> None:
        self.run_id = run_id
        self.session_id = session_id
        self.last_seen = now
        self.retired: set[str] = set()


class SourceGuard:
    """Decides, per key, which source a consumer takes (see the module's rules).

    Thread-safe (Zenoh calls subscribers from several threads).
    """

    def __init__(self, run_id: str = "", *, takeover_s: float = DEFAULT_TAKEOVER_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.run_id = run_id
        self.takeover_s = takeover_s
        self._clock = clock
        self._keys: dict[str, _Lock] = {}
        self._lock = threading.Lock()
        self._noted: set[tuple[str, str, str]] = set()
        self._last_note: tuple[str, str, str] | None = None
        self.foreign = 0  #: messages refused
        self.source_changes = 0  #: a key moved to a new source (a restarted producer)
        self.last_foreign: str | None = None  #: what the latest foreign source was

    def accept(self, key: str, run: str, session: str) -> bool:
        """True when a message of run ``run`` and session ``session`` (the sender's, as its
        header says) on ``key`` is to be used."""
        now = self._clock()
        with self._lock:
            if self.run_id and run != self.run_id:
                return self._refuse(key, run, session, None)
            cur = self._keys.get(key)
            if cur is None:
                self._keys[key] = _Lock(run, session, now)
                return True
            if session == cur.session_id and run == cur.run_id:
                cur.last_seen = now
                return True
            if self.run_id:  # one run: a new session is a restart, unless it was retired
                takeover = session not in cur.retired
            else:
                takeover = now - cur.last_seen > self.takeover_s
            if not takeover:
                return self._refuse(key, run, session, cur)
            cur.retired.add(cur.session_id)
            if len(cur.retired) > _MAX_NOTED:
                cur.retired.pop()
            cur.run_id, cur.session_id, cur.last_seen = run, session, now
            self.source_changes += 1
            return True

    def _refuse(self, key: str, run: str, session: str, cur: _Lock | None) -> bool:
        self.foreign += 1
        note = (key, run, session)
        if note == self._last_note:
            return False
        self._last_note = note
        mine = f"run {self.run_id}" if self.run_id else \
            f"its first source ({Source(cur.run_id, cur.session_id)})"
        self.last_foreign = (f"{key}: refusing messages of another source "
                             f"({Source(run, session)}); this consumer takes {mine}")
        if note not in self._noted and len(self._noted) < _MAX_NOTED:
            self._noted.add(note)
            log.warning("%s — further ones are only counted", self.last_foreign)
        return False

    def sources(self) -> dict[str, Source]:
        """The source each key is locked onto now."""
        with self._lock:
            return {k: Source(v.run_id, v.session_id) for k, v in self._keys.items()}
