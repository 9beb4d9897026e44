"""Attitude estimate produced by one filter variant."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field
from triax.schemas.base import Label, Message, Name, Quat, Seq, TimeNs, Vec3, batch_of


class AttitudeEstimate(Message):
    """One filter output. ``seq`` is the estimator's own stream counter; ``input_seq`` is the
    ImuSample it was computed from (join key for evaluation)."""

    SCHEMA_NAME: ClassVar[str] = "triax.AttitudeEstimate"
    SCHEMA_VERSION: ClassVar[int] = 2

    variant: Name = Field(description="Filter variant name (the <variant> key).")
    params_hash: Label = Field(default="", description="Hash of the filter parameters.")
    quat_wxyz: Quat = Field(description="Body→NED quaternion [w, x, y, z].")
    euler_rad: Vec3 = Field(description="Z-Y-X Euler [roll, pitch, yaw], rad.")
    flags: int = Field(default=0, ge=0, le=2**32 - 1, description="Filter-specific status bits.")
    input_seq: Seq = Field(description="seq of the ImuSample used.")
    input_t_device_ns: TimeNs = Field(description="t_device_ns of the ImuSample used.")
    input_t_host_ns: TimeNs = Field(description="t_host_ns of the ImuSample used.")
    latency_s: float = Field(default=0.0, ge=0.0, le=1e6, allow_inf_nan=False,
                             description="Host time from input receipt to publication, s.")
    gap: bool = Field(default=False, description="The input seq did not follow the previous "
                      "one (samples missing before this one).")


#: AttitudeEstimates of one variant in one message (``variant`` and ``params_hash`` once).
AttitudeBatch = batch_of(AttitudeEstimate, "triax.AttitudeBatch", 2,
                         shared=("variant", "params_hash"))
