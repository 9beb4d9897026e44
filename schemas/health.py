"""Service health, published about once a second."""

from __future__ import annotations

import time
from typing import ClassVar

from pydantic import Field
from triax.schemas.base import Message


class ServiceHealth(Message):
    """Health of one service. ``t_device_ns`` is the service's monotonic clock."""

    SCHEMA_NAME: ClassVar[str] = "triax.ServiceHealth"
    SCHEMA_VERSION: ClassVar[int] = 1

    service: str = Field(min_length=1, description="Service name (the <service> key).")
    state: str = Field(description="e.g. starting, running, stalled, no-frames, "
                       "disconnected, stopped.")
    rates_hz: dict[str, float] = Field(default_factory=dict, description="Message rates over "
                                       "the last report interval, Hz.")
    counters: dict[str, int] = Field(default_factory=dict, description="Cumulative counters "
                                     "(frames, CRC errors, gaps, reconnects, …).")
    last_error: str | None = Field(default=None, description="Most recent error text.")
    uptime_s: float = Field(default=0.0, ge=0.0)

    @classmethod
    def stamped(cls, *, rig: str, seq: int, service: str, state: str, started_s: float,
                **fields) -> ServiceHealth:
        """A report stamped now: device time = this host's monotonic clock, host time = wall
        clock, uptime since ``started_s`` (a ``time.monotonic()`` value)."""
        return cls(rig=rig, seq=seq, t_device_ns=time.monotonic_ns(), t_host_ns=time.time_ns(),
                   service=service, state=state, uptime_s=time.monotonic() - started_s, **fields)
