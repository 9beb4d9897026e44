"""Who published a message, and whether a consumer takes it: one live producer per key.

Every message carries its source — ``run_id`` (the run: ``triax up`` gives every service of a
run the same id through ``TRIAX_RUN_ID``; empty outside a run) and ``session_id`` (the bus
session of the publishing process, new at every start). Both are text the sender writes, so
they are *not* an identity: who may put on a key at all is the router's to enforce (per-service
credentials and access control, :mod:`triax.credentials`). On top of that,
:class:`SourceGuard` is the one rule every consumer applies, per key:

- A consumer in a run (its own run id set) takes only messages of that run; another run's, or
  a stray process's outside any run, are *foreign*.
- A key has one producer at a time: the first source heard owns it. A second source on an
  owned key is an *intruder* — refused and counted, never handed the key — while the owner
  lives. Every bus session declares a liveliness token (:class:`Liveness` is what a process
  knows of them); when the owner's token is lost (a crash, a restart, a cut link) the next
  source takes the key over, and that *hand-over* is counted and logged. An owner that never
  declared a token (a tool from outside) is replaced by a source that has one, or by any
  source after ``takeover_s`` of silence.
- An old owner, once replaced, stays refused (no mixing of two producers).
- With ``variants`` given (the run's estimators, ``TRIAX_VARIANTS``), estimates, scores and
  filter states of any other variant are intruders too: a made-up variant is never scored or
  recorded as genuine.

Refused messages never reach the callback; foreign and intruder messages are counted apart
(``foreign``, ``intruders``) and reported once per key and source (:attr:`last_foreign`). The
check on an owned key is two string comparisons and a clock read (:meth:`accept_source` takes
plain values, for any receive path).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from triax.schemas import keys

log = logging.getLogger("triax.sources")

#: An owner without a liveliness token may be replaced after this much silence.
DEFAULT_TAKEOVER_S = 2.0
_MAX_NOTED = 64  # refused (key, source) pairs remembered for the log-once
_MAX_SESSIONS = 4096  # liveliness tokens remembered (a flood of them must not grow memory)
#: Kinds of key whose name is a variant (checked against the run's variants).
VARIANT_KINDS = ("attitude", "eval", "filter_state", "error")
#: Variants every run takes: the source's own estimate (ingest publishes it when its input
#: format carries one; only ingest may put it, by the router's rules).
ALWAYS_VARIANTS = frozenset({"board"})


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


class Liveness:
    """The sessions whose liveliness token a process has seen: alive, gone, or never seen.
    Filled by the bus (:meth:`update`); bounded, thread-safe."""

    def __init__(self, max_sessions: int = _MAX_SESSIONS) -> None:
        self._state: OrderedDict[str, bool] = OrderedDict()
        self._max = max_sessions
        self._lock = threading.Lock()

    def update(self, session_id: str, alive: bool) -> None:
        with self._lock:
            self._state[session_id] = alive
            self._state.move_to_end(session_id)
            while len(self._state) > self._max:
                self._state.popitem(last=False)

    def state(self, session_id: str) -> bool | None:
        """True: its token is alive; False: it was and is gone; None: never seen."""
        return self._state.get(session_id)


class _Lock:
    __slots__ = ("last_seen", "retired", "run_id", "session_id")

    def __init__(self, run_id: str, session_id: str, now: float) -> None:
        self.run_id = run_id
        self.session_id = session_id
        self.last_seen = now
        self.retired: set[str] = set()


class SourceGuard:
    """Decides, per key, which source a consumer takes (see the module's rules).

    Thread-safe (Zenoh calls subscribers from several threads). Counters: ``foreign`` (another
    run), ``intruders`` (a second producer on an owned key, a retired one, an unlisted
    variant), ``handovers`` (a key passed to a new producer); :attr:`last_foreign` and
    :attr:`last_handover` say the latest of each in words.
    """

    def __init__(self, run_id: str = "", *, liveness: Liveness | None = None,
                 variants: Iterable[str] | None = None,
                 takeover_s: float = DEFAULT_TAKEOVER_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.run_id = run_id
        self.liveness = liveness
        self.variants = None if variants is None else frozenset(variants) | ALWAYS_VARIANTS
        self.takeover_s = takeover_s
        self._clock = clock
        self._keys: dict[str, _Lock] = {}
        self._lock = threading.Lock()
        self._noted: set[tuple[str, str, str]] = set()
        self._last_note: tuple[str, str, str] | None = None
        self.foreign = 0  #: messages of another run (or of none) refused
        self.intruders = 0  #: messages of a second producer, a retired one, an unlisted variant
        self.handovers = 0  #: a key passed to a new producer (its old one gone)
        self.last_foreign: str | None = None  #: the latest refusal, in words
        self.last_handover: str | None = None  #: the latest hand-over, in words

    @property
    def source_changes(self) -> int:  # the older name of handovers
        return self.handovers

    def accept(self, key: str, run: str, session: str) -> bool:
        """True when a message of run ``run`` and session ``session`` (the sender's, as its
        header says) on ``key`` is to be used."""
        now = self._clock()
        with self._lock:
            cur = self._keys.get(key)
            if cur is not None and session == cur.session_id and run == cur.run_id:
                cur.last_seen = now
                return True
            if self.run_id and run != self.run_id:
                return self._refuse(key, run, session, "foreign")
            if cur is None:
                if not self._listed(key):
                    return self._refuse(key, run, session, "unlisted")
                self._keys[key] = _Lock(run, session, now)
                return True
            why = self._why_not_hand_over(cur, session, now)
            if why:
                return self._refuse(key, run, session, why, cur)
            self._hand_over(key, cur, run, session, now)
            return True

    def _listed(self, key: str) -> bool:
        if self.variants is None:
            return True
        parts = keys.parse(key)
        return parts is None or parts.kind not in VARIANT_KINDS or parts.name in self.variants

    def _why_not_hand_over(self, cur: _Lock, session: str, now: float) -> str | None:
        """None when ``session`` may take the key from its owner ``cur``, else why not."""
        if session in cur.retired:
            return "retired"
        owner = self.liveness.state(cur.session_id) if self.liveness else None
        if owner is True:
            return "owned"
        if owner is False:
            return None  # the owner's token is gone: a crash, a restart
        newcomer = self.liveness.state(session) if self.liveness else None
        if newcomer is True or now - cur.last_seen > self.takeover_s:
            return None
        return "owned"

    def _hand_over(self, key: str, cur: _Lock, run: str, session: str, now: float) -> None:
        old = Source(cur.run_id, cur.session_id)
        cur.retired.add(cur.session_id)
        if len(cur.retired) > _MAX_NOTED:
            cur.retired.pop()
        cur.run_id, cur.session_id, cur.last_seen = run, session, now
        self.handovers += 1
        self.last_handover = f"{key}: handed over from {old} (gone) to {Source(run, session)}"
        log.warning("%s", self.last_handover)

    def _refuse(self, key: str, run: str, session: str, why: str,
                cur: _Lock | None = None) -> bool:
        if why == "foreign":
            self.foreign += 1
        else:
            self.intruders += 1
        note = (key, run, session)
        if note == self._last_note:
            return False
        self._last_note = note
        src = Source(run, session)
        if why == "foreign":
            text = f"refusing messages of another source ({src}); this consumer takes run " \
                   f"{self.run_id}"
        elif why == "unlisted":
            text = f"refusing an intruder ({src}): not a variant of this run " \
                   f"({', '.join(sorted(self.variants or ()))})"
        else:
            owner = Source(cur.run_id, cur.session_id) if cur else "?"
            state = "replaced" if why == "retired" else "alive"
            text = f"refusing an intruder ({src}): the key's producer is {owner} ({state})"
        self.last_foreign = f"{key}: {text}"
        if note not in self._noted and len(self._noted) < _MAX_NOTED:
            self._noted.add(note)
            log.warning("%s — further ones are only counted", self.last_foreign)
        return False

    def sources(self) -> dict[str, Source]:
        """The source each key is locked onto now."""
        with self._lock:
            return {k: Source(v.run_id, v.session_id) for k, v in self._keys.items()}
