"""Message schemas: the contract every service imports."""

from triax.schemas import codec, keys
from triax.schemas.attitude import AttitudeBatch, AttitudeEstimate
from triax.schemas.base import MAX_BATCH, Batch, Message, Schema
from triax.schemas.encoder import EncoderBatch, EncoderSample
from triax.schemas.error import AttitudeError, AttitudeErrorBatch
from triax.schemas.evaluation import AngleRms, EvaluationStats
from triax.schemas.filter_state import FilterStateSample
from triax.schemas.health import ServiceHealth
from triax.schemas.imu import ImuBatch, ImuSample
from triax.schemas.magcal import MagCalibrationState
from triax.schemas.reference import ReferenceAttitude, ReferenceBatch
from triax.schemas.stream import StreamEnd

#: Every message schema, by SCHEMA_NAME.
ALL_SCHEMAS: dict[str, type[Message]] = {
    m.SCHEMA_NAME: m
    for m in (ImuSample, EncoderSample, ReferenceAttitude, AttitudeEstimate, AttitudeError,
              EvaluationStats, ServiceHealth, FilterStateSample, MagCalibrationState)
}
#: Everything the bus carries, by SCHEMA_NAME: the messages, the batch forms of the data
#: streams' messages, and the stream end.
BUS_SCHEMAS: dict[str, type[Schema]] = {
    **ALL_SCHEMAS,
    **{m.SCHEMA_NAME: m for m in (ImuBatch, EncoderBatch, ReferenceBatch, AttitudeBatch,
                                  AttitudeErrorBatch, StreamEnd)},
}
#: The data streams' messages: each travels as a batch in the wire codec (schemas/codec.py).
DATA_SCHEMAS = (ImuSample, EncoderSample, ReferenceAttitude, AttitudeEstimate, AttitudeError)
codec.register(*DATA_SCHEMAS)


def schema_for_key(key: str) -> type[Message] | None:
    """The (per-sample) schema a bus key carries (``triax/<rig>/imu`` → ImuSample …), or None.
    A data key also carries its batch form (``ImuSample.BATCH``) and :class:`StreamEnd`."""
    name = keys.schema_name(key)
    return ALL_SCHEMAS[name] if name else None


__all__ = [
    "ALL_SCHEMAS",
    "DATA_SCHEMAS",
    "AttitudeError",
    "AttitudeErrorBatch",
    "BUS_SCHEMAS",
    "MAX_BATCH",
    "AngleRms",
    "AttitudeBatch",
    "AttitudeEstimate",
    "Batch",
    "EncoderBatch",
    "EncoderSample",
    "EvaluationStats",
    "FilterStateSample",
    "ImuBatch",
    "ImuSample",
    "MagCalibrationState",
    "Message",
    "ReferenceAttitude",
    "ReferenceBatch",
    "Schema",
    "ServiceHealth",
    "StreamEnd",
    "codec",
    "keys",
    "schema_for_key",
]
