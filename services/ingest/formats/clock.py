"""Device time for sources that carry only a clock, or nothing at all.

:class:`DeviceClock` turns a source's own timestamps (``millis()``, ``micros()``, a flight
controller's time since boot) into strictly meaningful 64-bit nanoseconds: a 32-bit counter's
wrap is removed, and a clock that goes back (the board rebooted — an Arduino resets when its
port is opened) starts a new epoch that continues one period after the last time given, so the
device time on the bus never goes back. :class:`HostClock` stands in for a source that sends no
time: the host's arrival time, with the lines of one read spread over the time they took.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from triax.schemas.base import MAX_TIME_NS

#: A forward step across a wrap longer than this is no wrap but a reset (the counter restarted
#: near its top is very unlikely; a pause of more than a minute exactly at the wrap, too).
WRAP_WINDOW_NS = 60 * 1_000_000_000


class DeviceClock:
    """Source timestamps → nanoseconds on the bus (monotonic; see the module). ``ns_per_tick``:
    the timestamp's unit; ``wrap_ticks``: its counter's range (``2**32`` for ``millis()``), or
    None for a clock that does not wrap."""

    def __init__(self, ns_per_tick: float, wrap_ticks: int | None = None) -> None:
        self.ns_per_tick = ns_per_tick
        self.wrap_ticks = wrap_ticks
        self._last_raw: float | None = None
        self._base_ns = 0.0  # added to raw ticks × ns_per_tick in the current epoch
        self._last_ns = -1
        self.period_ns = 0.0  # smoothed step
        self.resets = 0
        self.wraps = 0
        self._floor_ns = -1

    def start_after(self, t_ns: int) -> None:
        """Never give ``t_ns`` or less: a clock that replaces another (a source's other
        message) continues after it."""
        self._floor_ns = t_ns

    def __call__(self, raw: float) -> int | None:
        """The bus time of a sample stamped ``raw`` ticks, or None when it cannot be one
        (negative, not finite, beyond the bus's range)."""
        if not (raw == raw and 0 <= raw < 1e30):  # NaN, negative, absurd
            return None
        if self.wrap_ticks is not None and raw >= self.wrap_ticks:
            self.wrap_ticks = None  # not a 32-bit counter after all: a 64-bit one never wraps
        if self._last_raw is not None and raw < self._last_raw:
            step_ns = (raw + (self.wrap_ticks or 0) - self._last_raw) * self.ns_per_tick
            if self.wrap_ticks is not None and step_ns <= WRAP_WINDOW_NS:
                self.wraps += 1
                self._base_ns += self.wrap_ticks * self.ns_per_tick
            else:  # a reset: continue one period after the last time given
                self.resets += 1
                self._base_ns = self._last_ns + max(self.period_ns, 1.0) - raw * self.ns_per_tick
        if self._last_raw is None and raw * self.ns_per_tick <= self._floor_ns:
            self._base_ns = self._floor_ns + 1 - raw * self.ns_per_tick
        t = int(round(self._base_ns + raw * self.ns_per_tick))
        if t > MAX_TIME_NS:
            return None
        if self._last_ns >= 0 and t > self._last_ns:
            step = t - self._last_ns
            self.period_ns += (step - self.period_ns) / 16 if self.period_ns else step
        self._last_raw = raw
        self._last_ns = max(t, self._last_ns)
        return t


class HostClock:
    """Device time for a source without one: the host's clock (``time.time_ns``). The ``n``
    samples of one read are spread evenly over the time since the previous read's last sample
    (at most ``n`` smoothed periods of it, so a pause is not spread over), the last at the read
    itself; times strictly increase."""

    def __init__(self, now: Callable[[], int] = time.time_ns) -> None:
        self.now = now
        self._last = -1
        self.period_ns = 0.0

    def times(self, n: int) -> list[int]:
        if n <= 0:
            return []
        t = self.now()
        span = t - self._last if self._last >= 0 else 0
        if self.period_ns:
            span = min(span, int(n * 2 * self.period_ns))
        step = span / n
        out = [t - int(step * (n - 1 - i)) for i in range(n)]
        for i, v in enumerate(out):  # strictly increasing, also when the host clock stalls
            floor = (out[i - 1] if i else self._last) + 1
            out[i] = max(v, floor)
        if self._last >= 0 and step > 0:
            self.period_ns += (step - self.period_ns) / 16 if self.period_ns else step
        self._last = out[-1]
        return out
