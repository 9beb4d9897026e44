"""CSV files: the live CSV format's column map (:mod:`triax.services.ingest.formats.columns`)
plus reference quaternion columns ``qw,qx,qy,qz``.

- ``--columns`` names each field; without it a header line before the first sample gives the
  names (the live format's aliases too: ``AccX``, ``gyro_x`` …). Lines before it (a banner) and
  lines that do not fit the map (another number of fields, a needed field that is not a number)
  are counted and skipped; blank and ``#`` lines are ignored.
- Units: ``--gyr-unit``, ``--acc-unit``, ``--mag-unit`` (defaults deg/s, g, µT, as the live
  format's). Time: ``t_s``, ``t_ms``, ``t_us`` or ``t_ns``, read by the live format's device
  clock (32-bit counters unwrapped, a board reset a new epoch); without one, ``--csv-rate``.
- Reference: the rows whose four quaternion cells are numbers (empty or ``nan`` cells: no
  reference at that row), body (the IMU's axes) → ``--reference-earth`` (NED by default, ENU).
  Paired with the IMU samples by time like every reference (:mod:`triax.pairing`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from triax.conventions import ned_to_enu
from triax.datasets import DatasetError, Trial

from .streams import build_trial

GAUSS_TO_UT = 100.0  # a trial's magnetometer is in µT (BROAD's unit)


def trial_name(path: Path) -> str:
    return path.stem


def find(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() == ".csv")
    if not files:
        raise DatasetError(f"{path}: no .csv files")
    return files


def _row(lay, fields: list[str], scale: dict[str, float]) -> list[float] | None:
    """One line → [t, gyro ×3, acc ×3, mag ×3, quaternion ×4] (NaN: no time, magnetometer or
    reference), or None when it does not fit the layout."""
    if len(fields) == lay.n_fields + 1 and fields[-1] == "":
        fields = fields[:-1]  # a trailing delimiter
    if len(fields) != lay.n_fields:
        return None
    from triax.services.ingest.formats.columns import read_vectors

    try:
        vec = read_vectors(lay, fields, scale)
        t = float(fields[lay.time[0]]) if lay.time else math.nan
    except (ValueError, OverflowError):
        return None
    q = [math.nan] * 4
    if lay.quat is not None:
        cells = [fields[i].strip() for i in lay.quat]
        if not all(c.lower() in ("", "nan") for c in cells):  # blank: no reference here
            try:
                q = [float(c) for c in cells]
            except ValueError:
                return None
    mag = vec["m"] if lay.has_mag else [math.nan] * 3
    return [t, *vec["g"], *vec["a"], *mag, *q]


def read_rows(path: Path, options, notes: list[str]):
    """The layout and the rows (:func:`_row`) of every line that fits it; a banner before the
    header and lines that do not fit are counted in ``notes``."""
    from triax.services.ingest.formats.columns import (
        DELIMITERS,
        header_columns,
        parse_columns,
        scales,
        split_fields,
    )

    try:
        lay = parse_columns(options.columns, quaternion=True) if options.columns else None
        scale = scales(options.gyr_unit, options.acc_unit, options.mag_unit)
        delimiter = DELIMITERS[options.delimiter]
    except ValueError as exc:
        raise DatasetError(f"--columns: {exc}" if "column" in str(exc) else str(exc)) from None
    except KeyError:
        raise DatasetError(f"unknown --delimiter {options.delimiter!r}; known: "
                           f"{', '.join(DELIMITERS)}") from None
    rows, bad, first_bad, header = [], 0, None, None
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            fields = split_fields(line.strip(), delimiter, drop_trailing=False)
            if header is None and not rows:
                cols = header_columns(fields, quaternion=True)
                if cols is not None:  # the header (--columns, when given, wins)
                    header = cols
                    lay = lay or parse_columns(cols, quaternion=True)
                    continue
            row = _row(lay, fields, scale) if lay is not None else None
            if row is None:
                bad += 1
                first_bad = first_bad or lineno
                continue
            rows.append(row)
    if lay is None:
        raise DatasetError(f"{path}: no --columns and no header line naming the gyro and "
                           "accelerometer (e.g. gx,gy,gz,ax,ay,az)")
    if bad:
        notes.append(f"{path.name}: {bad} lines that do not fit the columns skipped (banner, "
                     f"garbled, another number of fields), the first: line {first_bad}")
    if header is not None and options.columns:
        notes.append(f"{path.name}: its header line skipped (--columns given)")
    return lay, np.array(rows, dtype=float).reshape(-1, 14)


def _times_ns(lay, t: np.ndarray, options, path: Path, notes: list[str]
              ) -> tuple[np.ndarray, np.ndarray]:
    """Each row's time (ns) and which rows have one: the time column through the live
    format's device clock (:class:`~triax.services.ingest.formats.clock.DeviceClock`: a
    32-bit ``millis()``/``micros()`` wrap removed, a board reset a new epoch that continues
    after the last time; a negative or absurd time is no time), else ``--csv-rate``."""
    from triax.services.ingest.formats.clock import DeviceClock
    from triax.services.ingest.formats.columns import RECORDING_TIME_COLUMNS

    if lay.time is None:
        if not options.rate_hz or options.rate_hz <= 0:
            raise DatasetError(f"{path}: no time column (t_s, t_ms, t_us, t_ns): give "
                               "--csv-rate HZ")
        n = t.shape[0]
        return np.rint(np.arange(n) * (1e9 / options.rate_hz)).astype(np.int64), \
            np.ones(n, dtype=bool)
    clock = DeviceClock(*RECORDING_TIME_COLUMNS[lay.time[1]])
    times = [clock(float(x)) for x in t]
    keep = np.array([x is not None for x in times], dtype=bool)
    t_ns = np.array([x if x is not None else -1 for x in times], dtype=np.int64)
    if clock.wraps:
        notes.append(f"{path.name}: the {lay.time[1]} counter wrapped {clock.wraps} times "
                     "(32 bits): undone")
    if clock.resets:
        notes.append(f"{path.name}: the time went back {clock.resets} times (a board reset): "
                     "each a new epoch continuing one sample period after the last time")
    if not keep.all():
        notes.append(f"{path.name}: {int((~keep).sum())} lines with a negative or absurd time "
                     "skipped")
    return t_ns, keep


def load(path: Path, options) -> Trial:
    from triax.services.ingest.formats.columns import acc_unit_hint

    if not path.is_file():
        raise DatasetError(f"{path}: not a file")
    notes: list[str] = []
    lay, data = read_rows(path, options, notes)
    if data.shape[0] < 2:
        raise DatasetError(f"{path}: fewer than two lines fit the columns")
    t_ns, keep = _times_ns(lay, data[:, 0], options, path, notes)
    t_ns, data = t_ns[keep], data[keep]
    gyr, acc = data[:, 1:4], data[:, 4:7]
    mag = data[:, 7:10] * GAUSS_TO_UT if lay.has_mag else None
    if mag is None:
        notes.append("no magnetometer columns (mx,my,mz): every filter runs 6D")
    hint = acc_unit_hint(float(np.median(np.linalg.norm(acc, axis=1))), options.acc_unit)
    if hint:
        notes.append(hint)
    t_ref = q_ref = None
    if lay.quat is not None:
        has = np.isfinite(data[:, 10:14]).all(axis=1)
        t_ref, q = t_ns[has], data[has, 10:14]
        q_ref = q if options.reference_earth == "ENU" else ned_to_enu(q)
    else:
        notes.append("no reference columns (qw,qx,qy,qz)")
    return build_trial(path.stem, t_imu_ns=t_ns, gyr=gyr, acc=acc, mag=mag, t_ref_ns=t_ref,
                       q_ref_enu=q_ref, tolerance_s=options.reference_tolerance_s,
                       source=str(path), notes=notes)
