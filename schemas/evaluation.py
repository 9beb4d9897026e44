"""Evaluation statistics of one variant against the reference."""

from __future__ import annotations

from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field
from triax.schemas.base import Message, Quat


class AngleRms(BaseModel):
    """RMS errors in degrees."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    total_deg: float = Field(description="RMS of the total rotation-angle error.")
    heading_deg: float = Field(description="RMS of the heading error.")
    inclination_deg: float = Field(description="RMS of the inclination (tilt) error.")


class EvaluationStats(Message):
    """Per-variant RMS over the whole run and over a sliding window."""

    SCHEMA_NAME: ClassVar[str] = "triax.EvaluationStats"
    SCHEMA_VERSION: ClassVar[int] = 1

    variant: str = Field(min_length=1)
    run: AngleRms = Field(description="Over the whole run so far.")
    window: AngleRms | None = Field(default=None, description="Over the last window_s seconds.")
    window_s: float = Field(default=0.0, ge=0.0, description="Window length, s.")
    n_run: int = Field(ge=0, description="Matched samples in the run.")
    n_window: int = Field(default=0, ge=0, description="Matched samples in the window.")
    n_missing: int = Field(default=0, ge=0, description="Estimates with no reference match.")
    q_align_earth_wxyz: Quat | None = Field(default=None, description="Earth-side alignment "
                                            "quaternion, if estimated.")
    q_align_body_wxyz: Quat | None = Field(default=None, description="Body-side alignment "
                                           "quaternion, if estimated.")
