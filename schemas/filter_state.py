"""Inspection of one filter variant's internal state, published at a limited rate."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field
from triax.schemas.base import Count, Finite, Message, Name, Seq

#: the largest claimed σ carried (rad): beyond it the claim is "unknown", sent as None
STD_MAX_RAD = 10.0


class FilterStateSample(Message):
    """A subset of ``AttitudeFilter.state()``: what the filter believes besides its attitude.
    ``seq`` counts these messages; ``t_device_ns`` and ``input_seq`` are those of the IMU sample
    the state is after."""

    SCHEMA_NAME: ClassVar[str] = "triax.FilterState"
    SCHEMA_VERSION: ClassVar[int] = 2

    variant: Name = Field(description="Filter variant name (the <variant> key).")
    input_seq: Seq = Field(description="seq of the last ImuSample processed.")
    phase: Literal["uninitialised", "calibrating", "running"] = Field(
        description="Initial rest calibration, or running.")
    gyro_bias_rad_s: tuple[Finite, Finite, Finite] = Field(
        description="Gyro bias subtracted from the input, rad/s.")
    acc_innovation: float = Field(ge=0.0, le=1e12, allow_inf_nan=False,
                                  description="Norm of the last accelerometer innovation "
                                  "(measured − predicted gravity direction).")
    mag_innovation: float = Field(ge=0.0, le=1e12, allow_inf_nan=False,
                                  description="Norm of the last magnetometer innovation.")
    mag_disturbed: bool = Field(description="The last magnetometer sample was judged "
                                "disturbed.")
    acc_disturbed: bool = Field(description="The last accelerometer sample was judged "
                                "disturbed (external acceleration).")
    flags: int = Field(ge=0, le=2**32 - 1, description="The last sample's Flag bits.")
    time_jumps: Count = Field(description="Samples whose dt exceeded max_dt_s so far.")
    tilt_std_rad: float | None = Field(
        default=None, ge=0.0, le=STD_MAX_RAD, allow_inf_nan=False,
        description="The RMS tilt error the filter's covariance claims, rad (None: the variant "
        "has no covariance, or it claims more than STD_MAX_RAD).")
    heading_std_rad: float | None = Field(
        default=None, ge=0.0, le=STD_MAX_RAD, allow_inf_nan=False,
        description="The heading error's 1-σ the filter's covariance claims, rad (None as "
        "above: a heading with no magnetometer grows without bound).")
