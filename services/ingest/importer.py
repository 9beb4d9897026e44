"""``triax import``: datasets → MCAP with the bus's schemas, so they replay through the pipeline.

BROAD (:func:`broad_messages`, trials via :func:`triax.datasets.load_broad`):

- ``ImuSample`` per sample on ``triax/<rig>/imu``: ``seq`` = sample index; ``t_device_ns`` =
  ``round(index · 1e9 / rate)`` (BROAD's 2000/7 Hz gives exactly 3 500 000 ns, so the live
  estimator's dt from device times equals the offline ``1/rate``); gyro rad/s and accel m/s²
  unchanged (full float64: JSON floats round-trip exactly); **mag µT → gauss (× 0.01)**, the
  schema's unit (filters use its direction only); ``temp_c``/``supply_v`` null.
- ``ReferenceAttitude`` on ``triax/<rig>/reference`` with the same ``seq``/times: BROAD's
  body→ENU ``opt_quat`` converted to body→NED (:func:`triax.conventions.enu_to_ned`, then
  w ≥ 0), Euler angles from it, ``source = "dataset"``. **Only movement samples with a finite
  reference are written**: the movement mask travels as the presence of a reference message,
  so a live evaluator joining on ``input_seq == seq`` scores exactly the samples the offline
  evaluator scores.
- ``t_host_ns`` = ``t0_ns + t_device_ns`` (``t0_ns`` defaults to the data file's mtime, so an
  import is reproducible); log time = publish time = ``t_host_ns``.

Recordings (:func:`import_recording`: ROS 2 bags, EuRoC folders, CSV files, read by
:mod:`triax.readers`): the same messages from the trial, with ``t_device_ns`` = the sample's
stamp minus the first's, and the reference *paired with the IMU samples by time*
(:mod:`triax.pairing`) written with their ``seq``; a trial without a magnetometer has its
``mag_gauss`` flagged missing.

Thesis text log (:func:`thesis_log_messages`, format of docs/wire-protocol.md): the ingest path
itself (``ThesisLogDecoder`` + ``IngestCore``) gives ``ImuSample``, ``EncoderSample`` and the
turntable ``ReferenceAttitude``, with ``t_device_ns = index / rate`` and the same ``t_host_ns``
rule.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from triax.schemas import ImuSample, ReferenceAttitude, keys
from triax.schemas.base import Message

from triax.conventions import enu_to_ned, quat_canonical, quat_to_euler

#: BROAD's magnetometer is in µT; ImuSample.mag_gauss is gauss: 1 µT = 0.01 G.
UT_TO_GAUSS = 0.01

KeyedMessage = tuple[str, Message]


def device_times_ns(n: int, rate_hz: float) -> np.ndarray:
    """``round(k · 1e9 / rate)`` for k = 0 … n − 1, as int64."""
    return np.rint(np.arange(n, dtype=np.float64) * (1e9 / rate_hz)).astype(np.int64)


def _t0(path, t0_ns: int | None) -> int:
    return int(os.stat(path).st_mtime_ns) if t0_ns is None else int(t0_ns)


def trial_device_times_ns(trial) -> np.ndarray:
    """Device time of each sample from the trial's first: its timestamps (a recording's
    stamps, to the ns) or, without, ``index / rate``."""
    if trial.timestamps_s is None:
        return device_times_ns(len(trial), trial.rate_hz)
    return np.rint(np.asarray(trial.timestamps_s) * 1e9).astype(np.int64)


def broad_messages(trial, rig: str = "rig1", t0_ns: int = 0, start: int = 0,
                   count: int | None = None) -> Iterator[KeyedMessage]:
    """The messages of a trial (or of samples ``start … start+count``), in time order: BROAD's
    or any recording's (:mod:`triax.readers`), whose reference is already paired with the IMU
    samples.

    ``seq`` stays the sample index in the trial, so a part keeps the trial's numbering. A trial
    without a magnetometer gets its vector flagged missing (``ImuSample.missing``).
    """
    n = len(trial)
    stop = n if count is None else min(n, start + count)
    t_dev = trial_device_times_ns(trial)
    q_ned = quat_canonical(enu_to_ned(trial.quat_ref_enu))
    ref_ok = trial.movement & np.isfinite(trial.quat_ref_enu).all(axis=1)
    euler = np.full((n, 3), np.nan)
    euler[ref_ok] = quat_to_euler(q_ned[ref_ok])
    mag = trial.mag * UT_TO_GAUSS if trial.mag is not None else np.full((n, 3), np.nan)
    imu_key, ref_key = keys.imu(rig), keys.reference(rig)
    gyr, acc = trial.gyr.tolist(), trial.acc.tolist()
    magl, ql, el = mag.tolist(), q_ned.tolist(), euler.tolist()
    for i in range(start, stop):
        td = int(t_dev[i])
        common = {"rig": rig, "seq": i, "t_device_ns": td, "t_host_ns": t0_ns + td}
        yield imu_key, ImuSample(**common, gyr_rad_s=tuple(gyr[i]), acc_m_s2=tuple(acc[i]),
                                 mag_gauss=tuple(magl[i]), temp_c=None, supply_v=None)
        if ref_ok[i]:
            yield ref_key, ReferenceAttitude(**common, quat_wxyz=tuple(ql[i]),
                                             euler_rad=tuple(el[i]), source="dataset")


def thesis_log_messages(data: bytes, rig: str = "rig1", rate_hz: float = 100.0,
                        t0_ns: int = 0) -> tuple[list[KeyedMessage], dict[str, int]]:
    """Messages of a thesis text log (bytes), and the decoder's counters."""
    from triax.services.ingest.service import IngestCore
    from triax.services.ingest.thesis_log import ThesisLogDecoder

    decoder = ThesisLogDecoder(rate_hz)
    records = decoder.feed(data if data.endswith(b"\n") else data + b"\n")
    decoder.flush()
    key_of = {"imu": keys.imu(rig), "encoder": keys.encoder(rig),
              "reference": keys.reference(rig)}
    out = []
    for kind, msg in IngestCore(rig).convert(records, 0):
        if kind not in key_of:  # the (absent) magnetometer calibration's state
            continue
        out.append((key_of[kind], msg.model_copy(update={"t_host_ns":
                                                         t0_ns + msg.t_device_ns})))
    return out, decoder.counters_dict()


def write_messages(messages, out_path, *, compression: str = "zstd",
                   metadata: dict[str, str] | None = None) -> dict[str, int]:
    """Write keyed messages to one MCAP file (log time = t_host_ns); samples per topic. A
    data stream's consecutive samples go into batches (at most MAX_BATCH, in the wire codec,
    each at its last sample's log time, as a recorder receives them)."""
    from triax.schemas import MAX_BATCH, codec

    from triax.recording import LogWriter
    from triax.recording.writer import is_data

    out_path = Path(out_path)
    if out_path.parent:
        out_path.parent.mkdir(parents=True, exist_ok=True)
    counts: dict[str, int] = {}
    pending: dict[str, list] = {}
    with LogWriter(out_path, compression=compression, chunk_size=1 << 20,
                   metadata=metadata) as w:
        def flush(key: str) -> None:
            msgs = pending.pop(key, None)
            if msgs:
                w.write(key, codec.from_messages(msgs), msgs[-1].t_host_ns)

        for key, msg in messages:
            counts[key] = counts.get(key, 0) + 1
            if not is_data(type(msg)):
                w.write(key, msg, msg.t_host_ns)
                continue
            batch = pending.setdefault(key, [])
            batch.append(msg)
            if len(batch) >= MAX_BATCH:
                flush(key)
        for key in list(pending):
            flush(key)
    return counts


def import_broad(path, out_path, *, rig: str = "rig1", t0_ns: int | None = None,
                 start: int = 0, count: int | None = None,
                 compression: str = "zstd") -> dict[str, int]:
    from triax.datasets import load_broad

    trial = load_broad(path)
    t0 = _t0(path, t0_ns)
    meta = {"source": "broad", "trial": trial.name, "rate_hz": repr(trial.rate_hz),
            "samples": str(len(trial)), "movement_samples": str(int(trial.movement.sum())),
            "start": str(start), "mag_unit": "gauss (BROAD µT × 0.01)",
            "reference": "movement samples with a finite opt_quat only, body→NED"}
    return write_messages(broad_messages(trial, rig, t0, start, count), out_path,
                          compression=compression, metadata=meta)


#: A stamp later than this (2001-09-09) is a wall-clock time: an import keeps it as host time.
_EPOCH_NS = 10**18


def import_recording(fmt: str, path, out_path, options=None, *, rig: str = "rig1",
                     t0_ns: int | None = None, compression: str = "zstd"):
    """A recording (``rosbag2``, ``euroc``, ``csv``: :mod:`triax.readers`) as triax MCAP; the
    reference is the one paired with the IMU samples, written with their ``seq``. Returns the
    topic counts and the trial (its notes and pairing say what reading did).

    ``t_host_ns`` = ``t0_ns`` + the sample's time from the first; ``t0_ns`` defaults to the
    first stamp when it is a wall-clock time (bags, EuRoC), else to the file's mtime.
    """
    from triax.readers import RecordingOptions, find, reader

    paths = find(fmt, path)
    if len(paths) != 1:
        raise ValueError(f"{path} holds {len(paths)} recordings; import one at a time")
    trial = reader(fmt).load(paths[0], options or RecordingOptions())
    if t0_ns is None:
        t0_ns = trial.t0_ns if trial.t0_ns >= _EPOCH_NS else _t0(path, None)
    meta = {"source": fmt, "trial": trial.name, "path": str(path), "rate_hz": repr(trial.rate_hz),
            "samples": str(len(trial)), "first_stamp_ns": str(trial.t0_ns),
            "reference_samples": str(int(trial.movement.sum())),
            "magnetometer": "gauss" if trial.mag is not None else "none (6D)",
            "reference": "paired with the IMU samples by time (same seq), body→NED",
            "pairing": trial.pairing.describe() if trial.pairing else "no reference",
            "notes": " | ".join(trial.notes)}
    topics = write_messages(broad_messages(trial, rig, t0_ns), out_path,
                            compression=compression, metadata=meta)
    return topics, trial


def import_thesis_log(path, out_path, *, rig: str = "rig1", rate_hz: float = 100.0,
                      t0_ns: int | None = None, compression: str = "zstd"
                      ) -> tuple[dict[str, int], dict[str, int]]:
    data = Path(path).read_bytes()
    messages, counters = thesis_log_messages(data, rig, rate_hz, _t0(path, t0_ns))
    meta = {"source": "thesis-log", "file": Path(path).name, "rate_hz": repr(rate_hz),
            **{k: str(v) for k, v in counters.items()}}
    return write_messages(messages, out_path, compression=compression, metadata=meta), counters
