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

import re
from dataclasses import dataclass

import numpy as np
from triax.services.ingest.formats.base import LineDecoder, OnceLog, option_group, sensor_record
from triax.services.ingest.formats.clock import DeviceClock, HostClock

from triax.conventions import GRAVITY_M_S2

GYR_UNITS = {"deg/s": np.pi / 180.0, "rad/s": 1.0}
ACC_UNITS = {"g": GRAVITY_M_S2, "m/s2": 1.0}
MAG_UNITS = {"uT": 0.01, "gauss": 1.0, "nT": 1e-5, "raw": 1.0}
#: time column → (ns per tick, counter range: an integer millis()/micros() wraps at 2³²)
TIME_COLUMNS = {"t_ms": (1e6, 1 << 32), "t_us": (1e3, 1 << 32), "t_s": (1e9, None)}
VECTOR_COLUMNS = {f"{v}{a}": (v, i) for v in "agm" for i, a in enumerate("xyz")}
OTHER_COLUMNS = ("temp_c", "_")
DELIMITERS = {"comma": ",", "semicolon": ";", "tab": "\t", "space": None, "auto": "auto"}
MAX_LINE = 512

#: header names (lower case, letters and digits only) → column
_ALIASES = {
    **{f"{p}{a}": f"a{a}" for p in ("a", "acc", "accel", "acceleration", "accelerometer")
       for a in "xyz"},
    **{f"{a}{p}": f"a{a}" for p in ("acc", "accel") for a in "xyz"},
    **{f"{p}{a}": f"g{a}" for p in ("g", "gyr", "gyro", "gyroscope", "rot", "rotation", "w")
       for a in "xyz"},
    **{f"{a}{p}": f"g{a}" for p in ("gyr", "gyro") for a in "xyz"},
    **{f"{p}{a}": f"m{a}" for p in ("m", "mag", "magn", "magnetic", "magnetometer", "compass")
       for a in "xyz"},
    **{f"{a}{p}": f"m{a}" for p in ("mag", "magn") for a in "xyz"},
    **{n: "t_ms" for n in ("tms", "ms", "millis", "timems", "timestampms")},
    **{n: "t_us" for n in ("tus", "us", "micros", "timeus", "timestampus")},
    **{n: "t_s" for n in ("ts", "times", "seconds", "timestamps")},
    **{n: "temp_c" for n in ("temp", "tempc", "temperature", "temperaturec")},
}
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


@dataclass(frozen=True)
class CsvOptions:
    columns: tuple[str, ...] | None = None  #: None: from a header line
    delimiter: str = "auto"  #: a key of DELIMITERS
    gyr_unit: str = "deg/s"
    acc_unit: str = "g"
    mag_unit: str = "uT"


@dataclass(frozen=True)
class _Layout:
    """Columns resolved: per field index, what it is."""

    n_fields: int
    vectors: tuple[tuple[int, str, int, float], ...]  # (field, vector a/g/m, axis, sign)
    time: tuple[int, str] | None  # (field, t_ms|t_us|t_s)
    temp: int | None
    has_mag: bool


def parse_columns(text: str | tuple[str, ...] | list[str]) -> _Layout:
    """``t_ms,ax,…`` → the layout; ValueError naming what is wrong."""
    names = [c.strip() for c in text.split(",")] if isinstance(text, str) else list(text)
    vectors, time, temp, seen = [], None, None, set()
    for i, name in enumerate(names):
        sign, base = (-1.0, name[1:]) if name.startswith("-") else (1.0, name)
        if base in VECTOR_COLUMNS:
            if base in seen:
                raise ValueError(f"column {base} named twice")
            seen.add(base)
            vectors.append((i, *VECTOR_COLUMNS[base], sign))
        elif base in TIME_COLUMNS and sign > 0:
            if time is not None:
                raise ValueError("more than one time column")
            time = (i, base)
        elif base == "temp_c" and sign > 0:
            temp = i
        elif base != "_":
            raise ValueError(f"unknown column {name!r} (use t_ms, t_us, t_s, ax ay az, gx gy "
                             "gz, mx my mz, temp_c, _ to skip; -name negates)")
    need = {f"{v}{a}" for v in "ag" for a in "xyz"}
    if not need <= seen:
        raise ValueError(f"columns lack {', '.join(sorted(need - seen))}")
    mags = {f"m{a}" for a in "xyz"} & seen
    if mags and len(mags) != 3:
        raise ValueError("give all three magnetometer columns or none")
    return _Layout(len(names), tuple(vectors), time, temp, bool(mags))


def header_columns(fields: list[str]) -> list[str] | None:
    """A header line's fields → column names (unknown ones ``_``), or None when it is no
    header (a field is a number, or the gyro and accelerometer are not all named)."""
    if any(_NUMBER.match(f.strip()) for f in fields):
        return None
    cols = []
    for f in fields:
        name = _ALIASES.get(re.sub(r"[^a-z0-9]", "", f.lower()), "_")
        cols.append("_" if name in cols else name)
    try:
        parse_columns(cols)
    except ValueError:
        return None
    return cols


class CsvDecoder(LineDecoder):
    """Bytes of CSV lines → IMU records. Never raises on input."""

    def __init__(self, opts: CsvOptions | None = None, host_clock: HostClock | None = None):
        super().__init__(MAX_LINE, headers=0, imu_samples=0)
        self.opts = opts = opts or CsvOptions()
        self.layout = parse_columns(opts.columns) if opts.columns else None
        self.from_header = opts.columns is None
        self.delimiter = DELIMITERS[opts.delimiter]
        self.scale = {"g": GYR_UNITS[opts.gyr_unit], "a": ACC_UNITS[opts.acc_unit],
                      "m": MAG_UNITS[opts.mag_unit]}
        self.host = host_clock or HostClock()
        self.clock: DeviceClock | None = None
        self._seq = 0
        self._acc_norms: list[float] = []
        self.once = OnceLog()

    def _split(self, line: str) -> list[str]:
        d = self.delimiter
        if d == "auto":
            d = next((c for c in ",;\t" if c in line), None)
        fields = [f.strip() for f in line.split(d)]
        if len(fields) > 1 and fields[-1] == "":  # a trailing delimiter: print(x); print(",")
            fields.pop()
        return fields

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
        fields = self._split(text)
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
            vec = {v: [0.0, 0.0, 0.0] for v in "agm"}
            for i, v, axis, sign in lay.vectors:
                vec[v][axis] = sign * float(fields[i]) * self.scale[v]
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
                out[i] = _with_time(out[i], t)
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
        g = float(np.median(self._acc_norms)) / GRAVITY_M_S2
        if self.opts.acc_unit == "g" and 7 < g < 12:
            self.once("csv-unit", f"csv: the accelerometer reads {g:.1f} g at the median: is it "
                      "m/s²? (--acc-unit m/s2)")
        elif self.opts.acc_unit == "m/s2" and 0.07 < g < 0.13:
            self.once("csv-unit", f"csv: the accelerometer reads {g * GRAVITY_M_S2:.2f} m/s² at "
                      "the median: is it g? (--acc-unit g)")

    def counters_dict(self) -> dict[str, int]:
        return {**super().counters_dict(),
                "clock_resets": self.clock.resets if self.clock else 0,
                "clock_wraps": self.clock.wraps if self.clock else 0}


def _with_time(rec, t_ns: int):
    from dataclasses import replace

    return replace(rec, t_device_ns=t_ns)


BAD_INPUT = ("bad_lines",)


# ---- command line ---------------------------------------------------------------------------
def add_arguments(parser) -> list:
    g = option_group(parser, "--format csv", "text lines as Arduino sketches print them "
                                  "(docs/inputs.md)")
    return [
        g.add_argument("--columns", metavar="NAMES",
                       help="the fields of a line, comma-separated: t_ms|t_us|t_s (device "
                       "time; none: host time), ax,ay,az, gx,gy,gz, mx,my,mz (optional: "
                       "without them every variant runs 6D), temp_c, _ (skip); -name negates "
                       "(default: from a header line)"),
        g.add_argument("--delimiter", choices=sorted(DELIMITERS), default="auto",
                       help="field separator (default auto: a comma, semicolon or tab if the "
                       "line has one, else spaces)"),
        g.add_argument("--gyr-unit", choices=sorted(GYR_UNITS), default="deg/s",
                       help="gyro unit (default deg/s)"),
        g.add_argument("--acc-unit", choices=sorted(ACC_UNITS), default="g",
                       help="accelerometer unit (default g; specific force: +1 g up at rest)"),
        g.add_argument("--mag-unit", choices=sorted(MAG_UNITS), default="uT",
                       help="magnetometer unit (default uT; raw: counts, only the direction "
                       "matters to the filters)"),
    ]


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
