"""The end of a stream: what its publisher sent on one key, after the last sample."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field
from triax.schemas.base import Count, Name, Schema, Seq, SourceId, TimeNs


class StreamEnd(Schema):
    """Published on a data key after its last sample (by ``triax replay``, and by every
    producer that stops: ingest, the estimators). A consumer that has processed everything
    before it acknowledges it in its health (counters ``eos_<stream>`` = the samples it took
    from that source on that key; docs/architecture.md, "End of stream"), so the publisher
    knows when every consumer has all it published."""

    SCHEMA_NAME: ClassVar[str] = "triax.StreamEnd"
    SCHEMA_VERSION: ClassVar[int] = 1

    rig: Name = Field(description="Rig identifier; the <rig> part of the key.")
    run_id: SourceId = Field(default="", description="The run that published the stream.")
    session_id: SourceId = Field(default="", description="The bus session that published it.")
    t_host_ns: TimeNs = Field(description="Host wall clock when the stream ended.")
    samples: Count = Field(description="Samples this session published on the key.")
    next_seq: Seq = Field(description="The seq after the last sample published (0: none).")
