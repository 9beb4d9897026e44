"""The magnetometer calibration ingest applies, and how its self-calibration is getting on."""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import Field
from triax.schemas.base import Count, Finite, Label, Message, Seq, Text

Vec3F = tuple[Finite, Finite, Finite]

#: ``kind`` of a calibration file (``triax calibrate mag``, ``triax ingest --mag-cal FILE``).
FILE_KIND = "triax.MagCalibration"


def calibration_file(offset_gauss, matrix, field_gauss: float, rms_residual_gauss: float,
                     n_points: int, method: str) -> dict[str, Any]:
    """The calibration file's content (one format for every writer)."""
    return {"kind": FILE_KIND, "version": 1, "method": method,
            "offset_gauss": [float(v) for v in offset_gauss],
            "matrix": [[float(v) for v in row] for row in matrix],
            "field_gauss": float(field_gauss), "rms_residual_gauss": float(rms_residual_gauss),
            "n_points": int(n_points)}


class MagCalibrationState(Message):
    """Published by ingest on ``triax/<rig>/magcal`` when its calibration changes and about
    once a second of sensor time while it self-calibrates. The calibration maps a raw field
    ``m_raw`` to ``matrix·(m_raw − offset_gauss)``."""

    SCHEMA_NAME: ClassVar[str] = "triax.MagCalibration"
    SCHEMA_VERSION: ClassVar[int] = 1

    mode: Label = Field(description="auto (self-calibrating), file (--mag-cal FILE) or off.")
    state: Label = Field(description="collecting (no calibration yet: the field is sent "
                         "raw), applied (a calibration is applied; auto keeps refining), off.")
    coverage: float = Field(default=0.0, ge=0.0, le=1.0, allow_inf_nan=False,
                            description="Fraction of the sphere of field directions covered "
                            "by the collected samples.")
    min_coverage: float = Field(default=0.0, ge=0.0, le=1.0, allow_inf_nan=False,
                                description="The coverage a fit waits for.")
    n_points: Count = Field(default=0, description="Samples held for the next fit.")
    fits: Count = Field(default=0, description="Fits accepted (applied) so far.")
    refusals: Count = Field(default=0, description="Fits refused so far.")
    disturbed: Count = Field(default=0, description="Samples not collected: their norm was "
                             "far off the field's (a disturbance).")
    last_refusal: Text | None = Field(default=None, description="Why the last fit was refused.")
    applied_from_seq: Seq | None = Field(default=None, description="First IMU seq calibrated "
                                         "with the current calibration.")
    method: Label | None = Field(default=None, description="ellipsoid (hard and soft iron) "
                                 "or offsets (hard iron only).")
    offset_gauss: Vec3F | None = Field(default=None, description="Hard iron.")
    matrix: tuple[Vec3F, Vec3F, Vec3F] | None = Field(default=None, description="Soft iron "
                                                      "correction, rows.")
    offset_sd_gauss: Vec3F | None = Field(default=None, description="1σ of the offset.")
    field_gauss: Finite | None = Field(default=None, description="Field magnitude after "
                                       "calibration.")
    rms_residual_gauss: Finite | None = Field(default=None, description="RMS of ‖m‖ − field "
                                              "over the fitted samples.")

    def file(self) -> dict[str, Any] | None:
        """The applied calibration as a calibration file, or None."""
        if self.offset_gauss is None or self.matrix is None:
            return None
        return calibration_file(self.offset_gauss, self.matrix, self.field_gauss or 0.0,
                                self.rms_residual_gauss or 0.0, self.n_points,
                                self.method or "ellipsoid")
