"""What Foxglove (or Lichtblick) sees of the bus: the channel each message goes on and its
encoded bytes — the one place both the recorder (MCAP files, :mod:`triax.recording`) and the
live bridge (``triax foxglove``) take them from, so a file and the live stream carry the same
channels, schemas and payloads.

**Bus channels**: topic = the bus key (``triax/<rig>/imu`` …), the bus's bytes unchanged,
channel metadata ``{"key": KEY}``: a data stream's batches in CDR (message encoding ``cdr``,
schema encoding ``ros2msg``: the ``.msg`` definitions :mod:`triax.schemas.codec` generates,
schema name the ROS type ``triax_msgs/msg/ImuBatch`` …), anything else JSON (``json``,
``jsonschema``: the model's JSON Schema, named by its ``SCHEMA_NAME``).

**Derived channels** (metadata ``{"derived_from": KEY}``), from :class:`Deriver` — made from
the evaluator's error stream (``triax/<rig>/error/<variant>``: the pairs it scored, thinned to
about ``--error-hz``; nothing here pairs estimates and references again) and its statistics:

- ``/tf/<rig>/<variant>``, ``/tf/<rig>/reference``: ``foxglove.FrameTransform`` — the SDK's own
  message type (``foxglove.messages``), protobuf with the SDK's schema — parent ``ned``, child
  ``imu_<variant>`` / ``imu_reference``, rotation = the body→NED quaternion as scored (the
  estimate with the declination added), translation 0;
- ``/tf/static``: ``world`` → ``ned`` (so a z-up ``world`` display frame shows NED the right
  way up), at least once a second of log time;
- ``/euler_deg/<rig>/<variant>``, ``/euler_deg/<rig>/reference``: ``triax.EulerDeg`` (Z-Y-X,
  degrees);
- ``/euler_err_deg/<rig>/<variant>``: ``triax.EulerDeg``, the evaluator's roll, pitch, yaw
  error of the pair (estimate − reference, wrapped into [−180°, 180°));
- ``/rms/<rig>``: ``triax.RmsTable``, every variant's latest run and window RMS, one row each
  (at most :data:`MAX_VARIANTS` per rig), on each EvaluationStats.

The reference's channels are written once per reference sample (the first variant's error of
it brings it). Every derived message's log time is the bus message's; state is bounded
whatever the bus sends. Not thread-safe: one caller at a time.
"""

from __future__ import annotations

import functools
import json
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3

from triax.conventions import Q_ENU_FROM_NED
from triax.schemas import AttitudeError, EvaluationStats, keys
from triax.schemas.base import Message
from triax.schemas.codec import Columns, Layout
from triax.schemas.derived import EulerDeg, RmsRow, RmsTable, Time

JSON = "json"
JSON_SCHEMA = "jsonschema"
CDR = "cdr"
ROS2MSG = "ros2msg"
PARENT_FRAME = "ned"
WORLD_FRAME = "world"
TF_STATIC_TOPIC = "/tf/static"
#: How often (log time) the static world → ned transform is repeated.
STATIC_TF_PERIOD_NS = 1_000_000_000
MAX_REFERENCES = 4096  #: reference samples remembered as shown (all rigs)
MAX_VARIANTS = 64  #: rows of an RMS table; statistics kept at most for 4× as many (rig, variant)


@dataclass(frozen=True)
class ChannelSpec:
    """A channel as Foxglove and MCAP know it."""

    topic: str
    message_encoding: str
    schema_name: str  #: "" for a channel without schema
    schema_encoding: str
    schema_data: bytes
    metadata: dict[str, str] = field(default_factory=dict, hash=False, compare=False)


@dataclass(frozen=True)
class Output:
    """One message on one channel."""

    channel: ChannelSpec
    data: bytes
    publish_time_ns: int
    sequence: int


@functools.cache
def _model_schema(model) -> bytes:
    return json.dumps(model.json_schema(), sort_keys=True).encode()


def bus_channel(key: str, schema: type[Message]) -> ChannelSpec:
    """The channel of bus key ``key`` carrying ``schema`` as JSON."""
    return ChannelSpec(key, JSON, schema.SCHEMA_NAME, JSON_SCHEMA, _model_schema(schema),
                       {"key": key})


def batch_channel(key: str, lay: Layout) -> ChannelSpec:
    """The channel of a data stream's batches on ``key``: CDR, its ``.msg`` definitions."""
    return ChannelSpec(key, CDR, lay.ros_name, ROS2MSG, lay.msg.encode(), {"key": key})


def unknown_channel(key: str) -> ChannelSpec:
    """A bus key without a known schema: its bytes, schema-less."""
    return ChannelSpec(key, "", "", "", b"", {"key": key, "schema": "unknown"})


def frame_transform_channel(topic: str, derived_from: str) -> ChannelSpec:
    schema = FrameTransform.get_schema()
    return ChannelSpec(topic, schema.encoding, schema.name, schema.encoding, schema.data,
                       {"derived_from": derived_from})


def _display_channel(topic: str, model, derived_from: str) -> ChannelSpec:
    return ChannelSpec(topic, JSON, model.SCHEMA_NAME, JSON_SCHEMA, _model_schema(model),
                       {"derived_from": derived_from})


def frame_transform(log_time_ns: int, parent: str, child: str, quat_wxyz) -> bytes:
    """A ``foxglove.FrameTransform`` (protobuf): the child frame's orientation in the parent."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    ns = max(0, int(log_time_ns))
    return FrameTransform(timestamp=Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000),
                          parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=0.0, y=0.0, z=0.0),
                          rotation=Quaternion(x=x, y=y, z=z, w=w)).encode()


def child_frame(variant: str | None) -> str:
    """``imu_<variant>`` for an estimate, ``imu_reference`` for the reference (None)."""
    return "imu_reference" if variant is None else f"imu_{variant}"


def _euler(timestamp: Time, seq: int, v) -> bytes:
    return EulerDeg(timestamp=timestamp, seq=seq, roll_deg=float(v[0]), pitch_deg=float(v[1]),
                    yaw_deg=float(v[2])).model_dump_json().encode()


def _row(s: EvaluationStats) -> RmsRow:
    w = s.window
    return RmsRow(variant=s.variant, n_run=s.n_run, run_roll_deg=s.run.roll_deg,
                  run_pitch_deg=s.run.pitch_deg, run_yaw_deg=s.run.yaw_deg,
                  run_total_deg=s.run.total_deg,
                  window_roll_deg=w.roll_deg if w else None,
                  window_pitch_deg=w.pitch_deg if w else None,
                  window_yaw_deg=w.yaw_deg if w else None,
                  window_total_deg=w.total_deg if w else None, n_missing=s.n_missing)


class Deriver:
    """Error-stream batches and statistics → the derived channels' messages (see the
    module)."""

    def __init__(self) -> None:
        self._last_static_ns: int | None = None
        self._static_seq = 0  #: the next /tf/static message's sequence
        #: per rig, the next reference message's sequence (written once per input_seq, from
        #: whichever variant's error came first: a counter of its own, gap-free when nothing
        #: is lost)
        self._ref_seq: OrderedDict[str, int] = OrderedDict()
        self._shown_refs: OrderedDict[tuple[str, int], None] = OrderedDict()
        self._stats: OrderedDict[tuple[str, str], RmsRow] = OrderedDict()
        self.dropped_variants = 0  #: statistics of variants beyond an RMS table's rows

    def derive(self, key: str, msg, log_time_ns: int) -> list[Output]:
        if isinstance(msg, Columns):
            return self._errors(key, msg, log_time_ns) if msg.sample is AttitudeError else []
        if isinstance(msg, EvaluationStats):
            return self._table(msg, log_time_ns)
        return []

    def _static(self, log_time_ns: int) -> list[Output]:
        if self._last_static_ns is not None and \
                log_time_ns - self._last_static_ns < STATIC_TF_PERIOD_NS:
            return []
        n = self._static_seq
        self._static_seq += 1
        self._last_static_ns = log_time_ns
        ch = frame_transform_channel(TF_STATIC_TOPIC, "static")
        return [Output(ch, frame_transform(log_time_ns, WORLD_FRAME, PARENT_FRAME,
                                           Q_ENU_FROM_NED), log_time_ns, n)]

    def _errors(self, key: str, err: Columns, log_time_ns: int) -> list[Output]:
        rig, variant = err.rig, err.variant
        out = self._static(log_time_ns)
        stamp = Time.of(log_time_ns)
        tf = frame_transform_channel(f"/tf/{rig}/{variant}", key)
        euler = _display_channel(f"/euler_deg/{rig}/{variant}", EulerDeg, key)
        error = _display_channel(f"/euler_err_deg/{rig}/{variant}", EulerDeg, key)
        ref_tf = frame_transform_channel(f"/tf/{rig}/reference", key)
        ref_euler = _display_channel(f"/euler_deg/{rig}/reference", EulerDeg, key)
        child = child_frame(variant)
        host = np.asarray(err.t_host_ns).tolist()
        # the MCAP sequence of a variant's channels is the error stream's own seq (thinned
        # for display, gap-free when nothing is lost); the messages name the IMU sample
        own = np.asarray(err.seq).tolist()
        for i, seq in enumerate(np.asarray(err.input_seq).tolist()):
            t, n = host[i], own[i]
            out += [Output(tf, frame_transform(log_time_ns, PARENT_FRAME, child,
                                               err.quat_wxyz[i]), t, n),
                    Output(euler, _euler(stamp, seq, err.euler_deg[i]), t, n),
                    Output(error, _euler(stamp, seq, err.error_deg[i]), t, n)]
            ref = (rig, seq)
            if ref in self._shown_refs:
                continue
            self._shown_refs[ref] = None
            while len(self._shown_refs) > MAX_REFERENCES:
                self._shown_refs.popitem(last=False)
            n = self._next_ref_seq(rig)
            out += [Output(ref_tf, frame_transform(log_time_ns, PARENT_FRAME, child_frame(None),
                                                   err.ref_quat_wxyz[i]), t, n),
                    Output(ref_euler, _euler(stamp, seq, err.ref_euler_deg[i]), t, n)]
        return out

    def _next_ref_seq(self, rig: str) -> int:
        n = self._ref_seq.pop(rig, 0)
        self._ref_seq[rig] = n + 1  # the latest rig last: the longest silent goes first
        while len(self._ref_seq) > MAX_VARIANTS:
            self._ref_seq.popitem(last=False)
        return n

    def _table(self, s: EvaluationStats, log_time_ns: int) -> list[Output]:
        k = (s.rig, s.variant)
        rows = [v for (rig, _), v in self._stats.items() if rig == s.rig]
        if k not in self._stats and len(rows) >= MAX_VARIANTS:
            self.dropped_variants += 1
            return []
        self._stats[k] = _row(s)
        self._stats.move_to_end(k)
        while len(self._stats) > 4 * MAX_VARIANTS:
            self._stats.popitem(last=False)
        rows = sorted((v for (rig, _), v in self._stats.items() if rig == s.rig),
                      key=lambda v: v.variant)
        table = RmsTable(timestamp=Time.of(log_time_ns), window_s=s.window_s, rows=rows)
        ch = _display_channel(f"/rms/{s.rig}", RmsTable, keys.evaluation(s.rig, "*"))
        return [Output(ch, table.model_dump_json().encode(), s.t_host_ns, s.seq)]
