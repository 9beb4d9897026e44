"""The common base of every message on the bus.

Every message carries the rig id, a per-stream sequence number, the device timestamp and the
host timestamp. Each concrete schema names itself (``SCHEMA_NAME``) and has a version
(``SCHEMA_VERSION``); the encoding on the bus is the model's JSON.
"""

from __future__ import annotations

import json
from typing import Any, ClassVar, Self

from pydantic import BaseModel, ConfigDict, Field

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class Message(BaseModel):
    """Fields shared by every message. Timestamps are integer nanoseconds."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    SCHEMA_NAME: ClassVar[str] = "triax.Message"
    SCHEMA_VERSION: ClassVar[int] = 1

    rig: str = Field(min_length=1, description="Rig identifier; the <rig> part of the key.")
    seq: int = Field(ge=0, description="Per-stream sequence number, +1 per message; a jump "
                     "is a gap.")
    t_device_ns: int = Field(description="Device (board) clock of the sample, nanoseconds "
                             "since the device's epoch (its boot); monotonic per stream.")
    t_host_ns: int = Field(description="Host wall clock (time.time_ns()) when the host "
                           "received or produced the message, nanoseconds since the Unix epoch.")

    # ---- encoding ---------------------------------------------------------------------------
    def to_json(self) -> bytes:
        return self.model_dump_json().encode()

    @classmethod
    def from_json(cls, data: bytes | str) -> Self:
        return cls.model_validate_json(data)

    @classmethod
    def schema_id(cls) -> str:
        """``"<SCHEMA_NAME>/<SCHEMA_VERSION>"``, e.g. ``"triax.ImuSample/1"``."""
        return f"{cls.SCHEMA_NAME}/{cls.SCHEMA_VERSION}"

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """The JSON Schema (draft 2020-12) of the model, titled with its schema name and
        carrying its version (``x-schema-version``)."""
        schema = cls.model_json_schema()
        schema["title"] = cls.SCHEMA_NAME
        schema["$id"] = cls.schema_id()
        schema["x-schema-version"] = cls.SCHEMA_VERSION
        return schema

    @classmethod
    def json_schema_text(cls) -> str:
        return json.dumps(cls.json_schema(), sort_keys=True)
