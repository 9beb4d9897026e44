"""Flow control inside a service — the bounded queue between the bus's threads and the service
— and :class:`Service`, the one skeleton every service runs on (subscribe → queue → drain →
core → publish, stream-end acknowledgements, health, final report).

Zenoh calls a subscription's callback on its own threads; the estimator, the evaluator and the
dashboard only put what arrives into a :class:`BoundedQueue` there, and one service thread
takes it out in order. The queue is bounded in *samples* (a batch weighs its samples), so
memory is bounded however the load comes:

- data consumers (estimator, evaluator) put with ``block=True``: when the service falls
  behind, the callback waits, Zenoh stops reading, and the blocking congestion control of the
  data topics slows the producer — nothing is dropped;
- a display-only consumer (the dashboard) puts with ``block=False``: what does not fit is
  dropped and counted (``dropped``).

``depth`` (samples queued now), ``peak`` and :meth:`take_lag_s` (the longest any item waited
since the last call, or the oldest still waiting) are what health reports as ``queued``,
``queued_peak`` and ``lag_ms``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable


class BoundedQueue:
    """A FIFO of at most ``capacity`` samples (an item weighs ``weight`` samples; one item
    heavier than the capacity is admitted when the queue is empty). Thread-safe."""

    def __init__(self, capacity: int, clock: Callable[[], float] = time.monotonic) -> None:
        if capacity < 1:
            raise ValueError("capacity must be at least 1")
        self.capacity = capacity
        self._clock = clock
        self._items: deque[tuple[float, int, object]] = deque()
        self._cond = threading.Condition()
        self.depth = 0  #: samples queued now
        self.peak = 0  #: the most samples ever queued at once
        self.dropped = 0  #: samples refused by non-blocking puts
        self.blocked = 0  #: puts that had to wait for room
        self.after_close = 0  #: samples offered after close (the service was stopping)
        self._lag = 0.0  # longest wait of an item taken since take_lag_s
        self.closed = False

    def put(self, item, weight: int = 1, *, block: bool = True) -> bool:
        """Queue ``item``; True when queued. ``block``: wait for room (data); otherwise drop
        and count it when full (display). After :meth:`close`, nothing is queued (counted in
        ``after_close``)."""
        with self._cond:
            if self._items and self.depth + weight > self.capacity and not self.closed:
                if not block:
                    self.dropped += weight
                    return False
                self.blocked += 1
                while self._items and self.depth + weight > self.capacity and not self.closed:
                    self._cond.wait(0.1)
            if self.closed:
                self.after_close += weight
                return False
            self._items.append((self._clock(), weight, item))
            self.depth += weight
            self.peak = max(self.peak, self.depth)
            self._cond.notify_all()
            return True

    def get_many(self, max_weight: int, timeout: float | None = None) -> list:
        """The oldest items, up to ``max_weight`` samples (at least one item); waits up to
        ``timeout`` s when empty (then returns [])."""
        with self._cond:
            if not self._items:
                if timeout is not None and timeout <= 0:
                    return []
                self._cond.wait(timeout)
                if not self._items:
                    return []
            out = []
            taken = 0
            now = self._clock()
            while self._items and (not out or taken + self._items[0][1] <= max_weight):
                t, w, item = self._items.popleft()
                self._lag = max(self._lag, now - t)
                taken += w
                out.append(item)
            self.depth -= taken
            self._cond.notify_all()
            return out

    def take_lag_s(self) -> float:
        """The longest an item waited (taken since the last call, or still waiting now)."""
        with self._cond:
            lag = self._lag
            if self._items:
                lag = max(lag, self._clock() - self._items[0][0])
            self._lag = 0.0
            return lag

    def close(self) -> None:
        """No more puts (waiting ones return False): the service is stopping."""
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        return len(self._items)


class Service:
    """The one skeleton of every service: subscribe → bounded queue → drain → pure core →
    publish, with end-of-stream acknowledgements, health and a final report.

    A service gives its name, its subscriptions (:meth:`subscribe` / :meth:`subscribe_raw`
    in :meth:`setup`) and a pure core behind :meth:`process` (a run of queued items, in
    order; stream ends are taken apart and acknowledged in between: :meth:`on_end`);
    :meth:`periodic` runs after each drain, :meth:`fields` says its state and counters. The
    loop (:meth:`run`) does the rest: the Zenoh callbacks only put into the queue (``block``:
    a data consumer makes the bus wait when it falls behind; a display drops and counts),
    one thread drains it, a stop (:meth:`stop`) closes the queue and the subscriptions, what
    was accepted before is still processed, then :meth:`finish` and the final report.
    A service without subscriptions (ingest) overrides :meth:`loop` instead.
    """

    #: the health key's <service>
    name = "service"
    #: samples taken from the queue in one go at most (one output message at most)
    batch_samples = 128
    #: the longest the loop waits for input before its periodic work, s
    tick_s = 0.05
    #: the state once set up (ingest: connecting, until its port is open)
    ready_state = "running"

    def __init__(self, bus, rig: str, *, queue_samples: int = 8192, block: bool = True,
                 health_period_s: float = 1.0, logger=None, name: str | None = None) -> None:
        from triax.health import EndAcks, HealthReporter

        self.bus = bus
        self.rig = rig
        if name is not None:
            self.name = name
        self.queue = BoundedQueue(queue_samples)
        self._block = block
        self.acks = EndAcks()
        self.health = HealthReporter(bus, rig, self.name, self._health_fields,
                                     period_s=health_period_s, logger=logger)
        self.subs: list = []
        self.stop_event = threading.Event()
        self.state = "starting"
        self.process_errors = 0
        self.publish_errors = 0

    # ---- the service's part -------------------------------------------------------------------
    def setup(self) -> None:
        """Before anything is taken: subscribe (and warm up)."""

    def process(self, items: list) -> None:
        """A run of queued data items, in arrival order."""

    def periodic(self) -> None:
        """After each drain (and at least every ``tick_s``)."""

    def finish(self) -> None:
        """After the last drain, before the final report."""

    def fields(self):
        """The service's :class:`~triax.health.HealthFields` (without the queue's and the
        acknowledgements' counters, which are added)."""
        from triax.health import HealthFields

        return HealthFields(self.state)

    def on_end(self, key: str, end, taken: int) -> None:
        """A stream end, after everything queued before it was processed: acknowledged in
        health at once (reliably)."""
        self.acks.done(key, end, taken)
        self.health.report(reliable=True)

    # ---- subscriptions --------------------------------------------------------------------------
    def subscribe(self, schema, key: str, *, weight=len, **kwargs):
        """A typed subscription whose messages (batches as columns) go into the queue as
        ``(t_receipt_ns, message)``; its stream ends as ``(key, end, taken)``."""
        def on_message(msg) -> None:
            self.queue.put((time.perf_counter_ns(), msg), _weight(msg, weight),
                           block=self._block)

        def on_end(key: str, end, taken: int) -> None:
            self.queue.put((key, end, taken), 1, block=self._block)

        sub = self.bus.subscribe(schema, key, on_message, batches=True, on_end=on_end,
                                 **kwargs)
        self.subs.append(sub)
        self.acks.watch(sub)
        self.health.watch(sub)
        return sub

    def subscribe_raw(self, key_expr: str):
        """Raw payloads into the queue as ``(t_receive_ns, key, payload)`` (time.time_ns)."""
        def on_payload(key: str, payload: bytes) -> None:
            self.queue.put((time.time_ns(), key, payload), 1, block=self._block)

        sub = self.bus.subscribe_raw(key_expr, on_payload)
        self.subs.append(sub)
        return sub

    # ---- the loop ---------------------------------------------------------------------------
    def _health_fields(self):
        from triax.health import queue_fields

        f = self.fields()
        f.counters = {**queue_fields(self.queue), "process_errors": self.process_errors,
                      "publish_errors": self.publish_errors, **self.acks.counters(),
                      **f.counters}
        return f

    def drain(self, timeout: float) -> bool:
        """Process what is queued now (data in runs, stream ends in order between them);
        False when nothing was there within ``timeout``."""
        items = self.queue.get_many(self.batch_samples, timeout)
        data: list = []
        for item in items:
            if len(item) == 3 and not isinstance(item[0], int):  # a stream end
                self._process(data)
                data = []
                self._guarded(self.on_end, *item)
            else:
                data.append(item)
        self._process(data)
        return bool(items)

    def _process(self, data: list) -> None:
        if data:
            self._guarded(self.process, data)

    def _guarded(self, work, *args) -> None:
        """Work that fails is counted and said, never fatal (nothing from the bus stops a
        service)."""
        try:
            work(*args)
        except Exception as exc:  # noqa: BLE001
            self.process_errors += 1
            self.health.error(f"{getattr(work, '__name__', 'work')}: {exc!r}",
                              f"{getattr(work, '__name__', 'work')}:{type(exc).__name__}")

    def loop(self) -> None:
        """Until stopped: drain, periodic work, health."""
        while not self.stop_event.is_set():
            self.drain(self.tick_s)
            self._guarded(self.periodic)
            self.health.tick()

    def run(self) -> None:
        self.setup()
        self.state = self.ready_state
        self.health.report()
        try:
            self.loop()
        finally:
            self.queue.close()  # the callbacks stop queueing (and waiting)
            for s in self.subs:
                s.close()
            while self.drain(0):  # what was accepted before the stop is still processed
                pass
            self._guarded(self.finish)
            if self.state != "error":
                self.state = "stopped"
            self.health.report(final=True)

    def stop(self) -> None:
        self.stop_event.set()


def _weight(msg, weight) -> int:
    try:
        return max(1, int(weight(msg)))
    except TypeError:
        return 1
