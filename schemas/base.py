"""The common base of every message on the bus, and the bounds of every field.

Every message carries the rig id, a per-stream sequence number, the device timestamp, the host
timestamp and its source (``run_id``, ``session_id``: which run and which bus session published
it; the publisher stamps them, see :mod:`triax.bus`). Each concrete schema names itself
(``SCHEMA_NAME``) and has a version (``SCHEMA_VERSION``); the encoding on the bus is the model's
JSON.

The bus is shared and may be hostile, so every field is bounded here, where the payload is
validated: times and sequence numbers to ranges that no arithmetic downstream can overflow,
strings and tables to sizes a service can hold, whole payloads to :data:`MAX_PAYLOAD_BYTES`. A
payload outside them fails validation and is counted as invalid by whoever received it.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, ClassVar, Self

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

#: Largest payload any triax message may have (the biggest, a ServiceHealth with every counter,
#: is a few kB): checked before the JSON is parsed.
MAX_PAYLOAD_BYTES = 64 * 1024
#: Times are int64-safe with room for differences and sums: 2⁶² ns ≈ 146 years.
MAX_TIME_NS = 2**62
#: Sequence numbers: 2⁴⁸ is 4000 years at 2 kHz, and keeps gap arithmetic exact in float64.
MAX_SEQ = 2**48
MAX_NAME_LEN = 64
MAX_TEXT_LEN = 1000
MAX_TABLE_LEN = 256  #: entries in a name → value table (health counters, rates)
MAX_COUNT = 2**63 - 1

_NAME_PATTERN = r"^[A-Za-z0-9_.\-]+$"

#: A name that is also a key part (rig, variant, service): letters, digits, ``_ - .``.
Name = Annotated[str, StringConstraints(min_length=1, max_length=MAX_NAME_LEN,
                                        pattern=_NAME_PATTERN)]
#: A short label (a hash, a state, a source name).
Label = Annotated[str, StringConstraints(max_length=MAX_NAME_LEN)]
#: Free text (an error message).
Text = Annotated[str, StringConstraints(max_length=MAX_TEXT_LEN)]
#: An identifier of a run or a session: empty (unknown) or a name.
SourceId = Annotated[str, StringConstraints(max_length=MAX_NAME_LEN,
                                            pattern=r"^[A-Za-z0-9_.\-]*$")]
TimeNs = Annotated[int, Field(ge=0, le=MAX_TIME_NS)]
Seq = Annotated[int, Field(ge=0, le=MAX_SEQ)]
Count = Annotated[int, Field(ge=0, le=MAX_COUNT)]
#: A finite float of at most ``1e12`` in magnitude (durations, rates, angles in degrees).
Finite = Annotated[float, Field(allow_inf_nan=False, ge=-1e12, le=1e12)]

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class PayloadTooLarge(ValueError):
    """A payload over :data:`MAX_PAYLOAD_BYTES`, refused before parsing."""


class Message(BaseModel):
    """Fields shared by every message. Timestamps are integer nanoseconds."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    SCHEMA_NAME: ClassVar[str] = "triax.Message"
    SCHEMA_VERSION: ClassVar[int] = 1

    rig: Name = Field(description="Rig identifier; the <rig> part of the key.")
    seq: Seq = Field(description="Per-stream sequence number, +1 per message; a jump is a "
                     "gap.")
    t_device_ns: TimeNs = Field(description="Device (board) clock of the sample, nanoseconds "
                                "since the device's epoch (its boot); monotonic per stream.")
    t_host_ns: TimeNs = Field(description="Host wall clock (time.time_ns()) when the host "
                              "received or produced the message, nanoseconds since the Unix "
                              "epoch.")
    run_id: SourceId = Field(default="", description="The run that published it (triax up's "
                             "run id, --run-id); empty outside a run.")
    session_id: SourceId = Field(default="", description="The bus session that published it "
                                 "(one per process start); stamped by the publisher.")

    # ---- encoding ---------------------------------------------------------------------------
    def to_json(self) -> bytes:
        return self.model_dump_json().encode()

    @classmethod
    def from_json(cls, data: bytes | str) -> Self:
        """Validate one payload (size first, then JSON and every field's bounds)."""
        if len(data) > MAX_PAYLOAD_BYTES:
            raise PayloadTooLarge(f"payload of {len(data)} bytes > {MAX_PAYLOAD_BYTES}")
        return cls.model_validate_json(data)

    @classmethod
    def schema_id(cls) -> str:
        """``"<SCHEMA_NAME>/<SCHEMA_VERSION>"``, e.g. ``"triax.ImuSample/2"``."""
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
