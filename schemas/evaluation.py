"""Evaluation statistics of one variant against the reference."""

from __future__ import annotations

from typing import Annotated, ClassVar

from pydantic import BaseModel, ConfigDict, Field
from triax.schemas.base import Count, Message, Name, Quat

#: An RMS error in degrees: finite, non-negative.
Deg = Annotated[float, Field(ge=0.0, le=1e6, allow_inf_nan=False)]


class AngleRms(BaseModel):
    """RMS errors in degrees."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    roll_deg: Deg
    pitch_deg: Deg
    yaw_deg: Deg
    total_deg: Deg = Field(description="RMS of the total rotation-angle error.")
    heading_deg: Deg = Field(description="RMS of the heading error.")
    inclination_deg: Deg = Field(description="RMS of the inclination (tilt) error.")


class EvaluationStats(Message):
    """Per-variant RMS over the whole run and over a sliding window."""

    SCHEMA_NAME: ClassVar[str] = "triax.EvaluationStats"
    SCHEMA_VERSION: ClassVar[int] = 3

    variant: Name
    run: AngleRms = Field(description="Over the whole run so far.")
    window: AngleRms | None = Field(default=None, description="Over the last window_s seconds.")
    window_s: float = Field(default=0.0, ge=0.0, le=1e9, allow_inf_nan=False,
                            description="Window length, s.")
    n_run: Count = Field(description="Matched samples in the run.")
    n_window: Count = Field(default=0, description="Matched samples in the window.")
    n_missing: Count = Field(default=0, description="Estimates with no reference match.")
    declination_deg: float = Field(default=0.0, ge=-180.0, le=180.0, allow_inf_nan=False,
                                   description="Magnetic declination (east positive) added to "
                                   "every estimate's heading before scoring: magnetic north "
                                   "turned to the reference's true north.")
    q_align_earth_wxyz: Quat | None = Field(default=None, description="Earth-side alignment "
                                            "quaternion, if estimated.")
    q_align_body_wxyz: Quat | None = Field(default=None, description="Body-side alignment "
                                           "quaternion, if estimated.")
