"""Service health, published about once a second."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field
from triax.schemas.base import MAX_TABLE_LEN, Count, Finite, Message, Name, Text


class ServiceHealth(Message):
    """Health of one service. ``t_device_ns`` is the service's monotonic clock."""

    SCHEMA_NAME: ClassVar[str] = "triax.ServiceHealth"
    SCHEMA_VERSION: ClassVar[int] = 2

    service: Name = Field(description="Service name (the <service> key).")
    state: Name = Field(description="e.g. starting, running, waiting, idle, stalled, "
                        "no-frames, disconnected, error, stopped.")
    rates_hz: dict[Name, Finite] = Field(
        default_factory=dict, max_length=MAX_TABLE_LEN,
        description="Message rates over the last report interval, Hz (``samples``: the "
        "service's main throughput).")
    counters: dict[Name, Count] = Field(
        default_factory=dict, max_length=MAX_TABLE_LEN,
        description="Cumulative counters (frames, CRC errors, gaps, reconnects, …); the names "
        "every service shares are in triax/health.py.")
    last_error: Text | None = Field(default=None, description="Most recent error text.")
    uptime_s: float = Field(default=0.0, ge=0.0, le=1e12, allow_inf_nan=False)
