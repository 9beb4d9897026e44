"""What every input format's decoder shares: the sample record it builds, the bounds every value
is checked against before it becomes one, and the splitting of a byte stream into lines.

A decoder (see :mod:`triax.services.ingest.formats`) turns bytes into records — the
:class:`~triax.services.ingest.protocol.ImuRecord` of a sensor sample, the source's own attitude
as a :class:`~triax.services.ingest.records.BoardAttitudeRecord` — and counts what it skips.
Nothing in a decoder raises on input.
"""

from __future__ import annotations

import argparse
import logging
import math

import numpy as np
from triax.services.ingest.adis16405 import AdisReading
from triax.services.ingest.decoder import DecoderBase
from triax.services.ingest.protocol import ImuRecord

log = logging.getLogger("triax.ingest")

#: A reading beyond these is no measurement (a garbled number, a unit mix-up by 10⁶): the
#: sample is skipped and counted. Wider than any MEMS range (±4000 °/s is 70 rad/s, ±200 g).
MAX_GYR_RAD_S = 200.0
MAX_ACC_M_S2 = 2000.0
MAX_MAG_GAUSS = 100.0
_NAN3 = np.full(3, np.nan)


def within(v, limit: float) -> np.ndarray:
    """Per row of ``v`` (…, 3): every value finite and within ±limit."""
    return (np.abs(np.asarray(v, dtype=float)) <= limit).all(axis=-1)  # NaN compares False


def usable(gyr_rad_s, acc_m_s2, mag_gauss=None) -> tuple[np.ndarray, np.ndarray | None]:
    """The rule :func:`sensor_record` applies, over rows (N, 3): which samples are usable (gyro
    and accelerometer within :data:`MAX_GYR_RAD_S`, :data:`MAX_ACC_M_S2`), and which of their
    magnetometers (within :data:`MAX_MAG_GAUSS` and not exactly zero: a board without one sends
    zeros; None without a magnetometer). Recordings are read with it too
    (:func:`triax.readers.streams.build_trial`)."""
    ok = within(gyr_rad_s, MAX_GYR_RAD_S) & within(acc_m_s2, MAX_ACC_M_S2)
    if mag_gauss is None:
        return ok, None
    mag = np.asarray(mag_gauss, dtype=float)
    return ok, within(mag, MAX_MAG_GAUSS) & np.any(mag != 0.0, axis=-1)


def _vector(values) -> np.ndarray | None:
    """Three numbers as a float array, or None."""
    try:
        v = np.array([float(x) for x in values], dtype=float)
    except (TypeError, ValueError, OverflowError):
        return None
    return v if v.shape == (3,) else None


def sensor_record(seq: int, t_device_ns: int, gyr_rad_s, acc_m_s2, mag_gauss=None,
                  temp_c: float | None = None) -> ImuRecord | None:
    """One sample in SI units (gyro rad/s, specific force m/s², field gauss), or None when the
    gyro or the accelerometer is missing, not finite or out of bounds. A magnetometer that is
    absent, not finite, out of bounds or exactly zero (a board without one sends zeros) becomes
    NaN, which ingest publishes as "not measured" (ImuSample.missing): the filters run 6D.
    The rule is :func:`usable`'s."""
    gyr, acc = _vector(gyr_rad_s), _vector(acc_m_s2)
    if gyr is None or acc is None:
        return None
    mag = None if mag_gauss is None else _vector(mag_gauss)
    ok, mag_ok = usable(gyr, acc, mag)
    if not ok:
        return None
    if mag is None or not mag_ok:
        mag = _NAN3.copy()
    if temp_c is not None and not (math.isfinite(temp_c) and -100.0 <= temp_c <= 300.0):
        temp_c = None
    reading = AdisReading(supply_v=None, gyr_rad_s=gyr, acc_m_s2=acc, mag_gauss=mag,
                          temp_c=temp_c, aux_adc_v=None, nd_mask=0xFFF, ea_mask=0)
    return ImuRecord(seq, t_device_ns, reading)


def unit_quats(q) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``[w, x, y, z]`` (N, 4) normalised (NaN where not), and which are quaternions:
    finite and near unit length (not a source's "no estimate yet" zeros, a garbled value)."""
    q = np.asarray(q, dtype=float).reshape(-1, 4)
    with np.errstate(invalid="ignore", over="ignore"):
        n = np.linalg.norm(q, axis=1)
    ok = np.isfinite(q).all(axis=1) & (n > 0.5) & (n < 1.5)
    return np.where(ok[:, None], q / np.where(ok, n, 1.0)[:, None], np.nan), ok


def unit_quat(q) -> tuple[float, float, float, float] | None:
    """One ``[w, x, y, z]`` normalised, or None (:func:`unit_quats`'s rule)."""
    try:
        v = np.array([float(x) for x in q], dtype=float)
    except (TypeError, ValueError, OverflowError):
        return None
    if v.shape != (4,):
        return None
    out, ok = unit_quats(v)
    return tuple(float(x) for x in out[0]) if ok[0] else None


class LineSplitter:
    """Bytes → complete lines (without the line end; ``\\r`` stripped), at most ``max_line``
    bytes each. A longer line is one bad line, all of it (its tail is no line of its own)."""

    def __init__(self, max_line: int = 512) -> None:
        self.max_line = max_line
        self._buf = bytearray()
        self._discarding = False
        self.bytes_in = 0
        self.overlong = 0

    def feed(self, data: bytes) -> list[bytes]:
        self.bytes_in += len(data)
        self._buf += data
        out: list[bytes] = []
        while True:
            nl = self._buf.find(b"\n")
            if nl < 0:
                if len(self._buf) > self.max_line:
                    if not self._discarding:
                        self.overlong += 1
                    self._discarding = True
                    self._buf.clear()
                return out
            line = bytes(self._buf[:nl]).rstrip(b"\r")
            del self._buf[:nl + 1]
            if self._discarding:
                self._discarding = False
            elif len(line) > self.max_line:
                self.overlong += 1
            else:
                out.append(line)

    def flush(self) -> bytes:
        """End of stream: the unterminated rest (b"" if none), which is no complete line."""
        rest = b"" if self._discarding else bytes(self._buf)
        self._buf.clear()
        self._discarding = False
        return rest.strip()


class LineDecoder(DecoderBase):
    """A decoder of text lines: its counters ``c`` (``lines``, ``bad_lines`` …), the splitter's
    overlong lines counted as bad lines, an unterminated line at the port's closing too."""

    def __init__(self, max_line: int, **counters: int) -> None:
        self.lines = LineSplitter(max_line)
        self.c = {"lines": 0, "bad_lines": 0, **counters}

    def reset_stream(self) -> list:
        if self.lines.flush():
            self.c["bad_lines"] += 1
        return []

    def counters_dict(self) -> dict[str, int]:
        c = dict(self.c)
        c["bad_lines"] += self.lines.overlong
        return {"bytes_in": self.lines.bytes_in, **c}


class OnceLog:
    """Logs each kind of skipped input once (the counters carry the totals), with an example."""

    def __init__(self) -> None:
        self._seen: set[str] = set()

    def __call__(self, kind: str, text: str, skipped: bool = True) -> None:
        if kind not in self._seen and len(self._seen) < 1000:
            self._seen.add(kind)
            if skipped:
                log.warning("%s (counted, not logged again)", text)
            else:
                log.info("%s", text)


def option_group(parser, title: str, description: str):
    """A group of a format's options in ``parser``'s help; in a group already (``triax up``'s
    "ingest" one), that group."""
    if isinstance(parser, argparse.ArgumentParser):
        return parser.add_argument_group(title, description)
    return parser
