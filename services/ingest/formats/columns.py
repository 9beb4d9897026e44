"""The CSV column map: which field of a text line holds what, and in which unit.

One definition for every reader of CSV lines — live (``triax ingest --format csv``) and
offline (``triax evaluate|import --format csv``, :mod:`triax.readers.csvfile`):

- ``--columns t_ms,ax,ay,az,gx,gy,gz,mx,my,mz``: one name per field, in order. Time: ``t_s``,
  ``t_ms``, ``t_us`` or ``t_ns``; ``gx gy gz`` the gyro, ``ax ay az`` the accelerometer,
  ``mx my mz`` the magnetometer, and (recordings only) ``qw qx qy qz`` a reference quaternion;
  ``_`` skips a field. A vector has all its names or none; gyro and accelerometer are needed.
- Or the names from a header line (:func:`columns_from_header`; other names are skipped).
- Units (:class:`Units`): gyro ``rad/s`` or ``deg/s``, accelerometer ``m/s2`` or ``g``,
  magnetometer ``uT``, ``gauss``, ``nT`` or ``raw`` (the filters use its direction only).
- ``t_ms`` / ``t_us`` are taken for the 32-bit ``millis()`` / ``micros()`` counters of a
  microcontroller: :class:`CounterUnwrap` undoes their wrap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from triax.conventions import GRAVITY_M_S2

#: Time column → nanoseconds per unit.
TIME_COLUMNS = {"t_s": 1e9, "t_ms": 1e6, "t_us": 1e3, "t_ns": 1.0}
#: Time columns that are 32-bit tick counters on the boards that print them.
COUNTER_COLUMNS = ("t_ms", "t_us")
VECTORS = {"gyr": ("gx", "gy", "gz"), "acc": ("ax", "ay", "az"), "mag": ("mx", "my", "mz")}
QUATERNION = ("qw", "qx", "qy", "qz")
SKIP = "_"

#: Unit → SI factor (rad/s, m/s²); magnetometer unit → gauss (the bus's ``mag_gauss``).
GYR_UNITS = {"rad/s": 1.0, "deg/s": math.pi / 180.0}
ACC_UNITS = {"m/s2": 1.0, "g": GRAVITY_M_S2}
MAG_UNITS = {"uT": 0.01, "gauss": 1.0, "nT": 1e-5, "raw": 1.0}
GAUSS_TO_UT = 100.0


class ColumnError(ValueError):
    """A column map or unit that cannot be used."""


@dataclass(frozen=True)
class Units:
    gyr: str = "rad/s"
    acc: str = "m/s2"
    mag: str = "uT"

    def __post_init__(self):
        for what, unit, table in (("gyro", self.gyr, GYR_UNITS), ("accelerometer", self.acc,
                                                                   ACC_UNITS),
                                  ("magnetometer", self.mag, MAG_UNITS)):
            if unit not in table:
                raise ColumnError(f"unknown {what} unit {unit!r}; known: {', '.join(table)}")

    @property
    def gyr_to_rad_s(self) -> float:
        return GYR_UNITS[self.gyr]

    @property
    def acc_to_m_s2(self) -> float:
        return ACC_UNITS[self.acc]

    @property
    def mag_to_gauss(self) -> float:
        return MAG_UNITS[self.mag]


@dataclass(frozen=True)
class ColumnMap:
    """One name per field (``_``: not read)."""

    names: tuple[str, ...]

    @property
    def width(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int | None:
        return self.names.index(name) if name in self.names else None

    @property
    def time(self) -> str | None:
        return next((n for n in self.names if n in TIME_COLUMNS), None)

    @property
    def has_mag(self) -> bool:
        return VECTORS["mag"][0] in self.names

    @property
    def has_quaternion(self) -> bool:
        return QUATERNION[0] in self.names

    def fields(self, names: tuple[str, ...]) -> list[int]:
        return [self.names.index(n) for n in names]

    def describe(self) -> str:
        return ",".join(self.names)

    def values(self, fields: list[str], optional: tuple[str, ...] = QUATERNION
               ) -> np.ndarray | None:
        """The numbers of one line split into fields (NaN for ``_`` and for an empty or
        ``nan`` field of an ``optional`` column), or None when the line does not fit: another
        number of fields, or a needed field that is not a finite number."""
        if len(fields) != len(self.names):
            return None
        out = np.full(len(fields), np.nan)
        for i, (name, text) in enumerate(zip(self.names, fields, strict=True)):
            if name == SKIP:
                continue
            text = text.strip()
            try:
                v = float(text)
            except ValueError:
                if name in optional and text.lower() in ("", "nan"):
                    continue
                return None
            if not math.isfinite(v):
                if name in optional:
                    continue
                return None
            out[i] = v
        return out


def _known(quaternion: bool) -> set[str]:
    names = set(TIME_COLUMNS) | {n for v in VECTORS.values() for n in v}
    return names | set(QUATERNION) if quaternion else names


def _check(names: tuple[str, ...], quaternion: bool) -> ColumnMap:
    used = [n for n in names if n != SKIP]
    dup = sorted({n for n in used if used.count(n) > 1})
    if dup:
        raise ColumnError(f"column {', '.join(dup)} given twice")
    if sum(n in TIME_COLUMNS for n in used) > 1:
        raise ColumnError(f"more than one time column ({', '.join(TIME_COLUMNS)})")
    groups = dict(VECTORS, **({"quaternion": QUATERNION} if quaternion else {}))
    for what, group in groups.items():
        have = [n for n in group if n in used]
        if have and len(have) != len(group):
            raise ColumnError(f"{what} needs all of {','.join(group)} (got {','.join(have)})")
    for need in ("gyr", "acc"):
        if VECTORS[need][0] not in used:
            raise ColumnError(f"no {need} columns ({','.join(VECTORS[need])})")
    return ColumnMap(tuple(names))


def parse_columns(spec: str, *, quaternion: bool = False) -> ColumnMap:
    """A map from ``--columns`` (comma-separated names; ``quaternion``: ``qw qx qy qz`` too)."""
    names = tuple(n.strip() for n in spec.split(","))
    known = _known(quaternion)
    unknown = [n for n in names if n != SKIP and n not in known]
    if unknown or not names:
        raise ColumnError(f"unknown column name {', '.join(map(repr, unknown)) or '(none)'}; "
                          f"known: {', '.join(sorted(known))} and {SKIP} (skip)")
    return _check(names, quaternion)


def columns_from_header(fields: list[str], *, quaternion: bool = False) -> ColumnMap | None:
    """A map from a header line's fields (case and spaces ignored, other names skipped), or
    None when it names no gyro or accelerometer."""
    known = _known(quaternion)
    names = tuple(n if n in known else SKIP for n in (f.strip().lower() for f in fields))
    try:
        return _check(names, quaternion)
    except ColumnError:
        return None


def split_fields(line: str, delimiter: str = ",") -> list[str]:
    """A line's fields; delimiter ``" "`` splits on any run of spaces or tabs."""
    line = line.strip()
    return line.split() if delimiter == " " else line.split(delimiter)


def is_header(fields: list[str]) -> bool:
    """True when no field is a number (a header or banner line)."""
    for f in fields:
        try:
            float(f)
            return False
        except ValueError:
            continue
    return True


class CounterUnwrap:
    """Undoes the wrap of a 32-bit tick counter (``millis()`` after 49.7 days, ``micros()``
    after 71.6 minutes): a step back of more than half the range is taken as one wrap."""

    RANGE = 1 << 32

    def __init__(self) -> None:
        self.prev: int | None = None
        self.offset = 0

    def __call__(self, ticks: int) -> int:
        if self.prev is not None and self.prev - ticks > self.RANGE // 2:
            self.offset += self.RANGE
        self.prev = ticks
        return ticks + self.offset

    def many(self, ticks: np.ndarray) -> np.ndarray:
        return np.array([self(int(t)) for t in ticks], dtype=np.int64)
