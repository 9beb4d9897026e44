"""The CSV column map, one definition for every reader of CSV lines: live (``triax ingest
--format csv``) and offline (``triax evaluate|import --format csv``, :mod:`triax.readers.
csvfile`).

``--columns t_ms,ax,ay,az,gx,gy,gz,mx,my,mz`` names each field: a time (``t_ms``, ``t_us``,
``t_s``; offline also ``t_ns``), the accelerometer (``ax ay az``), the gyro (``gx gy gz``), the
magnetometer (``mx my mz``, optional: without it every filter runs 6D), the temperature
(``temp_c``), ``_`` to skip a field; a leading ``-`` negates a field (``-az``: a z-up sensor's
axis turned into the z-down one of ours). Recordings may also name a reference quaternion,
``qw qx qy qz`` (:func:`parse_columns` with ``quaternion=True``). Without ``--columns`` the names
come from a header line (:func:`header_columns`: ``ax,ay,az,…``, ``AccX``, ``gyro_x``, ``mag x``
…). Units: :data:`GYR_UNITS`, :data:`ACC_UNITS`, :data:`MAG_UNITS` (to rad/s, m/s², gauss).
A ``t_ms``/``t_us`` column is an integer ``millis()``/``micros()`` that wraps at 2³²
(:data:`TIME_COLUMNS`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from triax.conventions import GRAVITY_M_S2

GYR_UNITS = {"deg/s": np.pi / 180.0, "rad/s": 1.0}
ACC_UNITS = {"g": GRAVITY_M_S2, "m/s2": 1.0}
MAG_UNITS = {"uT": 0.01, "gauss": 1.0, "nT": 1e-5, "raw": 1.0}  #: → gauss
#: The defaults of both readers (what sketches print).
DEFAULT_UNITS = {"gyr_unit": "deg/s", "acc_unit": "g", "mag_unit": "uT"}
#: time column → (ns per tick, counter range: an integer millis()/micros() wraps at 2³²)
TIME_COLUMNS = {"t_ms": (1e6, 1 << 32), "t_us": (1e3, 1 << 32), "t_s": (1e9, None)}
#: offline only: a recording's nanosecond stamps (EuRoC-style)
RECORDING_TIME_COLUMNS = {**TIME_COLUMNS, "t_ns": (1.0, None)}
VECTOR_COLUMNS = {f"{v}{a}": (v, i) for v in "agm" for i, a in enumerate("xyz")}
QUATERNION_COLUMNS = ("qw", "qx", "qy", "qz")
OTHER_COLUMNS = ("temp_c", "_")
DELIMITERS = {"comma": ",", "semicolon": ";", "tab": "\t", "space": None, "auto": "auto"}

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
_QUATERNION_ALIASES = {
    **{n: "t_ns" for n in ("tns", "ns", "timens", "timestampns")},
    **{f"{p}{a}": f"q{a}" for p in ("q", "quat", "quaternion", "orientation") for a in "wxyz"},
}
_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


@dataclass(frozen=True)
class _Layout:
    """Columns resolved: per field index, what it is."""

    n_fields: int
    vectors: tuple[tuple[int, str, int, float], ...]  # (field, vector a/g/m, axis, sign)
    time: tuple[int, str] | None  # (field, t_ms|t_us|t_s|t_ns)
    temp: int | None
    has_mag: bool
    quat: tuple[int, int, int, int] | None = None  # fields of qw, qx, qy, qz (recordings)


def parse_columns(text: str | tuple[str, ...] | list[str], *, quaternion: bool = False
                  ) -> _Layout:
    """``t_ms,ax,…`` → the layout; ValueError naming what is wrong. ``quaternion``: a
    recording's names too (``qw qx qy qz``, ``t_ns``)."""
    names = [c.strip() for c in text.split(",")] if isinstance(text, str) else list(text)
    times = RECORDING_TIME_COLUMNS if quaternion else TIME_COLUMNS
    vectors, time, temp, seen, quat = [], None, None, set(), {}
    for i, name in enumerate(names):
        sign, base = (-1.0, name[1:]) if name.startswith("-") else (1.0, name)
        if base in VECTOR_COLUMNS:
            if base in seen:
                raise ValueError(f"column {base} named twice")
            seen.add(base)
            vectors.append((i, *VECTOR_COLUMNS[base], sign))
        elif base in times and sign > 0:
            if time is not None:
                raise ValueError("more than one time column")
            time = (i, base)
        elif base == "temp_c" and sign > 0:
            temp = i
        elif quaternion and base in QUATERNION_COLUMNS and sign > 0:
            if base in quat:
                raise ValueError(f"column {base} named twice")
            quat[base] = i
        elif base != "_":
            raise ValueError(f"unknown column {name!r} (use {', '.join(times)}, ax ay az, gx gy "
                             "gz, mx my mz, temp_c, " + ("qw qx qy qz, " if quaternion else "")
                             + "_ to skip; -name negates)")
    need = {f"{v}{a}" for v in "ag" for a in "xyz"}
    if not need <= seen:
        raise ValueError(f"columns lack {', '.join(sorted(need - seen))}")
    mags = {f"m{a}" for a in "xyz"} & seen
    if mags and len(mags) != 3:
        raise ValueError("give all three magnetometer columns or none")
    if quat and len(quat) != 4:
        raise ValueError("give all four quaternion columns (qw,qx,qy,qz) or none")
    return _Layout(len(names), tuple(vectors), time, temp, bool(mags),
                   tuple(quat[n] for n in QUATERNION_COLUMNS) if quat else None)


def header_columns(fields: list[str], *, quaternion: bool = False) -> list[str] | None:
    """A header line's fields → column names (unknown ones ``_``), or None when it is no
    header (a field is a number, or the gyro and accelerometer are not all named)."""
    if any(_NUMBER.match(f.strip()) for f in fields):
        return None
    aliases = {**_ALIASES, **_QUATERNION_ALIASES} if quaternion else _ALIASES
    cols = []
    for f in fields:
        name = aliases.get(re.sub(r"[^a-z0-9]", "", f.lower()), "_")
        cols.append("_" if name in cols else name)
    try:
        parse_columns(cols, quaternion=quaternion)
    except ValueError:
        return None
    return cols


def read_vectors(lay: _Layout, fields: list[str], scale: dict[str, float]
                 ) -> dict[str, list[float]]:
    """A line's accelerometer, gyro and magnetometer (``a``, ``g``, ``m``; zeros where the
    layout has none) in rad/s, m/s², gauss, signs applied; ValueError (or OverflowError) when
    a field is no number."""
    vec = {v: [0.0, 0.0, 0.0] for v in "agm"}
    for i, v, axis, sign in lay.vectors:
        vec[v][axis] = sign * float(fields[i]) * scale[v]
    return vec


def split_fields(line: str, delimiter: str | None, *, drop_trailing: bool = True) -> list[str]:
    """A line's fields; ``delimiter`` a value of :data:`DELIMITERS` (``"auto"``: a comma,
    semicolon or tab if the line has one, else spaces; None: spaces). A trailing delimiter
    (``print(x); print(",")``) adds no field — unless ``drop_trailing`` is false (a recording
    whose last cells may be empty)."""
    d = delimiter
    if d == "auto":
        d = next((c for c in ",;\t" if c in line), None)
    fields = [f.strip() for f in line.split(d)]
    if drop_trailing and len(fields) > 1 and fields[-1] == "":
        fields.pop()
    return fields


def scales(gyr_unit: str, acc_unit: str, mag_unit: str) -> dict[str, float]:
    """Per vector (``g``, ``a``, ``m``): the factor to rad/s, m/s², gauss; ValueError for an
    unknown unit."""
    try:
        return {"g": GYR_UNITS[gyr_unit], "a": ACC_UNITS[acc_unit], "m": MAG_UNITS[mag_unit]}
    except KeyError as exc:
        raise ValueError(f"unknown unit {exc.args[0]!r}; gyro {', '.join(GYR_UNITS)}, "
                         f"accelerometer {', '.join(ACC_UNITS)}, magnetometer "
                         f"{', '.join(MAG_UNITS)}") from None


def add_arguments(group, columns_help: str, prefix: str = "") -> list:
    """The column map's options (``--columns``, ``--delimiter``, the units) in ``group``, with
    both readers' defaults; ``prefix`` starts each help text (``"csv: "`` among other
    formats' options). Returns the actions."""
    u = DEFAULT_UNITS
    return [
        group.add_argument("--columns", metavar="NAMES", help=prefix + columns_help),
        group.add_argument("--delimiter", choices=sorted(DELIMITERS), default="auto",
                           help=f"{prefix}field separator (default auto: a comma, semicolon or "
                           "tab if the line has one, else spaces)"),
        group.add_argument("--gyr-unit", choices=sorted(GYR_UNITS), default=u["gyr_unit"],
                           help=f"{prefix}gyro unit (default {u['gyr_unit']})"),
        group.add_argument("--acc-unit", choices=sorted(ACC_UNITS), default=u["acc_unit"],
                           help=f"{prefix}accelerometer unit (default {u['acc_unit']}; "
                           "specific force: +1 g up at rest)"),
        group.add_argument("--mag-unit", choices=sorted(MAG_UNITS), default=u["mag_unit"],
                           help=f"{prefix}magnetometer unit (default {u['mag_unit']}; raw: "
                           "counts, only the direction matters to the filters)"),
    ]


def acc_unit_hint(median_norm_m_s2: float, acc_unit: str) -> str | None:
    """What an accelerometer's median norm (in m/s², as read with ``acc_unit``) says of the
    unit: a question naming the other unit when it reads ~9.8 g or ~0.1 g, else None."""
    g = median_norm_m_s2 / GRAVITY_M_S2
    if acc_unit == "g" and 7 < g < 12:
        return f"the accelerometer reads {g:.1f} g at the median: is it m/s²? (--acc-unit m/s2)"
    if acc_unit == "m/s2" and 0.07 < g < 0.13:
        return (f"the accelerometer reads {median_norm_m_s2:.2f} m/s² at the median: is it g? "
                "(--acc-unit g)")
    return None
