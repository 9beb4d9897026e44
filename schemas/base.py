"""The common base of every message on the bus, and the bounds of every field.

Every message carries the rig id, a per-stream sequence number, the device timestamp, the host
timestamp and its source (``run_id``, ``session_id``: which run and which bus session published
it; the publisher stamps them, see :mod:`triax.bus`). Each concrete schema names itself
(``SCHEMA_NAME``) and has a version (``SCHEMA_VERSION``). On the bus a data stream's samples
travel as batches in the wire codec generated from these declarations
(:mod:`triax.schemas.codec`: CDR); every other message as the model's JSON.

The bus is shared and may be hostile, so every field is bounded here, where the payload is
validated: times and sequence numbers to ranges that no arithmetic downstream can overflow,
strings and tables to sizes a service can hold, whole payloads to :data:`MAX_PAYLOAD_BYTES`. A
payload outside them fails validation and is counted as invalid by whoever received it.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Annotated, Any, ClassVar, Self

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, create_model, model_validator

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


class Schema(BaseModel):
    """A payload the bus carries: named (``SCHEMA_NAME``), versioned (``SCHEMA_VERSION``); JSON on
    the wire and in recordings, except a data stream's batches (the wire codec)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    SCHEMA_NAME: ClassVar[str] = "triax.Schema"
    SCHEMA_VERSION: ClassVar[int] = 1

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


class Message(Schema):
    """Fields shared by every message. Timestamps are integer nanoseconds."""

    SCHEMA_NAME: ClassVar[str] = "triax.Message"
    SCHEMA_VERSION: ClassVar[int] = 1
    #: The batch form of this schema (:func:`batch_of`), where it has one.
    BATCH: ClassVar[type[Batch] | None] = None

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


#: Samples in one batch message at most: every batch stays far below MAX_PAYLOAD_BYTES.
MAX_BATCH = 128
#: The fields every batch carries once: the rig and the source.
BATCH_SHARED = ("rig", "run_id", "session_id")


class Batch(Schema):
    """Consecutive samples of one stream in one message, column by column.

    A batch schema is generated from its sample schema by :func:`batch_of`: the fields in
    ``SHARED`` (the rig, the source, and e.g. an estimate's variant) once, every other field as
    a list with one entry per sample, each entry bounded as the sample's field is. Floats must
    be finite (JSON has no NaN; a sample's "not measured" vector travels as its sample's JSON
    form does). Sample *i* of the batch is exactly the message :meth:`samples` gives. The
    fields it shares are what the wire codec puts in a batch's header
    (:mod:`triax.schemas.codec`); this JSON form is what older recordings hold.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    SAMPLE: ClassVar[type[Message]]
    SHARED: ClassVar[tuple[str, ...]] = BATCH_SHARED
    COLUMNS: ClassVar[tuple[str, ...]] = ()

    rig: Name = Field(description="Rig identifier; the <rig> part of the key.")
    run_id: SourceId = Field(default="", description="The run that published it.")
    session_id: SourceId = Field(default="", description="The bus session that published it.")

    @model_validator(mode="after")
    def _columns_match(self) -> Self:
        n = len(self.seq)
        for name in self.COLUMNS:
            if len(getattr(self, name)) != n:
                raise ValueError(f"column {name} has {len(getattr(self, name))} entries, "
                                 f"seq has {n}")
        return self

    def __len__(self) -> int:
        return len(self.seq)

    @classmethod
    def from_samples(cls, samples: Sequence[Message]) -> Self:
        """The samples (of one stream and one source) as one batch."""
        if not samples:
            raise ValueError("a batch holds at least one sample")
        rows = [s.model_dump(mode="json") for s in samples]  # the wire form of each
        first = rows[0]
        return cls(**{k: first[k] for k in cls.SHARED},
                   **{c: [r[c] for r in rows] for c in cls.COLUMNS})

    @classmethod
    def of_one(cls, message: Message) -> Self:
        """One message as a batch of one, for a consumer that takes batches: its values as
        they are (not validated again; a "not measured" vector stays NaN, so such a batch is
        for reading, not for the bus)."""
        return cls.model_construct(**{k: getattr(message, k) for k in cls.SHARED},
                                   **{c: [getattr(message, c)] for c in cls.COLUMNS})

    def at(self, i: int) -> Message:
        """Sample ``i`` as its message, not validated again (the batch was)."""
        return self.SAMPLE.model_construct(**{k: getattr(self, k) for k in self.SHARED},
                                           **{c: getattr(self, c)[i] for c in self.COLUMNS})

    def samples(self) -> list[Message]:
        """Each sample as its own message (validated as one)."""
        shared = {k: getattr(self, k) for k in self.SHARED}
        cols = [(c, getattr(self, c)) for c in self.COLUMNS]
        return [self.SAMPLE.model_validate({**shared, **{c: v[i] for c, v in cols}})
                for i in range(len(self))]


def batch_of(sample: type[Message], name: str, version: int,
             shared: tuple[str, ...] = ()) -> type[Batch]:
    """The batch schema of ``sample`` (see :class:`Batch`), named ``name``/``version``; the
    fields in ``shared`` (besides rig and source) are carried once per batch."""
    shared = (*BATCH_SHARED, *shared)
    fields: dict[str, Any] = {}
    columns = []
    for fname, info in sample.model_fields.items():
        if fname in BATCH_SHARED:
            continue
        if fname in shared:
            fields[fname] = (info.annotation, info)
            continue
        element = Annotated[info.annotation, *info.metadata] if info.metadata else \
            info.annotation
        fields[fname] = (list[element], Field(min_length=1, max_length=MAX_BATCH,
                                              description=info.description))
        columns.append(fname)
    cls = create_model(name.rsplit(".", 1)[-1], __base__=Batch, __module__=sample.__module__,
                       __doc__=f"A batch of {sample.SCHEMA_NAME} (see triax.schemas.base."
                       f"Batch): {', '.join(shared)} once, every other field per sample.",
                       **fields)
    cls.SCHEMA_NAME = name
    cls.SCHEMA_VERSION = version
    cls.SAMPLE = sample
    cls.SHARED = shared
    cls.COLUMNS = tuple(columns)
    sample.BATCH = cls
    return cls
