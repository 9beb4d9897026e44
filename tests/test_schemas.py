"""Schemas: every message round-trips through its JSON, names/versions itself, rejects junk."""

from __future__ import annotations

import json
import math

import pytest
from pydantic import ValidationError
from triax.schemas import (
    ALL_SCHEMAS,
    AngleRms,
    AttitudeError,
    AttitudeEstimate,
    EncoderSample,
    EvaluationStats,
    FilterStateSample,
    ImuSample,
    MagCalibrationState,
    Message,
    ReferenceAttitude,
    ServiceHealth,
    keys,
)

COMMON = dict(rig="rig1", seq=7, t_device_ns=123_000, t_host_ns=1_700_000_000_000_000_000)

EXAMPLES: list[Message] = [
    ImuSample(**COMMON, gyr_rad_s=(0.1, -0.2, 0.3), acc_m_s2=(0.0, 0.1, -9.81),
              mag_gauss=(0.22, 0.01, 0.38), temp_c=26.5, supply_v=5.0, nd_mask=0xFFE,
              stale=True),
    EncoderSample(**COMMON, counts=(32000, 65535, 0), counts_unwrapped=(32000, 65535, 65536),
                  angles_rad=(0.0, 2.0, 3.0)),
    ReferenceAttitude(**COMMON, quat_wxyz=(1.0, 0.0, 0.0, 0.0), euler_rad=(0.0, 0.0, 0.0)),
    AttitudeError(**COMMON, variant="madgwick", input_seq=7, quat_wxyz=(1, 0, 0, 0),
                  ref_quat_wxyz=(1, 0, 0, 0), euler_deg=(0.0, 1.0, 2.0),
                  ref_euler_deg=(0.0, 1.0, 1.5), error_deg=(0.0, 0.0, 0.5), total_deg=0.5,
                  heading_deg=0.5, inclination_deg=0.0),
    AttitudeEstimate(**COMMON, variant="madgwick", params_hash="abc", quat_wxyz=(1, 0, 0, 0),
                     euler_rad=(0, 0, 0), input_seq=6, input_t_device_ns=1,
                     input_t_host_ns=2, latency_s=0.001, gap=True),
    EvaluationStats(**COMMON, variant="madgwick",
                    run=AngleRms(roll_deg=1, pitch_deg=2, yaw_deg=3, total_deg=4,
                                 heading_deg=3, inclination_deg=1.5),
                    n_run=100, q_align_earth_wxyz=(1, 0, 0, 0)),
    ServiceHealth(**COMMON, service="ingest", state="running", rates_hz={"imu": 100.0},
                  counters={"crc_errors": 2}, last_error="x"),
    FilterStateSample(**COMMON, variant="ekf_dcm", input_seq=6, phase="running",
                      gyro_bias_rad_s=(0.01, -0.02, 0.0), acc_innovation=0.1,
                      mag_innovation=0.2, mag_disturbed=True, acc_disturbed=False, flags=32,
                      time_jumps=0, tilt_std_rad=0.01, heading_std_rad=None),
    MagCalibrationState(**COMMON, mode="auto", state="applied", coverage=0.3, n_points=2000,
                        fits=2, offset_gauss=(0.025, 0.025, 0.01),
                        matrix=((1, 0, 0), (0, 1, 0), (0, 0, 1)), field_gauss=0.44,
                        rms_residual_gauss=0.0013, applied_from_seq=4400),
]


def test_every_schema_has_an_example():
    assert {type(m).SCHEMA_NAME for m in EXAMPLES} == set(ALL_SCHEMAS)


@pytest.mark.parametrize("message", EXAMPLES, ids=lambda m: type(m).__name__)
def test_json_round_trip(message):
    data = message.to_json()
    back = type(message).from_json(data)
    assert back == message
    assert json.loads(data)["seq"] == message.seq


@pytest.mark.parametrize("schema", list(ALL_SCHEMAS.values()), ids=lambda s: s.__name__)
def test_json_schema_names_and_versions_itself(schema):
    js = schema.json_schema()
    assert js["title"] == schema.SCHEMA_NAME
    assert js["x-schema-version"] == schema.SCHEMA_VERSION >= 1
    assert schema.SCHEMA_NAME.startswith("triax.")
    for field in ("rig", "seq", "t_device_ns", "t_host_ns"):
        assert field in js["properties"], field
        assert field in js["required"], field
    json.loads(schema.json_schema_text())


def test_units_are_in_names_or_docs():
    for schema in ALL_SCHEMAS.values():
        for name, info in schema.model_fields.items():
            unitful = any(u in name for u in ("_rad", "_m_s2", "_gauss", "_c", "_v", "_ns",
                                              "_s", "_hz", "_deg"))
            assert unitful or info.description or info.annotation in (str, bool, int), (
                f"{schema.__name__}.{name} has no unit in its name and no description")


def test_rejects_wrong_shapes_and_extra_fields():
    good = EXAMPLES[0].model_dump()
    with pytest.raises(ValidationError):
        ImuSample(**{**good, "gyr_rad_s": (1.0, 2.0)})
    with pytest.raises(ValidationError):
        ImuSample(**{**good, "seq": -1})
    with pytest.raises(ValidationError):
        ImuSample(**{**good, "surprise": 1})
    with pytest.raises(ValidationError):
        ImuSample.from_json(b'{"rig": "r"}')
    with pytest.raises(ValidationError):
        ImuSample.from_json(b"\xff not json")


def test_optional_sensor_housekeeping():
    m = ImuSample(**COMMON, gyr_rad_s=(0, 0, 0), acc_m_s2=(0, 0, 0), mag_gauss=(0, 0, 0))
    assert m.temp_c is None and m.supply_v is None
    assert ImuSample.from_json(m.to_json()) == m


def test_nan_does_not_silently_round_trip():
    # JSON has no NaN: a NaN float is not a valid bus value for a required field.
    m = ReferenceAttitude(**COMMON, quat_wxyz=(math.nan, 0, 0, 0), euler_rad=(0, 0, 0))
    with pytest.raises(ValidationError):
        ReferenceAttitude.from_json(m.to_json())


def test_key_expressions():
    assert keys.imu("rig1") == "triax/rig1/imu"
    assert keys.encoder("rig1") == "triax/rig1/encoder"
    assert keys.reference("rig1") == "triax/rig1/reference"
    assert keys.attitude("rig1", "madgwick") == "triax/rig1/attitude/madgwick"
    assert keys.evaluation("rig1", "ekf") == "triax/rig1/eval/ekf"
    assert keys.error("rig1", "ekf") == "triax/rig1/error/ekf"
    assert keys.parse(keys.error("rig1", "ekf")) == ("rig1", "error", "ekf")
    assert keys.health("rig1", "ingest") == "triax/rig1/health/ingest"
    assert keys.health("*", "*") == "triax/*/health/*"
    for bad in ("", "a/b", "a b", "**"):
        with pytest.raises(ValueError):
            keys.imu(bad)


def test_keys_parse_what_the_builders_make():
    from triax.schemas import schema_for_key

    built = {keys.imu("r1"): ("imu", None, ImuSample),
             keys.encoder("r1"): ("encoder", None, EncoderSample),
             keys.reference("r1"): ("reference", None, ReferenceAttitude),
             keys.attitude("r1", "madgwick"): ("attitude", "madgwick", AttitudeEstimate),
             keys.evaluation("r1", "vqf"): ("eval", "vqf", EvaluationStats),
             keys.health("r1", "ingest"): ("health", "ingest", ServiceHealth)}
    for key, (kind, name, schema) in built.items():
        assert keys.parse(key) == keys.KeyParts("r1", kind, name)
        assert keys.kind(key) == kind
        assert schema_for_key(key) is schema
        assert keys.rekey(key, "r2") == key.replace("/r1/", "/r2/", 1)
    for other in ("triax/r1", "triax/r1/imu/x", "triax/r1/attitude", "foo/r1/imu",
                  "triax/r1/bogus", "/tf/r1/madgwick"):
        assert keys.parse(other) is None and schema_for_key(other) is None
    with pytest.raises(ValueError):
        keys.rekey(keys.imu("r1"), "a/b")
