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
from triax.services.ingest.protocol import ImuRecord

log = logging.getLogger("triax.ingest")

#: A reading beyond these is no measurement (a garbled number, a unit mix-up by 10⁶): the
#: sample is skipped and counted. Wider than any MEMS range (±4000 °/s is 70 rad/s, ±200 g).
MAX_GYR_RAD_S = 200.0
MAX_ACC_M_S2 = 2000.0
MAX_MAG_GAUSS = 100.0
_NAN3 = np.full(3, np.nan)


def _vector(values, limit: float) -> np.ndarray | None:
    """Three finite values within ±limit, or None."""
    try:
        v = np.array([float(x) for x in values], dtype=float)
    except (TypeError, ValueError, OverflowError):
        return None
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.any(np.abs(v) > limit):
        return None
    return v


def sensor_record(seq: int, t_device_ns: int, gyr_rad_s, acc_m_s2, mag_gauss=None,
                  temp_c: float | None = None) -> ImuRecord | None:
    """One sample in SI units (gyro rad/s, specific force m/s², field gauss), or None when the
    gyro or the accelerometer is missing, not finite or out of bounds. A magnetometer that is
    absent, not finite, out of bounds or exactly zero (a board without one sends zeros) becomes
    NaN, which ingest publishes as "not measured" (ImuSample.missing): the filters run 6D."""
    gyr = _vector(gyr_rad_s, MAX_GYR_RAD_S)
    acc = _vector(acc_m_s2, MAX_ACC_M_S2)
    if gyr is None or acc is None:
        return None
    mag = None if mag_gauss is None else _vector(mag_gauss, MAX_MAG_GAUSS)
    if mag is None or not np.any(mag):
        mag = _NAN3.copy()
    if temp_c is not None and not (math.isfinite(temp_c) and -100.0 <= temp_c <= 300.0):
        temp_c = None
    reading = AdisReading(supply_v=None, gyr_rad_s=gyr, acc_m_s2=acc, mag_gauss=mag,
                          temp_c=temp_c, aux_adc_v=None, nd_mask=0xFFF, ea_mask=0)
    return ImuRecord(seq, t_device_ns, reading)


def unit_quat(q) -> tuple[float, float, float, float] | None:
    """``[w, x, y, z]`` normalised, or None when it is not finite or far from unit length (a
    source's "no estimate yet" zeros, a garbled value)."""
    v = _vector(q[1:], 2.0)
    try:
        w = float(q[0])
    except (TypeError, ValueError, OverflowError):
        return None
    if v is None or not math.isfinite(w):
        return None
    n = math.sqrt(w * w + float(v @ v))
    if not 0.5 < n < 1.5:
        return None
    return (w / n, *(float(x) / n for x in v))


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


class DecoderBase:
    """A decoder that decodes while it scans: :meth:`records` gives the scanned items back."""

    @staticmethod
    def records(items: list) -> list:
        return items

    def feed(self, data: bytes) -> list:
        return self.scan(data)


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
