"""Raw IMU sample (one ADIS16405 burst), in SI-ish units named in the field names."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field
from triax.schemas.base import Message, Vec3


class ImuSample(Message):
    """One IMU sample, scaled from the ADIS16405 burst words.

    Body (sensor) axes. The accelerometer measures specific force: a level sensor at rest
    reads ``[0, 0, −9.81]`` in NED-aligned body axes (i.e. +g upwards).
    """

    SCHEMA_NAME: ClassVar[str] = "triax.ImuSample"
    SCHEMA_VERSION: ClassVar[int] = 2

    gyr_rad_s: Vec3 = Field(description="Angular rate, rad/s, sensor axes.")
    acc_m_s2: Vec3 = Field(description="Specific force, m/s², sensor axes.")
    mag_gauss: Vec3 = Field(description="Magnetic field, gauss (the ADIS16405 unit), sensor "
                            "axes; calibrated when mag_calibrated is true.")
    temp_c: float | None = Field(default=None, description="Sensor temperature, °C (None when "
                                 "the source has none, e.g. the thesis text log).")
    supply_v: float | None = Field(default=None, description="Supply voltage, V (None when "
                                   "unknown).")
    aux_adc_v: float = Field(default=0.0, description="AUX_ADC input, V.")
    stale: bool = Field(default=False, description="At least one word had ND = 0 (no new "
                        "data since the previous read).")
    alarm: bool = Field(default=False, description="At least one word had EA = 1 (error/"
                        "alarm); DIAG_STAT would say which.")
    nd_mask: int = Field(default=0xFFF, ge=0, le=0xFFF, description="ND bit of each of the 12 "
                         "burst words, bit i = word i (SUPPLY_OUT = bit 0 … AUX_ADC = bit 11).")
    ea_mask: int = Field(default=0, ge=0, le=0xFFF, description="EA bit of each burst word, "
                         "same bit order as nd_mask.")
    mag_calibrated: bool = Field(default=False, description="Hard/soft-iron calibration "
                                 "applied by ingest.")
