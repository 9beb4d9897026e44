"""``--format csv``: text lines as Arduino sketches print them, one sample per line.

``--columns t_ms,ax,ay,az,gx,gy,gz,mx,my,mz`` names each field: a time (``t_ms``, ``t_us``,
``t_s``), the accelerometer (``ax ay az``), the gyro (``gx gy gz``), the magnetometer (``mx my
mz``, optional), the temperature (``temp_c``, optional), ``_`` for a field to skip; a leading
``-`` negates a field (``-az``: a z-up sensor's axis turned into the z-down one of ours). Without
``--columns`` the names come from a header line (``ax,ay,az,…``, ``AccX``, ``gyro_x``, ``mag x``
…). Units: ``--gyr-unit``, ``--acc-unit``, ``--mag-unit``. The time column gives the device time
(a 32-bit ``millis()``/``micros()`` wrap removed, a board reset starting a new epoch); without
one the host's arrival time stands in. Banner, header and garbled lines are counted
(``bad_lines``) and skipped; a line without magnetometer columns gives a sample flagged
mag-missing (every variant runs 6D).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from triax.services.ingest.formats.base import LineDecoder, OnceLog, option_group, sensor_record
from triax.services.ingest.formats.clock import DeviceClock, HostClock
from triax.services.ingest.formats.columns import (  # noqa: F401 — this format's names too
    ACC_UNITS,
    DEFAULT_UNITS,
    DELIMITERS,
    GYR_UNITS,
    MAG_UNITS,
    OTHER_COLUMNS,
    TIME_COLUMNS,
    VECTOR_COLUMNS,
    acc_unit_hint,
    header_columns,
    parse_columns,
    read_vectors,
    scales,
    split_fields,
)
from triax.services.ingest.formats.columns import add_arguments as add_column_arguments

MAX_LINE = 512


@dataclass(frozen=True)
class CsvOptions:
    columns: tuple[str, ...] | None = None  #: None: from a header line
    delimiter: str = "auto"  #: a key of DELIMITERS
    gyr_unit: str = DEFAULT_UNITS["gyr_unit"]
    acc_unit: str = DEFAULT_UNITS["acc_unit"]
    mag_unit: str = DEFAULT_UNITS["mag_unit"]


class CsvDecoder(LineDecoder):
    """Bytes of CSV lines → IMU records. Never raises on input."""

    def __init__(self, opts: CsvOptions | None = None, host_clock: HostClock | None = None):
        super().__init__(MAX_LINE, headers=0, imu_samples=0)
        self.opts = opts = opts or CsvOptions()
        self.layout = parse_columns(opts.columns) if opts.columns else None
        self.from_header = opts.columns is None
        self.delimiter = DELIMITERS[opts.delimiter]
        self.scale = scales(opts.gyr_unit, opts.acc_unit, opts.mag_unit)
        self.host = host_clock or HostClock()
        self.clock: DeviceClock | None = None
        self._seq = 0
        self._acc_norms: list[float] = []
        self.once = OnceLog()

    def _bad(self, kind: str, text: str) -> None:
        self.c["bad_lines"] += 1
        self.once(f"csv-{kind}", f"csv: skipped a {text}")

    def _header(self, fields: list[str], line: str) -> bool:
        cols = header_columns(fields)
        if cols is None:
            return False
        self.c["headers"] += 1
        if not self.from_header:
            self._bad("header", f"header line (--columns given): {line[:80]!r}")
            return True
        self.c["bad_lines"] += 1  # not data either
        layout = parse_columns(cols)
        if layout != self.layout:
            self.layout, self.clock = layout, None
            self.once(f"csv-columns-{','.join(cols)}",
                      f"csv: columns from the header line: {','.join(cols)}", skipped=False)
        return True

    def _values(self, line: bytes):
        """One line → (vectors, raw time, temp), or None (counted) when it is no sample."""
        try:
            text = line.decode("ascii").strip()
        except UnicodeDecodeError:
            self._bad("garbled", f"line that is not ASCII text: {line[:80]!r}")
            return None
        if not text:
            return None
        self.c["lines"] += 1
        fields = split_fields(text, self.delimiter)
        if self._header(fields, text):
            return None
        lay = self.layout
        if lay is None:
            self._bad("nolayout", f"line before any header line (give --columns): {text[:80]!r}")
            return None
        if len(fields) != lay.n_fields:
            self._bad("fields", f"line of {len(fields)} fields, the columns have "
                      f"{lay.n_fields}: {text[:80]!r}")
            return None
        try:
            vec = read_vectors(lay, fields, self.scale)
            raw_t = float(fields[lay.time[0]]) if lay.time else None
            temp = float(fields[lay.temp]) if lay.temp is not None else None
        except (ValueError, OverflowError):
            self._bad("garbled", f"line that is not numbers where the columns need them: "
                      f"{text[:80]!r}")
            return None
        return vec, raw_t, temp

    def _device_time(self, raw_t: float) -> int | None:
        lay = self.layout
        if self.clock is None:
            ns, wrap = TIME_COLUMNS[lay.time[1]]
            self.clock = DeviceClock(ns, wrap)
        return self.clock(raw_t)

    def scan(self, data: bytes) -> list:
        """The samples in ``data`` (lines are decoded as they are read)."""
        out: list = []
        host_pending = []
        for line in self.lines.feed(data):
            got = self._values(line)
            if got is None:
                continue
            vec, raw_t, temp = got
            t = self._device_time(raw_t) if raw_t is not None else 0
            rec = None if t is None else sensor_record(
                self._seq, t, vec["g"], vec["a"], vec["m"] if self.layout.has_mag else None,
                temp)
            if rec is None:
                self._bad("values", f"sample out of bounds or not finite: {line[:80]!r}")
                continue
            self._seq += 1
            if raw_t is None:
                host_pending.append(len(out))
            out.append(rec)
        if host_pending:
            for i, t in zip(host_pending, self.host.times(len(host_pending)), strict=True):
                out[i] = replace(out[i], t_device_ns=t)
        self.c["imu_samples"] += len(out)
        self._check_units(out)
        return out

    def _check_units(self, recs) -> None:
        """Once, after 50 samples: an accelerometer whose norm says the other unit."""
        if len(self._acc_norms) >= 50:
            return
        self._acc_norms += [float(np.linalg.norm(r.reading.acc_m_s2)) for r in recs]
        if len(self._acc_norms) < 50:
            return
        hint = acc_unit_hint(float(np.median(self._acc_norms)), self.opts.acc_unit)
        if hint:
            self.once("csv-unit", f"csv: {hint}")

    def counters_dict(self) -> dict[str, int]:
        return {**super().counters_dict(),
                "clock_resets": self.clock.resets if self.clock else 0,
                "clock_wraps": self.clock.wraps if self.clock else 0}


BAD_INPUT = ("bad_lines",)


# ---- command line ---------------------------------------------------------------------------
def add_arguments(parser) -> list:
    g = option_group(parser, "--format csv", "text lines as Arduino sketches print them "
                                  "(docs/inputs.md)")
    return add_column_arguments(
        g, "the fields of a line, comma-separated: t_ms|t_us|t_s (device time; none: host "
        "time), ax,ay,az, gx,gy,gz, mx,my,mz (optional: without them every variant runs 6D), "
        "temp_c, _ (skip); -name negates (default: from a header line)")


def options(args) -> CsvOptions:
    cols = getattr(args, "columns", None)
    return CsvOptions(columns=tuple(c.strip() for c in cols.split(",")) if cols else None,
                      delimiter=args.delimiter, gyr_unit=args.gyr_unit,
                      acc_unit=args.acc_unit, mag_unit=args.mag_unit)


def check(args) -> str | None:
    cols = getattr(args, "columns", None)
    if cols:
        try:
            parse_columns(cols)
        except ValueError as exc:
            return f"--columns: {exc}"
    return None


def decoder(cfg) -> CsvDecoder:
    return CsvDecoder(cfg.format_options)
