"""Display messages derived from the bus for Foxglove/Lichtblick (not bus messages): the JSON
channels the recorder writes beside the bus channels and ``triax foxglove`` streams live
(:mod:`triax.derived`). The transforms are the SDK's own ``foxglove.FrameTransform``."""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field
from triax.schemas.base import MAX_TABLE_LEN, Count, Name


class _Display(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    SCHEMA_NAME: ClassVar[str] = ""

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        schema = cls.model_json_schema()
        schema["title"] = cls.SCHEMA_NAME
        return schema


class Time(BaseModel):
    """Foxglove's time: seconds and nanoseconds since the Unix epoch."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    sec: int = Field(ge=0)
    nsec: int = Field(ge=0, le=999_999_999)

    @classmethod
    def of(cls, ns: int) -> Time:
        ns = max(0, int(ns))
        return cls(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


class EulerDeg(_Display):
    """Z-Y-X Euler angles in degrees: of an attitude (``/euler_deg/…``), or the error of an
    estimate against the reference (``/euler_err_deg/…``, wrapped into [−180°, 180°))."""

    SCHEMA_NAME: ClassVar[str] = "triax.EulerDeg"
    timestamp: Time
    seq: int = Field(ge=0, description="seq of the source message")
    roll_deg: float
    pitch_deg: float
    yaw_deg: float


class RmsRow(BaseModel):
    """One variant's RMS errors (degrees), from its latest EvaluationStats."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    variant: Name
    n_run: Count
    run_roll_deg: float
    run_pitch_deg: float
    run_yaw_deg: float
    run_total_deg: float
    window_roll_deg: float | None
    window_pitch_deg: float | None
    window_yaw_deg: float | None
    window_total_deg: float | None
    n_missing: Count


class RmsTable(_Display):
    """Every variant's latest RMS errors, one row each (``/rms/<rig>``: the Table panel)."""

    SCHEMA_NAME: ClassVar[str] = "triax.RmsTable"
    timestamp: Time
    window_s: float
    rows: list[RmsRow] = Field(max_length=MAX_TABLE_LEN)
