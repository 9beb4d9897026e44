"""Message schemas: the contract every service imports."""

from triax.schemas import keys
from triax.schemas.attitude import AttitudeEstimate
from triax.schemas.base import Message
from triax.schemas.encoder import EncoderSample
from triax.schemas.evaluation import AngleRms, EvaluationStats
from triax.schemas.filter_state import FilterStateSample
from triax.schemas.health import ServiceHealth
from triax.schemas.imu import ImuSample
from triax.schemas.reference import ReferenceAttitude

#: Every message schema, by SCHEMA_NAME.
ALL_SCHEMAS: dict[str, type[Message]] = {
    m.SCHEMA_NAME: m
    for m in (ImuSample, EncoderSample, ReferenceAttitude, AttitudeEstimate, EvaluationStats,
              ServiceHealth, FilterStateSample)
}



def schema_for_key(key: str) -> type[Message] | None:
    """The schema a bus key carries (``triax/<rig>/imu`` → ImuSample …), or None."""
    name = keys.schema_name(key)
    return ALL_SCHEMAS[name] if name else None


__all__ = [
    "ALL_SCHEMAS",
    "AngleRms",
    "AttitudeEstimate",
    "EncoderSample",
    "EvaluationStats",
    "FilterStateSample",
    "ImuSample",
    "Message",
    "ReferenceAttitude",
    "ServiceHealth",
    "keys",
    "schema_for_key",
]
