"""Turntable encoder sample: three 16-bit counters and their angles."""

from __future__ import annotations

from typing import Annotated, ClassVar

from pydantic import Field
from triax.schemas.base import MAX_SEQ, Message, Vec3, batch_of

Counter16 = Annotated[int, Field(ge=0, le=0xFFFF)]
Unwrapped = Annotated[int, Field(ge=-MAX_SEQ, le=MAX_SEQ)]


class EncoderSample(Message):
    """Turntable encoders, channel order ``[x, y, z]`` = ``[inner/roll, middle/pitch,
    outer/yaw]`` (see docs/wire-protocol.md, "Turntable axis order")."""

    SCHEMA_NAME: ClassVar[str] = "triax.EncoderSample"
    SCHEMA_VERSION: ClassVar[int] = 2

    counts: tuple[Counter16, Counter16, Counter16] = Field(
        description="Raw 16-bit counter values as received.")
    counts_unwrapped: tuple[Unwrapped, Unwrapped, Unwrapped] = Field(
        description="Counters with 16-bit wrap removed (continuous).")
    angles_rad: Vec3 = Field(description="Table angles, rad: (counts_unwrapped − 32000)·2π/"
                             "10000; continuous (not wrapped into ±π).")


#: EncoderSamples in one message (every field per sample; see schemas/base.py Batch).
EncoderBatch = batch_of(EncoderSample, "triax.EncoderBatch", 2)
