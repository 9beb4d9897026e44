"""The bus: the one module that knows Zenoh's API.

- :class:`BusSettings` — how to open a session: peer mode, multicast scouting off, explicit
  endpoints. From CLI flags (``--connect``/``--listen``, see :func:`add_bus_arguments`) or the
  environment (``TRIAX_ZENOH_CONNECT`` / ``TRIAX_ZENOH_LISTEN``, comma-separated endpoints).
- :func:`open_bus` → :class:`Bus` with typed :meth:`Bus.publisher` / :meth:`Bus.subscribe`
  (and :meth:`Bus.subscribe_raw` for consumers that keep the bytes, through :class:`Receiver`).
- Key expressions are spelled in :mod:`triax.schemas.keys` (re-exported here as ``keys``).
- :func:`open_router` → a :class:`Bus` whose session is a Zenoh router (``triax router``).

Sources: a bus has a :class:`~triax.sources.Source` — the run id (``--run-id`` /
``TRIAX_RUN_ID``, given by ``triax up`` to all its services) and this session's id. Every
message a :class:`TypedPublisher` sends carries it (``run_id``, ``session_id``), and every
:class:`TypedSubscriber` applies a :class:`~triax.sources.SourceGuard`: messages of another run,
or of a second producer on one key, are refused and counted (``foreign``).

Default (no endpoints given): loopback only. The first session on the host listens on
``tcp/127.0.0.1:7447``; later ones find that port busy and connect to it instead (gossip then
introduces the peers to each other). For other hosts, or a router, pass endpoints.

Data topics are published reliably with blocking congestion control, so a slow subscriber slows
the publisher instead of losing samples. A data stream's samples travel as batches in the wire
codec (:mod:`triax.schemas.codec`, CDR), everything else as its model's JSON. Every consumer
receives through :class:`Receiver`, the one receive path: a payload that fails (larger than
``MAX_PAYLOAD_BYTES``, not a valid batch or message of the key's schema, a field out of its
bounds, naming another rig or variant than its key) is counted and logged once per kind of
error, and never stops the subscriber.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import zenoh
from pydantic import ValidationError

from triax.schemas import StreamEnd, codec, keys, schema_for_key
from triax.schemas.base import (
    MAX_NAME_LEN,
    MAX_PAYLOAD_BYTES,
    MAX_SEQ,
    Message,
    Schema,
)
from triax.schemas.codec import Columns
from triax.sources import Liveness, Source, SourceGuard

__all__ = ["Bus", "BusError", "BusSettings", "Columns", "Publisher", "RawSubscription",
           "Receiver", "RouterError", "TypedPublisher", "TypedSubscriber", "add_bus_arguments",
           "encoding_text", "error_text", "is_data", "keys", "open_bus", "open_router"]

log = logging.getLogger("triax.bus")

ENV_CONNECT = "TRIAX_ZENOH_CONNECT"
ENV_LISTEN = "TRIAX_ZENOH_LISTEN"
ENV_CONFIG = "TRIAX_ZENOH_CONFIG"
ENV_MODE = "TRIAX_ZENOH_MODE"
ENV_RUN_ID = "TRIAX_RUN_ID"
ENV_AUTH = "TRIAX_ZENOH_AUTH"  # a file "user:password" (triax up writes one per service)
ENV_VARIANTS = "TRIAX_VARIANTS"  # the run's variants: estimates of others are refused
MODES = ("peer", "client", "router")
DEFAULT_LOOPBACK_ENDPOINT = "tcp/127.0.0.1:7447"

M = TypeVar("M", bound=Message)
_MAX_SOURCES = 256  # (key, session) pairs a subscription counts samples of


def _split(text: str | None) -> list[str]:
    return [e.strip() for e in (text or "").split(",") if e.strip()]


@dataclass(frozen=True)
class BusSettings:
    """Session settings. Empty ``connect`` and ``listen`` (and no config file) mean the loopback
    default.

    ``config_file`` is a Zenoh JSON5 configuration (TLS, access control, …: see
    ``deploy/zenoh/``) in which ``${VAR}`` is expanded from the environment; it is the base, and
    endpoints or a mode given explicitly override it.
    """

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str | None = None
    multicast_scouting: bool = False
    config_file: str | None = None
    run_id: str = ""  #: the run this process belongs to ("" outside a run)
    connect_timeout_s: float | None = None  #: give up opening after this long (probes)
    auth_file: str | None = None  #: the user and password this session shows the router
    variants: tuple[str, ...] | None = None  #: the run's variants (None: any)
    #: it puts data (ingest, estimator, evaluator, replay): a local run's read-only
    #: credentials would silently drop every put, so they are refused instead of taken
    produces: bool = False

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"Zenoh mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.run_id and not (len(self.run_id) <= MAX_NAME_LEN
                                and keys.is_name(self.run_id)):
            raise ValueError(f"run id must be at most {MAX_NAME_LEN} letters, digits, '_', "
                             f"'-' or '.', got {self.run_id!r}")

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None) -> BusSettings:
        env = os.environ if environ is None else environ
        return cls(connect=tuple(_split(env.get(ENV_CONNECT))),
                   listen=tuple(_split(env.get(ENV_LISTEN))),
                   mode=env.get(ENV_MODE) or None,
                   config_file=env.get(ENV_CONFIG) or None,
                   run_id=env.get(ENV_RUN_ID) or "",
                   auth_file=env.get(ENV_AUTH) or None,
                   variants=tuple(_split(env.get(ENV_VARIANTS))) or None)

    @classmethod
    def from_args(cls, args: argparse.Namespace, environ: dict[str, str] | None = None,
                  produces: bool = False) -> BusSettings:
        """Flags win over the environment."""
        env = cls.from_env(environ)
        connect = tuple(getattr(args, "connect", None) or ()) or env.connect
        listen = tuple(getattr(args, "listen", None) or ()) or env.listen
        mode = getattr(args, "zenoh_mode", None) or env.mode
        config_file = getattr(args, "zenoh_config", None) or env.config_file
        run_id = getattr(args, "run_id", None) or env.run_id
        auth_file = getattr(args, "zenoh_auth", None) or env.auth_file
        return cls(connect=connect, listen=listen, mode=mode, config_file=config_file,
                   run_id=run_id, auth_file=auth_file, variants=env.variants,
                   produces=produces)

    @property
    def explicit(self) -> bool:
        """Anything given, so that the loopback default does not apply."""
        return bool(self.connect or self.listen or self.config_file or self.auth_file)

    def zenoh_config(self, listen: Sequence[str] | None = None,
                     connect: Sequence[str] | None = None) -> zenoh.Config:
        if self.config_file:
            if not os.path.isfile(self.config_file):
                raise FileNotFoundError(f"Zenoh configuration {self.config_file} not found")
            # ${VAR} references (certificate folders, hosts) are expanded from the environment
            with open(self.config_file, encoding="utf-8") as fh:
                cfg = zenoh.Config.from_json5(os.path.expandvars(fh.read()))
        else:
            cfg = zenoh.Config()
            cfg.insert_json5("mode", json.dumps(self.mode or "peer"))
            cfg.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        if self.config_file and self.mode:
            cfg.insert_json5("mode", json.dumps(self.mode))
        listen = self.listen if listen is None else listen
        connect = self.connect if connect is None else connect
        if listen or not self.config_file:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect or not self.config_file:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if self.connect_timeout_s is not None:
            cfg.insert_json5("connect/timeout_ms", json.dumps(int(self.connect_timeout_s * 1000)))
        from triax.credentials import read_auth, reader_auth

        auth_file = self.auth_file or (None if self.produces else reader_auth(connect))
        if auth_file:
            user, password = read_auth(auth_file)
            cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": user,
                                                                   "password": password}))
        return cfg


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """``--connect`` / ``--listen`` (repeatable); defaults from the environment."""
    group = parser.add_argument_group("bus (Zenoh)")
    group.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help=f"Zenoh endpoint to connect to, e.g. tcp/10.0.0.2:7447 "
                       f"(repeatable; default ${ENV_CONNECT})")
    group.add_argument("--listen", action="append", metavar="ENDPOINT",
                       help=f"Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 "
                       f"(repeatable; default ${ENV_LISTEN})")
    group.add_argument("--zenoh-config", metavar="FILE",
                       help=f"Zenoh JSON5 configuration (TLS, access control; see deploy/zenoh/); "
                       f"--connect/--listen override its endpoints (default ${ENV_CONFIG})")
    group.add_argument("--zenoh-mode", choices=MODES,
                       help=f"Zenoh session mode (default peer, or the config file's; "
                       f"${ENV_MODE})")
    group.add_argument("--zenoh-auth", metavar="FILE",
                       help=f"a file 'user:password' to authenticate to the router with (triax "
                       f"up writes one per service; readers find a local run's by its port, a "
                       f"verb that puts data needs one there; default ${ENV_AUTH})")
    group.add_argument("--run-id", metavar="RUN",
                       help=f"the run this process belongs to: it stamps its messages with it "
                       f"and takes only messages of that run (default ${ENV_RUN_ID}; triax up "
                       f"sets it for its services and prints it)")


def _open_session(settings: BusSettings) -> zenoh.Session:
    if settings.explicit:
        return zenoh.open(settings.zenoh_config())
    try:
        return zenoh.open(settings.zenoh_config(listen=[DEFAULT_LOOPBACK_ENDPOINT], connect=[]))
    except zenoh.ZError:
        # Someone on this host already listens there: join them.
        return zenoh.open(settings.zenoh_config(listen=["tcp/127.0.0.1:0"],
                                                connect=[DEFAULT_LOOPBACK_ENDPOINT]))


def _encoding(schema: type[Schema]) -> zenoh.Encoding:
    """A data stream's batch: CDR named by its ROS type; anything else: JSON named by its
    schema id."""
    lay = codec.LAYOUTS.get(schema.SCHEMA_NAME)
    if lay is not None:
        return zenoh.Encoding.APPLICATION_CDR.with_schema(lay.ros_name)
    return zenoh.Encoding.APPLICATION_JSON.with_schema(schema.schema_id())


def encoding_text(schema: type[Schema]) -> str:
    """The Zenoh encoding of a schema as text (``application/cdr;triax_msgs/msg/ImuBatch``,
    ``application/json;triax.StreamEnd/1``)."""
    return str(_encoding(schema))


def is_data(schema: type[Schema] | None) -> bool:
    """A data stream's message (it travels as a batch in the wire codec)."""
    return schema is not None and getattr(schema, "BATCH", None) is not None and \
        schema.BATCH.SCHEMA_NAME in codec.LAYOUTS


class Publisher(Generic[M]):
    """Publishes one schema on one key, stamped with the bus's source. A data stream's
    (``is_data``) samples go out as batches in the wire codec (:mod:`triax.schemas.codec`):
    :class:`~triax.schemas.codec.Columns`, a pydantic batch or a single message (a batch of
    one) — and its :class:`StreamEnd` (:meth:`end`) as JSON; any other schema as its JSON.

    ``sent`` counts messages, ``samples`` the samples in them, ``next_seq`` is the seq after
    the last sample sent."""

    def __init__(self, publisher: zenoh.Publisher, schema: type[M], key: str,
                 source: Source | None = None, ends: dict | None = None):
        self._pub = publisher
        self._ends = ends  # the session's record of the stream ends it published (key → end)
        self.schema = schema
        self.key = key
        self.source = source or Source()
        self.data = is_data(schema)
        self._batch_encoding = _encoding(schema.BATCH) if self.data else None
        self._json_encoding = _encoding(schema)
        self._end_encoding = _encoding(StreamEnd)
        self.sent = 0
        self.samples = 0
        self.next_seq = 0

    def put(self, message):
        """Publish columns, a batch or a message; returns it as sent, with this bus's source
        (a message as the message; a batch as columns)."""
        src = self.source
        if isinstance(message, Message) and \
                (message.session_id != src.session_id or message.run_id != src.run_id):
            message = message.model_copy(update=src.fields)
        if self.data:
            cols = codec.as_columns(message)
            if cols.layout.sample is not self.schema:
                raise TypeError(f"{self.key} carries {self.schema.__name__}, not "
                                f"{cols.layout.sample.__name__}")
            if cols.session_id != src.session_id or cols.run_id != src.run_id:
                cols = cols.replace(run_id=src.run_id, session_id=src.session_id)
            self._pub.put(codec.encode(cols), encoding=self._batch_encoding)
            n = len(cols)
            self.sent += 1
            self.samples += n
            self.next_seq = int(cols.seq[-1]) + 1
            return message if isinstance(message, Message) else cols
        if type(message) is not self.schema:
            raise TypeError(f"{self.key} carries {self.schema.__name__}, not "
                            f"{type(message).__name__}")
        self._pub.put(message.model_dump_json(), encoding=self._json_encoding)
        self.sent += 1
        self.samples += 1
        self.next_seq = message.seq + 1
        return message

    def wait_matched(self, timeout_s: float) -> bool:
        """Wait until Zenoh knows a subscriber matching this publisher (at most ``timeout_s``):
        what a publisher declared a moment ago puts before the subscribers' declarations
        reach it goes nowhere. True when matched."""
        deadline = time.monotonic() + timeout_s
        while not self._pub.matching_status.matching:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def end(self, rig: str | None = None) -> StreamEnd:
        """Publish the end of this stream: what this session sent on the key. Only a data
        stream has one: on any other key the receivers take the payload for the key's message
        (and count it invalid), so asking for it there is an error (TypeError)."""
        if not self.data:
            raise TypeError(f"{self.key} carries {self.schema.__name__}, not a data stream: "
                            "it has no stream end")
        parts = keys.parse(self.key)
        msg = StreamEnd(rig=rig or (parts.rig if parts else "unknown"), **self.source.fields,
                        t_host_ns=time.time_ns(), samples=self.samples,
                        next_seq=min(self.next_seq, MAX_SEQ))
        self._pub.put(msg.model_dump_json(), encoding=self._end_encoding)
        if self._ends is not None:
            self._ends[self.key] = msg
        return msg

    def close(self) -> None:
        self._pub.undeclare()


TypedPublisher = Publisher  # the name callers know


def _names_match(parts: keys.KeyParts | None, rig: str, name: str | None) -> bool:
    """A message names the rig (and variant or service) of its key (a key outside triax's
    scheme: not checked)."""
    return parts is None or (rig == parts.rig and (parts.name is None or name == parts.name))


class Receiver:
    """The one receive path of every consumer (typed subscriptions, the recorder, the
    Foxglove bridge): a payload of a key → its decoded message, or None — counted, never
    raising.

    In order: the size (:data:`MAX_PAYLOAD_BYTES`); the form — a data key (``imu`` …) carries
    batches in the wire codec, checked once against the model's bounds
    (:func:`triax.schemas.codec.decode` → :class:`~triax.schemas.codec.Columns`) and JSON
    stream ends; any other key its schema's JSON (pydantic); the rig (and variant or service)
    the message names must be its key's; the source, by ``guard`` (None: every source);
    counting (``received`` samples, ``taken`` per (key, session) for the stream-end
    acknowledgements, ``ends``). ``invalid`` counts what fails, per kind in
    ``invalid_by_kind`` (each kind logged once); ``foreign`` is the guard's."""

    def __init__(self, guard: SourceGuard | None = None, *, name: str = "") -> None:
        self.guard = guard
        self.name = name
        self.received = 0
        self.ends = 0
        self.invalid = 0
        self.invalid_by_kind: dict[str, int] = {}
        self.taken: dict[tuple[str, str], int] = {}  #: (key, session) → samples taken
        self.last_invalid: str | None = None
        self._lock = threading.Lock()

    @property
    def foreign(self) -> int:
        return self.guard.foreign if self.guard is not None else 0

    def _count_invalid(self, key: str, kind: str, detail: str) -> None:
        with self._lock:
            self.invalid += 1
            n = self.invalid_by_kind.get(kind, 0)
            if n or len(self.invalid_by_kind) < _MAX_SOURCES:
                self.invalid_by_kind[kind] = n + 1
            self.last_invalid = f"{key}: {detail}"[:1000]
        if n == 0:
            log.warning("%s: dropping payload (%s): %s — further ones of this kind are only "
                        "counted", key, kind, detail)

    def receive(self, key: str, payload, schema: type[Message] | None = None):
        """The payload (bytes) of ``key`` decoded — columns, a stream end or a message — or
        None (invalid or foreign: counted). ``schema``: the key's message schema (default:
        :func:`schema_for_key`)."""
        if len(payload) > MAX_PAYLOAD_BYTES:
            self._count_invalid(key, "too_large", f"payload of {len(payload)} bytes > "
                                f"{MAX_PAYLOAD_BYTES}")
            return None
        if schema is None:
            schema = schema_for_key(key)
            if schema is None:
                self._count_invalid(key, "unknown_key", "no schema for this key")
                return None
        parts = keys.parse(key)
        data = is_data(schema)
        form = StreamEnd if data else schema
        try:
            if payload[:1] == b"{":  # JSON: a stream end on a data key, else the message
                msg = form.from_json(payload)
                name = getattr(msg, "variant", None) or getattr(msg, "service", None)
            elif data:
                form = Columns
                msg = codec.decode(payload, schema)
                name = msg.shared.get("variant")
            else:
                raise codec.WireError(f"{schema.SCHEMA_NAME} travels as JSON")
        except ValidationError as exc:
            errors = exc.errors()
            first = errors[0] if errors else {"type": "unknown", "loc": ()}
            loc = ".".join(str(p) for p in first.get("loc", ()))
            self._count_invalid(key, f"{first['type']}:{loc}",
                                f"invalid {form.SCHEMA_NAME}: {str(exc).splitlines()[0]}")
            return None
        except Exception as exc:  # noqa: BLE001 — nothing may stop the subscriber
            what = schema.BATCH.SCHEMA_NAME if form is Columns else form.SCHEMA_NAME
            self._count_invalid(key, type(exc).__name__, f"invalid {what}: {exc}")
            return None
        if form is not StreamEnd and not _names_match(parts, msg.rig, name):
            self._count_invalid(key, "names", "the message names another rig or name than "
                                "its key")
            return None
        if self.guard is not None and not self.guard.accept(key, msg.run_id, msg.session_id):
            return None
        if form is StreamEnd:
            self.ends += 1
            return msg
        n = len(msg) if form is Columns else 1
        src = (key, msg.session_id)
        taken = self.taken
        if src in taken or len(taken) < _MAX_SOURCES:
            taken[src] = taken.get(src, 0) + n
        self.received += n
        return msg

    def taken_from(self, key: str, end: StreamEnd) -> int:
        """The samples taken on ``key`` from the session that ``end`` ends."""
        return self.taken.get((key, end.session_id), 0)


class TypedSubscriber(Generic[M]):
    """Hands over what :class:`Receiver` accepts on one key (``key`` may be a wildcard).

    ``batches=False``: ``callback(message)`` per sample (a batch is handed over sample by
    sample, as pydantic messages: slow, for tools); ``batches=True`` or ``"as-sent"``:
    ``callback(columns)`` with each batch as :class:`~triax.schemas.codec.Columns` (a slow
    key's message as itself). A stream end goes to ``on_end(key, end, taken)`` (when given)
    in order with the data, ``taken`` = the samples this subscription took on that key from
    that end's session (also kept: :attr:`taken`).

    Counters: ``received`` (valid samples), ``invalid``, ``foreign`` (refused by the guard),
    ``handler_errors`` (exceptions of the callback). None of these stop the subscriber.
    ``guard=None`` takes every source (tools that show them all).
    """

    def __init__(self, schema: type[M], key: str, callback: Callable, guard: SourceGuard
                 | None = None, *, batches: bool | str = False,
                 on_end: Callable[[str, StreamEnd, int], None] | None = None):
        self.schema = schema
        self.key = key
        self._callback = callback
        self._batches = bool(batches)
        self._on_end = on_end
        self.receiver = Receiver(guard, name=key)
        self.guard = guard
        self.handler_errors = 0
        self._sub: zenoh.Subscriber | None = None

    received = property(lambda self: self.receiver.received)
    invalid = property(lambda self: self.receiver.invalid)
    invalid_by_kind = property(lambda self: self.receiver.invalid_by_kind)
    ends = property(lambda self: self.receiver.ends)
    taken = property(lambda self: self.receiver.taken)

    @property
    def foreign(self) -> int:
        return self.receiver.foreign

    @property
    def intruders(self) -> int:
        return self.guard.intruders if self.guard is not None else 0

    @property
    def handovers(self) -> int:
        return self.guard.handovers if self.guard is not None else 0

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload
        if len(payload) > MAX_PAYLOAD_BYTES:  # not even copied out of Zenoh
            self.receiver._count_invalid(self.key, "too_large",
                                         f"payload of {len(payload)} bytes")
            return
        key = str(sample.key_expr)
        self.deliver(key, self.receiver.receive(key, payload.to_bytes(), self.schema))

    def deliver(self, key: str, msg) -> None:
        """Hand a received message over (``None``: nothing)."""
        if msg is None:
            return
        try:
            if type(msg) is StreamEnd:
                if self._on_end is not None:
                    self._on_end(key, msg, self.receiver.taken_from(key, msg))
            elif type(msg) is not Columns or self._batches:
                self._callback(msg)
            else:
                for one in msg.messages():
                    self._callback(one)
        except Exception as exc:  # noqa: BLE001
            self.handler_errors += 1
            self.receiver._count_invalid(key, f"handler:{type(exc).__name__}", repr(exc))
            self.receiver.invalid -= 1  # a handler's failure is not an invalid payload

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


class RawSubscription:
    """A subscription that hands over ``(key, payload bytes)`` — and the payload's encoding as
    text with ``with_encoding``; see :meth:`Bus.subscribe_raw`. Payloads over
    ``MAX_PAYLOAD_BYTES`` are counted in ``too_large`` and not handed over."""

    def __init__(self, key_expr: str, callback: Callable, with_encoding: bool = False):
        self.key_expr = key_expr
        self._callback = callback
        self._with_encoding = with_encoding
        self.received = 0
        self.too_large = 0
        self.handler_errors = 0
        self._sub: zenoh.Subscriber | None = None

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.received += 1
        if len(sample.payload) > MAX_PAYLOAD_BYTES:
            self.too_large += 1
            return
        try:
            if self._with_encoding:
                self._callback(str(sample.key_expr), sample.payload.to_bytes(),
                               str(sample.encoding))
            else:
                self._callback(str(sample.key_expr), sample.payload.to_bytes())
        except Exception as exc:  # noqa: BLE001 — nothing may stop the subscriber
            self.handler_errors += 1
            if self.handler_errors == 1:
                log.warning("%s: handler failed: %r — further failures are only counted",
                            self.key_expr, exc)

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None


@dataclass
class Bus:
    """An open Zenoh session with typed publish/subscribe."""

    session: zenoh.Session
    settings: BusSettings = field(default_factory=BusSettings)

    def __post_init__(self) -> None:
        self.source = Source(self.settings.run_id, str(self.session.info.zid()))
        self.liveness = Liveness()
        self._live = _declare_liveliness(self.session, self.source.session_id, self.liveness)
        #: the stream ends this session published (key → StreamEnd): its health reports them
        self.ends: dict[str, StreamEnd] = {}

    def publisher(self, schema: type[M], key: str, *, data: bool = True) -> TypedPublisher[M]:
        """``data=True``: reliable, blocking congestion control (no silent drops).
        ``data=False`` (health and other status): drop under congestion rather than block.
        ``schema`` may be a batch schema: the publisher is its message's (and carries both)."""
        schema = getattr(schema, "SAMPLE", schema)
        pub = self.session.declare_publisher(
            key,
            encoding=_encoding(schema.BATCH if is_data(schema) else schema),
            congestion_control=(zenoh.CongestionControl.BLOCK if data
                                else zenoh.CongestionControl.DROP),
            reliability=zenoh.Reliability.RELIABLE,
        )
        return TypedPublisher(pub, schema, key, self.source, self.ends)

    def guard(self) -> SourceGuard:
        """A source guard for this bus's run, its variants and the sessions alive on it (see
        :mod:`triax.sources`)."""
        return SourceGuard(self.settings.run_id, liveness=self.liveness,
                           variants=self.settings.variants)

    def subscribe(self, schema: type[M], key: str, callback: Callable, *,
                  all_sources: bool = False, batches: bool | str = False,
                   on_end: Callable[[str, StreamEnd, int], None] | None = None
                  ) -> TypedSubscriber[M]:
        """Valid messages of this run's source on ``key`` (a guard of its own per
        subscription); ``all_sources=True`` hands over every source's. ``batches=True``: the
        callback takes batches (:class:`TypedSubscriber`); ``on_end`` takes stream ends."""
        sub = TypedSubscriber(schema, key, callback, None if all_sources else self.guard(),
                              batches=batches, on_end=on_end)
        sub._sub = self.session.declare_subscriber(key, sub._on_sample)
        return sub

    def subscribe_raw(self, key_expr: str, callback: Callable, *,
                      with_encoding: bool = False) -> RawSubscription:
        """Every sample matching ``key_expr`` (e.g. ``"triax/**"``) as ``callback(key,
        payload)`` (``callback(key, payload, encoding)`` with ``with_encoding``),
        unvalidated (recorders, tools). Callback exceptions are counted in
        ``handler_errors`` and never stop the subscription."""
        sub = RawSubscription(key_expr, callback, with_encoding)
        sub._sub = self.session.declare_subscriber(key_expr, sub._on_sample)
        return sub

    def put_raw(self, key: str, payload: bytes) -> None:
        """Publish raw bytes (tests of the validation path; tools)."""
        self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def close(self) -> None:
        self.session.close()  # and with it the token and its subscriber (self._live)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _declare_liveliness(session: zenoh.Session, session_id: str, liveness: Liveness) -> list:
    """This session's liveliness token (lost when the process dies or its link is cut), and a
    subscriber that keeps ``liveness`` up to date with every session's token. A router that
    refuses the token (access control) leaves the guards on the silence rule."""
    prefix = f"{keys.PREFIX}/live/"

    def on_token(sample: zenoh.Sample) -> None:
        session = str(sample.key_expr)[len(prefix):]
        if keys.is_name(session) and len(session) <= MAX_NAME_LEN:
            liveness.update(session, sample.kind == zenoh.SampleKind.PUT)

    liveliness = session.liveliness()
    return [liveliness.declare_token(keys.live(session_id)),
            liveliness.declare_subscriber(keys.live("*"), on_token, history=True)]


class BusError(RuntimeError):
    """A session could not be opened; the text is Zenoh's, cleaned by :func:`error_text`."""


#: What Zenoh appends to its error texts: `` at /root/.cargo/git/…/orchestrator.rs:447.``
_RUST_SOURCE = re.compile(r"\s*\bat (?:/|[A-Za-z]:\\)\S*?\.rs:\d+(?::\d+)?\.?")


def error_text(exc: BaseException) -> str:
    """An error's first line as a user should read it: without the Rust source location
    Zenoh's errors carry (the one place that strips it: for the bus errors here, the CLI's
    catch-all and the router)."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return _RUST_SOURCE.sub("", text).strip()


def open_bus(settings: BusSettings | None = None) -> Bus:
    """Raises :class:`BusError` when Zenoh cannot open the session (an endpoint unreachable or
    invalid, a TLS handshake refused)."""
    from triax.credentials import CredentialError

    settings = settings or BusSettings.from_env()
    refusal = _stray_producer(settings)
    if refusal:
        raise BusError(refusal)
    try:
        return Bus(_open_session(settings), settings)
    except zenoh.ZError as exc:
        raise BusError(error_text(exc)) from exc
    except CredentialError as exc:
        raise BusError(str(exc)) from None


def _stray_producer(settings: BusSettings) -> str | None:
    """Why a producer without credentials must not join a local run's bus: its router would
    take the session and drop every put (no password of that run's may put data)."""
    from triax.credentials import reader_auth

    if not settings.produces or settings.auth_file or settings.config_file:
        return None
    for ep in settings.connect:
        if reader_auth([ep]):
            return (f"{ep} is the bus of a local triax up run, whose router takes data only "
                    "from that run's services; pass --zenoh-auth with one of its services' "
                    "credentials, or start a run of your own on other ports")
    return None


class RouterError(BusError):
    """The router could not start with these settings (e.g. its port is taken)."""


def open_router(settings: BusSettings) -> Bus:
    """A Zenoh router listening on ``settings.listen`` (default the loopback endpoint) or as
    its configuration file says; :class:`RouterError` when it cannot listen."""
    listen = settings.listen or (() if settings.config_file else (DEFAULT_LOOPBACK_ENDPOINT,))
    cfg = BusSettings(listen=listen, config_file=settings.config_file).zenoh_config()
    cfg.insert_json5("mode", json.dumps("router"))
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise RouterError(error_text(exc)) from None
    return Bus(session, BusSettings(listen=listen, config_file=settings.config_file,
                                    mode="router", run_id=settings.run_id))
