"""``triax foxglove``: the bus, live, in Foxglove or Lichtblick, through the official SDK's
WebSocket server (``foxglove.start_server``).

:class:`BridgeCore` is pure: (key, payload, receive time) → the channels and payloads of
:mod:`triax.derived` — the bus message on its key's channel (its bytes: a data stream's batch
in CDR with its ``.msg`` definitions, anything else JSON with the model's JSON Schema; a stream
end is not shown) and the derived Foxglove channels (``/tf/…`` as the SDK's
``foxglove.FrameTransform``, ``/euler_deg/…``, ``/euler_err_deg/…``, ``/rms/<rig>``, from the
evaluator's error stream and statistics) — the same the recorder writes into its MCAP files.
Every payload goes through the bus's one receive path (:class:`triax.bus.Receiver`: size,
the codec's or the schema's checks, the names the message gives against its key, one source
per key — in a run only its messages, the others count as ``foreign``); keys of other rigs or
without a schema count in ``unknown_keys``; at most ``max_topics`` channels (more count as
``ignored_topics``).

:class:`FoxgloveBridge` is the loop (:class:`triax.flow.Service`): it subscribes to what a
viewer drawing at 25–60 Hz needs (:func:`viewer_keys`: the thinned error stream, statistics,
health, magcal, filter states — not the full-rate data; ``--full-rate`` for everything), one
SDK channel per topic (advertised to clients when its first message arrives), each message
logged with its receive time, health on ``triax/<rig>/health/foxglove``. Its queue drops (and
counts, ``dropped``) what does not fit, and the SDK drops the oldest messages for a client
that cannot keep up: a viewer never slows the bus.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

from triax.schemas import StreamEnd, keys, schema_for_key
from triax.schemas.codec import Columns

from triax.bus import Receiver
from triax.derived import Deriver, Output, batch_channel, bus_channel
from triax.flow import Service
from triax.health import SAMPLES, HealthFields
from triax.sources import SourceGuard

log = logging.getLogger("triax.foxglove")
SERVICE = "foxglove"
DEFAULT_PORT = 8765


@dataclass(frozen=True)
class BridgeConfig:
    rig: str = "rig1"
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    max_topics: int = 256
    health_period_s: float = 1.0
    #: also forward the full-rate data streams (imu, encoder, reference, attitude)
    full_rate: bool = False


def viewer_keys(rig: str, full_rate: bool = False) -> list[str]:
    """What a viewer drawing at 25–60 Hz subscribes to: the evaluator's thinned error
    stream, the statistics, health, the magnetometer calibration and the filter states —
    not every full-rate sample (``full_rate``: everything of the rig)."""
    if full_rate:
        return [f"{keys.PREFIX}/{rig}/**"]
    return [keys.error(rig, "*"), keys.evaluation(rig, "*"), keys.health(rig, "*"),
            keys.magcal(rig), keys.filter_state(rig, "*")]


class BridgeCore:
    """Bus samples of one rig → Foxglove channel messages. Not thread-safe."""

    def __init__(self, rig: str, guard: SourceGuard | None = None,
                 max_topics: int = 256) -> None:
        self.rig = rig
        self.receiver = Receiver(guard or SourceGuard(), name=SERVICE)
        self.guard = self.receiver.guard
        self.max_topics = max_topics
        self.deriver = Deriver()
        self.topics: set[str] = set()
        self.counters = {"received": 0, "forwarded": 0, "samples": 0, "published": 0,
                         "invalid": 0, "unknown_keys": 0, "ignored_topics": 0, "ends": 0}
        self.last_error: str | None = None

    def handle(self, key: str, payload: bytes, t_receive_ns: int,
               encoding: str | None = None) -> list[Output]:
        """One payload (the bus's one receive path, :class:`triax.bus.Receiver`) → the
        channel messages to log. ``encoding`` (the sender's claim) is not needed."""
        self.counters["received"] += 1
        parts = keys.parse(key)
        schema = schema_for_key(key)
        if parts is None or schema is None or parts.rig != self.rig:
            self.counters["unknown_keys"] += 1
            return []
        invalid = self.receiver.invalid
        msg = self.receiver.receive(key, payload, schema)
        if msg is None:
            if self.receiver.invalid != invalid:
                self.counters["invalid"] += 1
                self.last_error = self.receiver.last_invalid
            return []
        if isinstance(msg, StreamEnd):
            self.counters["ends"] += 1
            return []
        self.counters["forwarded"] += 1
        if isinstance(msg, Columns):
            self.counters["samples"] += len(msg)
            bus = Output(batch_channel(key, msg.layout), payload, t_receive_ns,
                         int(msg.seq[0]))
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


class FoxgloveBridge(Service):
    """The loop around :class:`BridgeCore` (:class:`triax.flow.Service`: raw subscriptions
    into a bounded queue that drops and counts what does not fit — a viewer never slows the
    bus). ``bus`` is a :class:`triax.bus.Bus`. Raises ``RuntimeError`` (the SDK's) when the
    WebSocket server cannot listen."""

    name = SERVICE
    batch_samples = 256

    def __init__(self, config: BridgeConfig, bus) -> None:
        import foxglove

        super().__init__(bus, config.rig, queue_samples=4096, block=False,
                         health_period_s=config.health_period_s, logger=log)
        self.cfg = config
        self.core = BridgeCore(config.rig, bus.guard(), config.max_topics)
        self.lock = threading.Lock()
        self.listener = _Listener()
        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name=f"triax {config.rig}", host=config.host, port=config.port,
            context=self.context, server_listener=self.listener)
        self.channels: dict[tuple[str, str], object] = {}  #: by (topic, schema name)
        self.health.watch(self.core.guard)
        self.log_errors = 0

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

    def setup(self) -> None:
        for key in viewer_keys(self.cfg.rig, self.cfg.full_rate):
            self.subscribe_raw(key)

    def process(self, items: list) -> None:
        with self.lock:
            for t, key, payload in items:
                for out in self.core.handle(key, payload, t):
                    try:
                        self._channel(out.channel).log(out.data, log_time=t)
                    except Exception as exc:  # noqa: BLE001 — a viewer never stops it
                        self.log_errors += 1
                        self.core.last_error = f"{out.channel.topic}: {exc!r}"

    def fields(self) -> HealthFields:
        with self.lock:
            c = dict(self.core.counters)
            c["channels"] = len(self.channels)
            c["publish_errors"] = self.log_errors
            err = self.core.last_error
        if err is not None and err != self.health.last_error:
            self.health.error(err, err.split(":", 1)[0])
        c["invalid"] += sum(s.too_large for s in self.subs)
        c["handler_errors"] = sum(s.handler_errors for s in self.subs)
        c.update(self.listener.counts())
        return HealthFields(self.state, c, {SAMPLES: c["samples"],
                                            "published": c["published"]})

    def finish(self) -> None:
        self.server.stop()
