"""Inspection of one filter variant's internal state, published at a limited rate."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field
from triax.schemas.base import Message, Vec3


class FilterStateSample(Message):
    """A subset of ``AttitudeFilter.state()``: what the filter believes besides its attitude.
    ``seq`` counts these messages; ``t_device_ns`` and ``input_seq`` are those of the IMU sample
    the state is after."""

    SCHEMA_NAME: ClassVar[str] = "triax.FilterState"
    SCHEMA_VERSION: ClassVar[int] = 1

    variant: str = Field(min_length=1, max_length=64,
                         description="Filter variant name (the <variant> key).")
    input_seq: int = Field(ge=0, description="seq of the last ImuSample processed.")
    phase: Literal["uninitialised", "calibrating", "running"] = Field(
        description="Initial rest calibration, or running.")
    gyro_bias_rad_s: Vec3 = Field(description="Gyro bias subtracted from the input, rad/s.")
    acc_innovation: float = Field(ge=0.0, description="Norm of the last accelerometer "
                                  "innovation (measured − predicted gravity direction).")
    mag_innovation: float = Field(ge=0.0, description="Norm of the last magnetometer "
                                  "innovation.")
    mag_disturbed: bool = Field(description="The last magnetometer sample was judged "
                                "disturbed.")
    acc_disturbed: bool = Field(description="The last accelerometer sample was judged "
                                "disturbed (external acceleration).")
    flags: int = Field(ge=0, description="The last sample's Flag bits.")
    time_jumps: int = Field(ge=0, description="Samples whose dt exceeded max_dt_s so far.")
