"""Reference (ground-truth) attitude, e.g. from the turntable encoders."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field
from triax.schemas.base import Label, Message, Quat, Vec3, batch_of


class ReferenceAttitude(Message):
    """Reference attitude of the IMU body, body→NED, scalar-first quaternion."""

    SCHEMA_NAME: ClassVar[str] = "triax.ReferenceAttitude"
    SCHEMA_VERSION: ClassVar[int] = 2

    quat_wxyz: Quat = Field(description="Body→NED quaternion [w, x, y, z], w ≥ 0.")
    euler_rad: Vec3 = Field(description="Z-Y-X Euler [roll, pitch, yaw], rad (triax."
                            "conventions).")
    source: Label = Field(default="turntable-encoders", description="Where the reference comes "
                        "from (turntable-encoders, reference-imu, dataset, …).")


#: ReferenceAttitudes of one source in one message (``source`` once, the rest per sample).
ReferenceBatch = batch_of(ReferenceAttitude, "triax.ReferenceBatch", 2, shared=("source",))
