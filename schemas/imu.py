"""Raw IMU sample (one ADIS16405 burst), in SI-ish units named in the field names."""

from __future__ import annotations

import math
from typing import Any, ClassVar

from pydantic import Field, field_serializer, model_validator
from triax.schemas.base import Message, Vec3, batch_of

#: ``ImuSample.missing`` bits: that vector was not measured.
MISSING_GYR, MISSING_ACC, MISSING_MAG = 1, 2, 4
_VECTORS = (("gyr_rad_s", MISSING_GYR), ("acc_m_s2", MISSING_ACC), ("mag_gauss", MISSING_MAG))
_NAN3 = (math.nan, math.nan, math.nan)


def _not_a_number(v: Any) -> bool:
    """A vector holding a null, NaN or infinity (anything else is left to the field's own
    validation)."""
    try:
        return any(x is None or (isinstance(x, float) and not math.isfinite(x)) for x in v)
    except TypeError:
        return False


class ImuSample(Message):
    """One IMU sample, scaled from the ADIS16405 burst words.

    Body (sensor) axes. The accelerometer measures specific force: a level sensor at rest
    reads ``[0, 0, −9.81]`` in NED-aligned body axes (i.e. +g upwards).
    """

    SCHEMA_NAME: ClassVar[str] = "triax.ImuSample"
    SCHEMA_VERSION: ClassVar[int] = 2
    #: Vectors that may be "not measured" (NaN), and the bit of ``missing`` that says so: the
    #: wire codec's NaN rule (schemas/codec.py).
    NOT_MEASURED: ClassVar[tuple[tuple[str, int], ...]] = _VECTORS
    NOT_MEASURED_MASK: ClassVar[str] = "missing"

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
    missing: int = Field(default=0, ge=0, le=7, description="Vectors not measured (a NaN or "
                         "null in the source): bit 0 gyr_rad_s, bit 1 acc_m_s2, bit 2 "
                         "mag_gauss. On the bus such a vector is [0, 0, 0]; in the model it "
                         "is NaN, so no consumer can take it for a reading.")

    @model_validator(mode="before")
    @classmethod
    def _not_measured(cls, data: Any) -> Any:
        """A vector flagged missing, or holding a NaN or null, becomes NaN and flagged."""
        if not isinstance(data, dict):
            return data
        mask = data.get("missing", 0)
        if not isinstance(mask, int) or isinstance(mask, bool):
            return data  # the field's validation rejects it
        out = dict(data)
        for name, bit in _VECTORS:
            if name in out and (mask & bit or _not_a_number(out[name])):
                mask |= bit
                out[name] = _NAN3
        out["missing"] = mask
        return out

    @field_serializer("gyr_rad_s", "acc_m_s2", "mag_gauss")
    def _zero_if_missing(self, v: Vec3) -> Vec3:
        return v if all(math.isfinite(x) for x in v) else (0.0, 0.0, 0.0)


#: ImuSamples of one read in one message (every field per sample; see schemas/base.py Batch).
ImuBatch = batch_of(ImuSample, "triax.ImuBatch", 2)
