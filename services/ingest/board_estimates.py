"""A source's own attitude estimates (:class:`~.records.BoardAttitudeRecord`) → one
:class:`~triax.schemas.AttitudeBatch` of variant :data:`~.records.BOARD_VARIANT`, published by
ingest on ``triax/<rig>/attitude/board`` beside the estimators' variants, so the evaluator
scores it and the recorder keeps it like any other.

Each estimate's ``input_seq`` and ``input_t_device_ns`` are those of the IMU sample it belongs
to (the evaluator's join); its host times are when its frame was read.
"""

from __future__ import annotations

from triax.schemas import AttitudeBatch
from triax.services.ingest.records import BOARD_VARIANT, BoardAttitudeRecord

from triax.conventions import quat_to_euler

#: The ``params_hash`` the board's estimates carry: its filter's parameters are compiled in.
BOARD_PARAMS = "firmware"


class BoardEstimates:
    """Numbers the board's estimates (``seq``, one per estimate) and makes their batches."""

    def __init__(self, rig: str, source: dict) -> None:
        self.rig = rig
        self.source = source
        self.seq = 0
        self._last_input: int | None = None

    def batch(self, records: list[BoardAttitudeRecord], t_host_ns: list[int]) -> AttitudeBatch:
        import numpy as np

        quats = np.array([r.quat_wxyz for r in records], dtype=float)
        eulers = quat_to_euler(quats)
        gaps = []
        for r in records:
            gaps.append(self._last_input is not None and r.seq != self._last_input + 1)
            self._last_input = r.seq
        n = len(records)
        out = AttitudeBatch(
            rig=self.rig, **self.source, variant=BOARD_VARIANT, params_hash=BOARD_PARAMS,
            seq=list(range(self.seq, self.seq + n)), t_device_ns=[r.t_device_ns for r in records],
            t_host_ns=t_host_ns, quat_wxyz=quats.tolist(), euler_rad=eulers.tolist(),
            flags=[r.flags for r in records], input_seq=[r.seq for r in records],
            input_t_device_ns=[r.t_device_ns for r in records], input_t_host_ns=t_host_ns,
            latency_s=[0.0] * n, gap=gaps)
        self.seq += n
        return out
