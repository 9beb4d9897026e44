"""The bench's observer: a subscriber to the rig's data streams that counts what arrived and
its latency from ingest's host time (through the wire codec, :mod:`triax.schemas.codec`), and
the recorder's row read back from its MCAP files."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np


# ---- the observer --------------------------------------------------------------------------
class StreamStats:
    """Arrivals of one stream: sequence numbers, ingest host times and arrival times (plain
    lists while running: the observer must stay cheap)."""

    def __init__(self) -> None:
        self.seqs: list[int] = []
        self.t_in: list[int] = []
        self.t_arrival: list[int] = []  # one per sample
        self.received = 0

    def add(self, seqs, t_ingest_ns, t_now_ns: int) -> None:
        self.seqs += seqs
        self.t_in += t_ingest_ns
        self.t_arrival += [t_now_ns] * len(seqs)
        self.received += len(seqs)

    def latencies(self) -> np.ndarray:
        """Arrival − ingest host time per sample, ms."""
        return (np.asarray(self.t_arrival, dtype=np.int64)
                - np.asarray(self.t_in, dtype=np.int64)) * 1e-6

    def unique(self) -> int:
        return len(set(self.seqs))


class Observer:
    """Subscribes to the rig's data streams and keeps :class:`StreamStats`: a measuring tool
    in its own run — it reads each batch through the one receive path every consumer uses
    (:class:`triax.bus.Receiver`: the codec's checks, the names), taking every source."""

    def __init__(self, bus, rig: str) -> None:
        from triax.bus import Receiver
        from triax.schemas import keys

        self.streams: dict[str, StreamStats] = {}
        self.first_ns: int | None = None  #: ingest host time of the first IMU sample seen
        self.last_ns: int | None = None
        self._lock = threading.Lock()
        self._keys = keys
        self._receiver = Receiver()
        self.subs = [bus.subscribe_raw(f"{keys.PREFIX}/{rig}/**", self._on)]

    def _stream(self, name: str) -> StreamStats:
        s = self.streams.get(name)
        if s is None:
            s = self.streams[name] = StreamStats()
        return s

    def _on(self, key: str, payload: bytes) -> None:
        now = time.time_ns()
        name = self._keys.stream(key)
        if name is None:
            return
        with self._lock:
            cols = self._receiver.receive(key, payload)
            if cols is None or not hasattr(cols, "layout"):  # a stream end, or invalid
                return
            if name.startswith("attitude."):
                self._stream(name.replace(".", "/", 1)).add(
                    cols.input_seq.tolist(), cols.input_t_host_ns.tolist(), now)
                return
            if name.startswith("error."):
                return
            t = cols.t_host_ns.tolist()
            self._stream(name).add(cols.seq.tolist(), t, now)
            if name == "imu":
                if self.first_ns is None:
                    self.first_ns = t[0]
                self.last_ns = t[-1]

    def received(self, name: str) -> int:
        with self._lock:
            s = self.streams.get(name)
            return s.received if s else 0

    def close(self) -> None:
        for s in self.subs:
            s.close()


def percentiles(lat_ms: np.ndarray) -> dict[str, float | None]:
    if lat_ms.size == 0:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None}
    p50, p99 = np.percentile(lat_ms, [50, 99])
    return {"p50_ms": round(float(p50), 3), "p99_ms": round(float(p99), 3),
            "max_ms": round(float(lat_ms.max()), 3)}


def recorder_row(out_dir: Path, rig: str) -> tuple[int, np.ndarray]:
    """Data samples in the recordings (imu, encoder, reference, attitude) and their latency
    from ingest's host time to the recorder's receipt (log time), ms."""
    from triax.recording import LogReader
    from triax.schemas import keys

    n = 0
    lat: list[np.ndarray] = []
    for path in sorted(out_dir.glob("*.mcap")):
        for rec in LogReader(path):
            kind = keys.kind(rec.topic)
            if not rec.is_bus or kind not in ("imu", "encoder", "reference", "attitude"):
                continue
            parts = keys.parse(rec.topic)
            if parts is None or parts.rig != rig:
                continue
            batch = rec.batch()
            if batch is None:
                continue
            t_in = batch.input_t_host_ns if kind == "attitude" else batch.t_host_ns
            t_in = np.asarray(t_in, dtype=np.int64)
            n += len(batch)
            lat.append((rec.log_time_ns - np.asarray(t_in, dtype=np.int64)) * 1e-6)
    return n, (np.concatenate(lat) if lat else np.zeros(0))
