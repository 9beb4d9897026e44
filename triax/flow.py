"""Flow control inside a service: the bounded queue between the bus's threads and the service.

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
