"""What Foxglove (or Lichtblick) sees of the bus: the channel each message goes on and its
encoded bytes — the one place both the recorder (MCAP files, :mod:`triax.recording`) and the
live bridge (``triax foxglove``) take them from, so a file and the live stream carry the same
channels, schemas and payloads.

**Bus channels**: topic = the bus key (``triax/<rig>/imu`` …), message encoding ``json`` (the
bus's bytes, unchanged), schema = the model's JSON Schema (``jsonschema``) named by its
``SCHEMA_NAME``; channel metadata ``{"key": KEY}``.

**Derived channels** (metadata ``{"derived_from": KEY}``), from :class:`Deriver`:

- ``/tf/<rig>/<variant>``, ``/tf/<rig>/reference``: ``foxglove.FrameTransform`` — the SDK's own
  message type (``foxglove.messages``), protobuf with the SDK's schema — parent ``ned``, child
  ``imu_<variant>`` / ``imu_reference``, rotation = the body→NED quaternion, translation 0;
- ``/tf/static``: ``world`` → ``ned`` (so a z-up ``world`` display frame shows NED the right
  way up), at least once a second of log time;
- ``/euler_deg/<rig>/<variant>``, ``/euler_deg/<rig>/reference``: ``triax.EulerDeg`` (Z-Y-X,
  degrees);
- ``/euler_err_deg/<rig>/<variant>``: ``triax.EulerDeg``, the estimate minus the reference of
  the same sample (its ``input_seq`` = the reference's ``seq``), wrapped into [−180°, 180°),
  with the evaluator's declination (``EvaluationStats.declination_deg``) added to the heading
  as the evaluator scores it. Whichever of the two arrives second makes it (the estimate's
  stamp and seq): the last :data:`MAX_REFERENCES` references and as many waiting estimates
  are kept;
- ``/rms/<rig>``: ``triax.RmsTable``, every variant's latest run and window RMS, one row each
  (at most :data:`MAX_VARIANTS` per rig), on each EvaluationStats.

**Batches** (``AttitudeBatch``, ``ReferenceBatch``: what the live bus carries) give the
channels of their samples. Above :data:`MAX_DERIVED_HZ` a rig's derived channels are thinned:
only the samples whose ``seq`` (an estimate's ``input_seq``) is a multiple of the rig's
*stride* — ``round(rate / MAX_DERIVED_HZ)``, set from the first batch that shows the rate (its
seqs over its device times) — so an estimate and its reference are kept together and give
their error. A display needs no more, and deriving every sample of six 1 kHz streams would
cost more than estimating them. The bus channels themselves carry everything.

Every derived message's log time is the bus message's; state is bounded whatever the bus
sends. Not thread-safe: one caller at a time.
"""

from __future__ import annotations

import functools
import json
import math
import re
from collections import OrderedDict
from dataclasses import dataclass, field

from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3

from triax.conventions import Q_ENU_FROM_NED
from triax.schemas import (
    AttitudeBatch,
    AttitudeEstimate,
    EvaluationStats,
    ReferenceAttitude,
    ReferenceBatch,
    keys,
)
from triax.schemas.base import Batch, Message
from triax.schemas.derived import EulerDeg, RmsRow, RmsTable, Time

JSON = "json"
JSON_SCHEMA = "jsonschema"
PARENT_FRAME = "ned"
WORLD_FRAME = "world"
TF_STATIC_TOPIC = "/tf/static"
#: How often (log time) the static world → ned transform is repeated.
STATIC_TF_PERIOD_NS = 1_000_000_000
MAX_REFERENCES = 4096  #: reference samples kept for the error channels (all rigs)
MAX_VARIANTS = 64  #: rows of an RMS table; statistics kept at most for 4× as many (rig, variant)
MAX_DERIVED_HZ = 100.0  #: samples a second per derived stream, about, at most (see the module)
MAX_RIGS = 64  #: rigs whose stride is kept
_DEG = 180.0 / math.pi
#: The join column of an attitude or reference batch, read without decoding it.
_JOIN_COLUMN = {"attitude": re.compile(rb'"input_seq":\[([0-9,]{1,2100})\]'),
                "reference": re.compile(rb'"seq":\[([0-9,]{1,2100})\]')}
_RIG = re.compile(rb'^\{"rig":"([A-Za-z0-9_.\-]{1,64})"')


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
    """The channel of bus key ``key`` carrying ``schema``."""
    return ChannelSpec(key, JSON, schema.SCHEMA_NAME, JSON_SCHEMA, _model_schema(schema),
                       {"key": key})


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


def child_frame(message: AttitudeEstimate | ReferenceAttitude) -> str:
    """``imu_<variant>`` for an estimate, ``imu_reference`` for the reference."""
    if isinstance(message, AttitudeEstimate):
        return f"imu_{message.variant}"
    return "imu_reference"


def _join_seq(msg: AttitudeEstimate | ReferenceAttitude) -> int:
    return msg.input_seq if isinstance(msg, AttitudeEstimate) else msg.seq


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _finite(*values) -> bool:
    return all(math.isfinite(v) for v in values)


def _bound(table: OrderedDict) -> None:
    while len(table) > MAX_REFERENCES:
        table.popitem(last=False)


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
    """Bus messages → the derived channels' messages (see the module)."""

    def __init__(self) -> None:
        self._last_static_ns: int | None = None
        self._refs: OrderedDict[tuple[str, int], tuple[float, float, float]] = OrderedDict()
        #: estimates whose reference has not arrived: (rig, input_seq) → [(key, estimate)]
        self._waiting: OrderedDict[tuple[str, int], list] = OrderedDict()
        self._stats: OrderedDict[tuple[str, str], tuple[RmsRow, float, float]] = OrderedDict()
        self.dropped_variants = 0  #: statistics of variants beyond an RMS table's rows
        self._stride: OrderedDict[str, int] = OrderedDict()  #: rig → derive every n-th seq

    def derive(self, key: str, msg: Message | Batch, log_time_ns: int) -> list[Output]:
        if isinstance(msg, (AttitudeBatch, ReferenceBatch)):
            return self._batch(key, msg, log_time_ns)
        if isinstance(msg, (AttitudeEstimate, ReferenceAttitude)):
            if not self._kept(msg.rig, _join_seq(msg)):
                return []
            if not _finite(*msg.quat_wxyz, *msg.euler_rad):
                return []
            out = self._static(log_time_ns)
            out += self._attitude(key, msg, log_time_ns)
            return out
        if isinstance(msg, EvaluationStats):
            return self._table(msg, log_time_ns)
        return []

    def _batch(self, key: str, batch, log_time_ns: int) -> list[Output]:
        self._learn_stride(batch)
        seqs = batch.input_seq if isinstance(batch, AttitudeBatch) else batch.seq
        out: list[Output] = []
        for i, s in enumerate(seqs):
            if self._kept(batch.rig, s):
                out += self.derive(key, batch.at(i), log_time_ns)
        return out

    def stride(self, rig: str) -> int:
        """Every how many seqs a sample of ``rig`` is derived (1 until its rate is known)."""
        return self._stride.get(rig, 1)

    def _kept(self, rig: str, seq: int) -> bool:
        return seq % self._stride.get(rig, 1) == 0

    def _learn_stride(self, batch) -> None:
        if batch.rig in self._stride or len(batch) < 2:
            return
        est = isinstance(batch, AttitudeBatch)
        seq = batch.input_seq if est else batch.seq
        t = batch.input_t_device_ns if est else batch.t_device_ns
        if seq[-1] > seq[0] and t[-1] > t[0]:
            rate_hz = (seq[-1] - seq[0]) / ((t[-1] - t[0]) * 1e-9)
            self._stride[batch.rig] = max(1, round(rate_hz / MAX_DERIVED_HZ))
            while len(self._stride) > MAX_RIGS:
                self._stride.popitem(last=False)

    def wants(self, kind: str | None, payload: bytes) -> bool:
        """Whether a batch's JSON on a key of ``kind`` holds a sample to derive (read from its
        text, without decoding it): False only when it surely does not."""
        column = _JOIN_COLUMN.get(kind or "")
        if column is None:
            return False
        rig = _RIG.match(payload)
        found = column.search(payload)
        if rig is None or found is None:
            return True
        stride = self._stride.get(rig.group(1).decode())
        if stride is None:
            return True
        return any(int(s) % stride == 0 for s in found.group(1).split(b","))

    def _static(self, log_time_ns: int) -> list[Output]:
        if self._last_static_ns is not None and \
                log_time_ns - self._last_static_ns < STATIC_TF_PERIOD_NS:
            return []
        n = 0 if self._last_static_ns is None else self._last_static_ns + 1
        self._last_static_ns = log_time_ns
        ch = frame_transform_channel(TF_STATIC_TOPIC, "static")
        return [Output(ch, frame_transform(log_time_ns, WORLD_FRAME, PARENT_FRAME,
                                           Q_ENU_FROM_NED), log_time_ns, n)]

    def _attitude(self, key: str, msg, log_time_ns: int) -> list[Output]:
        is_est = isinstance(msg, AttitudeEstimate)
        name = msg.variant if is_est else "reference"
        r, p, y = (v * _DEG for v in msg.euler_rad)
        out = [
            Output(frame_transform_channel(f"/tf/{msg.rig}/{name}", key),
                   frame_transform(log_time_ns, PARENT_FRAME, child_frame(msg), msg.quat_wxyz),
                   msg.t_host_ns, msg.seq),
            Output(_display_channel(f"/euler_deg/{msg.rig}/{name}", EulerDeg, key),
                   EulerDeg(timestamp=Time.of(log_time_ns), seq=msg.seq, roll_deg=r,
                            pitch_deg=p, yaw_deg=y).model_dump_json().encode(),
                   msg.t_host_ns, msg.seq),
        ]
        join = (msg.rig, msg.input_seq if is_est else msg.seq)
        if not is_est:
            self._refs[join] = (r, p, y)
            self._refs.move_to_end(join)
            _bound(self._refs)
            for est_key, est in self._waiting.pop(join, ()):
                out.append(self._error(est_key, est, (r, p, y), log_time_ns))
            return out
        ref = self._refs.get(join)
        if ref is not None:
            out.append(self._error(key, msg, ref, log_time_ns))
        else:
            waiting = self._waiting.setdefault(join, [])
            if len(waiting) < MAX_VARIANTS:
                waiting.append((key, msg))
            _bound(self._waiting)
        return out

    def _error(self, key: str, est: AttitudeEstimate, ref, log_time_ns: int) -> Output:
        """The estimate's Euler error against the reference angles ``ref`` (degrees)."""
        r, p, y = (v * _DEG for v in est.euler_rad)
        decl = self._stats.get((est.rig, est.variant), (None, 0.0))[1]
        err = EulerDeg(timestamp=Time.of(log_time_ns), seq=est.seq,
                       roll_deg=_wrap_deg(r - ref[0]), pitch_deg=_wrap_deg(p - ref[1]),
                       yaw_deg=_wrap_deg(y + decl - ref[2]))
        return Output(_display_channel(f"/euler_err_deg/{est.rig}/{est.variant}", EulerDeg,
                                       key),
                      err.model_dump_json().encode(), est.t_host_ns, est.seq)

    def _table(self, s: EvaluationStats, log_time_ns: int) -> list[Output]:
        k = (s.rig, s.variant)
        rows = [v for (rig, _), v in self._stats.items() if rig == s.rig]
        if k not in self._stats and len(rows) >= MAX_VARIANTS:
            self.dropped_variants += 1
            return []
        self._stats[k] = (_row(s), s.declination_deg, s.window_s)
        self._stats.move_to_end(k)
        while len(self._stats) > 4 * MAX_VARIANTS:
            self._stats.popitem(last=False)
        rows = sorted((v for (rig, _), v in self._stats.items() if rig == s.rig),
                      key=lambda v: v[0].variant)
        table = RmsTable(timestamp=Time.of(log_time_ns), window_s=s.window_s,
                         rows=[v[0] for v in rows])
        ch = _display_channel(f"/rms/{s.rig}", RmsTable, keys.evaluation(s.rig, "*"))
        return [Output(ch, table.model_dump_json().encode(), s.t_host_ns, s.seq)]
