"""The thesis's text log (thesis-notes §5) as an input format.

Each line holds six groups of three integers, ``EST GYR ACC MAG ENC REF``:
EST estimated angles (0.1°), GYR gyro (1 mrad/s), ACC accel (1 mg, specific force as the
sensor reports it), MAG magnetometer (1 mgauss), ENC encoder counts, REF reference-IMU angles
(0.1°, when present). Like the thesis's PC program, a line is accepted when it has ≥ 12 words
(EST…MAG); ENC needs ≥ 15 and REF 18. The lines carry no time or sequence number: the line
index is the sequence number and the device time is ``index / rate_hz``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from triax.services.ingest.adis16405 import AdisReading
from triax.services.ingest.decoder import DecoderBase
from triax.services.ingest.encoders import EncoderUnwrapper
from triax.services.ingest.protocol import EncoderRecord, ImuRecord

from triax.conventions import GRAVITY_M_S2

MAX_LINE = 512
#: A word outside a 32-bit signed integer is not a logged value (the board printed 16-bit ones);
#: such a line is rejected, never converted.
WORD_LIMIT = 1 << 31


@dataclass(frozen=True)
class ThesisLine:
    est_deg: np.ndarray
    gyr_rad_s: np.ndarray
    acc_m_s2: np.ndarray
    mag_gauss: np.ndarray
    enc_counts: tuple[int, int, int] | None
    ref_deg: np.ndarray | None


def parse_line(line: str | bytes) -> ThesisLine | None:
    """One log line → :class:`ThesisLine`, or None when it is not a data line (fewer than 12
    words, a word that is not an integer, or one outside ±2³¹)."""
    if isinstance(line, bytes):
        line = line.decode("ascii", errors="replace")
    words = line.replace(",", " ").split()
    if len(words) < 12:
        return None
    try:
        v = [int(w) for w in words[:18]]
    except ValueError:
        return None
    if any(not -WORD_LIMIT <= x < WORD_LIMIT for x in v):
        return None
    return ThesisLine(
        est_deg=np.array(v[0:3], dtype=float) * 0.1,
        gyr_rad_s=np.array(v[3:6], dtype=float) * 1e-3,
        acc_m_s2=np.array(v[6:9], dtype=float) * 1e-3 * GRAVITY_M_S2,
        mag_gauss=np.array(v[9:12], dtype=float) * 1e-3,
        enc_counts=(v[12], v[13], v[14]) if len(v) >= 15 else None,
        ref_deg=np.array(v[15:18], dtype=float) * 0.1 if len(v) >= 18 else None,
    )


def format_line(est_deg, gyr_rad_s, acc_m_s2, mag_gauss, enc_counts=None, ref_deg=None) -> str:
    """Inverse of :func:`parse_line` (rounded to the log's units)."""
    groups = [np.rint(np.asarray(est_deg) / 0.1), np.rint(np.asarray(gyr_rad_s) / 1e-3),
              np.rint(np.asarray(acc_m_s2) / (1e-3 * GRAVITY_M_S2)),
              np.rint(np.asarray(mag_gauss) / 1e-3)]
    if enc_counts is not None:
        groups.append(np.asarray(enc_counts))
        if ref_deg is not None:
            groups.append(np.rint(np.asarray(ref_deg) / 0.1))
    return " ".join(str(int(x)) for g in groups for x in g)


class ThesisLogDecoder(DecoderBase):
    """Bytes of a text log → the same records as the binary decoder. Never raises on input."""

    def __init__(self, rate_hz: float = 100.0) -> None:
        self.period_ns = int(round(1e9 / rate_hz))
        self._buf = bytearray()
        self._discarding = False  # inside a line already rejected as too long
        self._index = 0
        self._enc = EncoderUnwrapper()
        self.lines = 0
        self.rejected_lines = 0
        self.imu_samples = 0
        self.encoder_samples = 0
        self.bytes_in = 0

    def scan(self, data: bytes) -> list[ImuRecord | EncoderRecord]:
        """As the binary decoder's ``scan``: here each line is decoded as it is read."""
        return self.feed(data)

    def feed(self, data: bytes) -> list[ImuRecord | EncoderRecord]:
        self.bytes_in += len(data)
        self._buf += data
        out: list[ImuRecord | EncoderRecord] = []
        while True:
            nl = self._buf.find(b"\n")
            if nl < 0:
                if len(self._buf) > MAX_LINE:
                    if not self._discarding:
                        self.rejected_lines += 1
                        self.lines += 1
                    self._discarding = True  # the rest of this line is no line of its own
                    self._buf.clear()
                break
            raw = bytes(self._buf[:nl])
            del self._buf[:nl + 1]
            if self._discarding:
                self._discarding = False
                continue
            self.lines += 1
            parsed = parse_line(raw) if len(raw) <= MAX_LINE else None
            if parsed is None:
                if raw.strip():
                    self.rejected_lines += 1
                continue
            seq = self._index
            self._index += 1
            t_ns = seq * self.period_ns
            reading = AdisReading(supply_v=None, gyr_rad_s=parsed.gyr_rad_s,
                                  acc_m_s2=parsed.acc_m_s2, mag_gauss=parsed.mag_gauss,
                                  temp_c=None, aux_adc_v=None, nd_mask=0xFFF, ea_mask=0)
            out.append(ImuRecord(seq, t_ns, reading))
            self.imu_samples += 1
            if parsed.enc_counts is not None:
                unwrapped = self._enc.update(parsed.enc_counts)
                out.append(EncoderRecord(seq, t_ns, tuple(int(c) & 0xFFFF
                                                          for c in parsed.enc_counts),
                                         tuple(int(x) for x in unwrapped)))
                self.encoder_samples += 1
        return out

    def flush(self) -> None:
        if self._buf.strip() and not self._discarding:
            self.rejected_lines += 1
        self._buf.clear()
        self._discarding = False

    reset_stream = flush

    def counters_dict(self) -> dict[str, int]:
        return {"bytes_in": self.bytes_in, "lines": self.lines,
                "rejected_lines": self.rejected_lines, "imu_samples": self.imu_samples,
                "encoder_samples": self.encoder_samples}
