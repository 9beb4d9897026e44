"""``triax foxglove``: the bus, live, in Foxglove or Lichtblick, through the official SDK's
WebSocket server (``foxglove.start_server``).

:class:`BridgeCore` is pure: (key, payload, receive time, encoding) → the channels and
payloads of :mod:`triax.derived` — the bus message on its key's channel (its bytes, JSON, the
model's JSON Schema; a batch on the key's channel of the batch schema, a stream end is not
shown) and the derived Foxglove channels (``/tf/…`` as the SDK's ``foxglove.FrameTransform``,
``/euler_deg/…``, ``/euler_err_deg/…``, ``/rms/<rig>``; of a batch: its samples, thinned
above 100 Hz) — the same the recorder writes into its MCAP files. It treats the bus as
hostile, like every consumer: payloads over 64 KiB, keys of another rig or without a schema,
payloads that fail their schema, or that name another rig or variant than their key are
counted and dropped; one source per key (:mod:`triax.sources`:
in a run, only its messages; the others count as ``foreign``); at most ``max_topics`` channels
(more count as ``ignored_topics``).

:class:`FoxgloveBridge` is the loop: a raw subscription to ``triax/<rig>/**``, one SDK channel
per topic (advertised to clients when its first message arrives), each message logged with its
receive time, health on ``triax/<rig>/health/foxglove``. While no client subscribes to any
channel, only one batch in :data:`UNWATCHED_EVERY` per key is handled (enough to advertise
every channel; the reference stream always, so that the error channels find their pairs; every
single message, stream end and health report too), the other batches count in ``unwatched``
and are neither decoded nor shown: a bridge nobody watches costs the pipeline little. The SDK
drops the oldest messages for a client that cannot keep up (display data only; the bus is never
slowed by a viewer).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

from triax.schemas import ALL_SCHEMAS, StreamEnd, keys, schema_for_key
from triax.schemas.base import MAX_PAYLOAD_BYTES, Batch, Message

from triax.bus import decode_payload, encoding_text
from triax.derived import Deriver, Output, bus_channel
from triax.health import SAMPLES, HealthFields, HealthReporter
from triax.sources import SourceGuard

log = logging.getLogger("triax.foxglove")
SERVICE = "foxglove"
DEFAULT_PORT = 8765
UNWATCHED_EVERY = 10  #: with no subscription: one batch in this many per key is handled
_BATCH_ENCODINGS = frozenset(encoding_text(s.BATCH) for s in ALL_SCHEMAS.values()
                             if s.BATCH is not None)


@dataclass(frozen=True)
class BridgeConfig:
    rig: str = "rig1"
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    max_topics: int = 256
    health_period_s: float = 1.0


def names_match(parts: keys.KeyParts, msg: Message) -> bool:
    """The message names the rig (and variant or service) of its key."""
    name = getattr(msg, "variant", None) or getattr(msg, "service", None)
    return msg.rig == parts.rig and (parts.name is None or name == parts.name)


class BridgeCore:
    """Bus samples of one rig → Foxglove channel messages. Not thread-safe."""

    def __init__(self, rig: str, guard: SourceGuard | None = None,
                 max_topics: int = 256) -> None:
        self.rig = rig
        self.guard = guard or SourceGuard()
        self.max_topics = max_topics
        self.deriver = Deriver()
        self.topics: set[str] = set()
        self.counters = {"received": 0, "forwarded": 0, "samples": 0, "published": 0,
                         "invalid": 0, "unknown_keys": 0, "ignored_topics": 0, "ends": 0}
        self.last_error: str | None = None

    def handle(self, key: str, payload: bytes, t_receive_ns: int,
               encoding: str | None = None) -> list[Output]:
        """``encoding``: the payload's Zenoh encoding as text (it names the form: message,
        batch or stream end); without it the key's forms are tried."""
        self.counters["received"] += 1
        parts = keys.parse(key)
        schema = schema_for_key(key)
        if parts is None or schema is None or parts.rig != self.rig:
            self.counters["unknown_keys"] += 1
            return []
        if len(payload) > MAX_PAYLOAD_BYTES:
            return self._invalid(key, f"payload of {len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
        try:
            msg = decode_payload(schema, payload, encoding)
        except ValueError as exc:
            return self._invalid(key, f"invalid {schema.SCHEMA_NAME}: "
                                 f"{str(exc).splitlines()[0]}")
        if not names_match(parts, msg):
            return self._invalid(key, "the message names another rig or name than its key")
        if not self.guard.accept(key, msg):
            return []
        if isinstance(msg, StreamEnd):
            self.counters["ends"] += 1
            return []
        self.counters["forwarded"] += 1
        if isinstance(msg, Batch):
            self.counters["samples"] += len(msg)
            bus = Output(bus_channel(key, type(msg)), payload, t_receive_ns, msg.seq[0])
        else:
            self.counters["samples"] += 1
            bus = Output(bus_channel(key, schema), payload, msg.t_host_ns, msg.seq)
        out = [bus]
        out += self.deriver.derive(key, msg, t_receive_ns)
        kept = [o for o in out if self._room_for(o.channel.topic)]
        self.counters["published"] += len(kept)
        return kept

    def _room_for(self, topic: str) -> bool:
        """Room for one more topic (a batch channel shares its key's topic)."""
        if topic in self.topics:
            return True
        if len(self.topics) >= self.max_topics:
            self.counters["ignored_topics"] += 1
            return False
        self.topics.add(topic)
        return True

    def _invalid(self, key: str, why: str) -> list[Output]:
        self.counters["invalid"] += 1
        self.last_error = f"{key}: {why}"
        return []


class _Listener:
    """Counts the clients' subscriptions (for health)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.subscriptions: set[tuple[int, int]] = set()
        self.subscribed_total = 0

    def on_subscribe(self, client, channel) -> None:
        with self.lock:
            self.subscriptions.add((client.id, channel.id))
            self.subscribed_total += 1

    def on_unsubscribe(self, client, channel) -> None:
        with self.lock:
            self.subscriptions.discard((client.id, channel.id))

    def watched(self) -> bool:
        return bool(self.subscriptions)  # a read of a set's size: no lock needed

    def counts(self) -> dict[str, int]:
        with self.lock:
            return {"subscriptions": len(self.subscriptions),
                    "clients": len({c for c, _ in self.subscriptions}),
                    "subscribed_total": self.subscribed_total}


class FoxgloveBridge:
    """The loop around :class:`BridgeCore`. ``bus`` is a :class:`triax.bus.Bus`. Raises
    ``RuntimeError`` (the SDK's) when the WebSocket server cannot listen."""

    def __init__(self, config: BridgeConfig, bus) -> None:
        import foxglove

        self.cfg = config
        self.bus = bus
        self.core = BridgeCore(config.rig, bus.guard(), config.max_topics)
        self.lock = threading.Lock()
        self.stop_event = threading.Event()
        self.listener = _Listener()
        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name=f"triax {config.rig}", host=config.host, port=config.port,
            context=self.context, server_listener=self.listener)
        self.channels: dict[tuple[str, str], object] = {}  #: by (topic, schema name)
        self.health = HealthReporter(bus, config.rig, SERVICE, self._health_fields,
                                     period_s=config.health_period_s, logger=log)
        self.health.watch(self.core.guard)
        self.sub = None
        self.state = "starting"
        self.log_errors = 0
        self.unwatched = 0  #: messages left alone while no client subscribed
        self._arrivals: dict[str, int] = {}  #: per key, while unwatched

    def _skip(self, key: str, encoding: str | None) -> bool:
        """Nobody watches: handle one batch in UNWATCHED_EVERY per key (every reference)."""
        if encoding not in _BATCH_ENCODINGS or self.listener.watched():
            return False
        arrivals = self._arrivals
        n = arrivals.get(key, 0)
        if n == 0 and len(arrivals) >= 2 * self.cfg.max_topics:
            arrivals.clear()  # a hostile bus's many keys: bounded
        arrivals[key] = n + 1
        if n % UNWATCHED_EVERY == 0 or keys.kind(key) == "reference":
            return False
        self.unwatched += 1
        return True

    @property
    def url(self) -> str:
        return f"ws://{self.cfg.host}:{self.server.port}"

    def _channel(self, spec):
        import foxglove

        ch = self.channels.get((spec.topic, spec.schema_name))
        if ch is None:
            schema = foxglove.Schema(name=spec.schema_name, encoding=spec.schema_encoding,
                                     data=spec.schema_data)
            ch = self.channels[(spec.topic, spec.schema_name)] = foxglove.Channel(
                spec.topic, schema=schema, message_encoding=spec.message_encoding,
                context=self.context, metadata=dict(spec.metadata))
        return ch

    def _on_sample(self, key: str, payload: bytes, encoding: str | None = None) -> None:
        t = time.time_ns()
        with self.lock:
            if self._skip(key, encoding):
                return
            for out in self.core.handle(key, payload, t, encoding):
                try:
                    self._channel(out.channel).log(out.data, log_time=t)
                except Exception as exc:  # noqa: BLE001 — a viewer never stops the bridge
                    self.log_errors += 1
                    self.core.last_error = f"{out.channel.topic}: {exc!r}"

    def _health_fields(self) -> HealthFields:
        with self.lock:
            c = dict(self.core.counters)
            c["channels"] = len(self.channels)
            c["publish_errors"] = self.log_errors
            c["unwatched"] = self.unwatched
            err = self.core.last_error
        if err is not None and err != self.health.last_error:
            self.health.error(err, err.split(":", 1)[0])
        sub = self.sub
        if sub is not None:
            c["invalid"] += sub.too_large
            c["handler_errors"] = sub.handler_errors
        c.update(self.listener.counts())
        return HealthFields(self.state, c, {SAMPLES: c["samples"],
                                            "published": c["published"]})

    def run(self) -> None:
        self.sub = self.bus.subscribe_raw(f"{keys.PREFIX}/{self.cfg.rig}/**", self._on_sample,
                                          with_encoding=True)
        self.state = "running"
        self.health.report()
        try:
            while not self.stop_event.wait(0.1):
                self.health.tick()
        finally:
            self.sub.close()
            self.server.stop()
            self.state = "stopped"
            self.health.report(final=True)

    def stop(self) -> None:
        self.stop_event.set()
