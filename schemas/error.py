"""The evaluator's per-sample error stream: what it scored, thinned for viewers."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field
from triax.schemas.base import Message, Name, Quat, Seq, Vec3, batch_of


class AttitudeError(Message):
    """One scored pair of an estimate and its reference (joined exactly by the evaluator:
    ``input_seq`` = the reference's ``seq``), as the evaluator scored it — the estimate with
    the declination added (and the alignment applied, with ``--align``). Published on
    ``triax/<rig>/error/<variant>`` thinned to about ``--error-hz`` (the pairs whose
    ``input_seq`` is a multiple of the stride, the same for every variant), so that viewers
    (dashboard, Foxglove, the recorder's derived channels) show the scored error without
    pairing again. ``seq`` is the stream's own counter, ``t_device_ns`` the reference's."""

    SCHEMA_NAME: ClassVar[str] = "triax.AttitudeError"
    SCHEMA_VERSION: ClassVar[int] = 1

    variant: Name = Field(description="Filter variant name (the <variant> key).")
    input_seq: Seq = Field(description="seq of the ImuSample (= of the reference sample).")
    quat_wxyz: Quat = Field(description="The estimate as scored, body→NED [w, x, y, z].")
    ref_quat_wxyz: Quat = Field(description="The reference, body→NED [w, x, y, z].")
    euler_deg: Vec3 = Field(description="The estimate's Z-Y-X [roll, pitch, yaw], degrees.")
    ref_euler_deg: Vec3 = Field(description="The reference's Z-Y-X [roll, pitch, yaw], "
                                "degrees.")
    error_deg: Vec3 = Field(description="Roll, pitch, yaw error (estimate − reference, "
                            "wrapped into [−180°, 180°)), degrees: the evaluator's metric.")
    total_deg: float = Field(ge=0.0, le=180.0, description="Total angle of the error "
                             "rotation, degrees.")
    heading_deg: float = Field(ge=-180.0, le=180.0, description="Heading error, degrees.")
    inclination_deg: float = Field(ge=0.0, le=180.0, description="Inclination error, "
                                   "degrees.")


#: AttitudeErrors of one variant in one message (``variant`` once).
AttitudeErrorBatch = batch_of(AttitudeError, "triax.AttitudeErrorBatch", 2, shared=("variant",))
