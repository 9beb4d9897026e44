"""CSV files: the live CSV format's column map (:mod:`triax.services.ingest.formats.columns`)
plus reference quaternion columns ``qw,qx,qy,qz``.

- ``--columns`` names each field; without it the first line that is not a number line is
  taken as the header (the same names; others are skipped). Lines before it (a banner) and
  lines that do not fit the map (another number of fields, a needed field that is not a number)
  are counted and skipped; blank and ``#`` lines are ignored.
- Units: ``--gyr-unit``, ``--acc-unit``, ``--mag-unit`` (to rad/s, m/s², µT). Time: ``t_s``,
  ``t_ms``, ``t_us`` (32-bit counters unwrapped) or ``t_ns``; without one, ``--csv-rate``.
- Reference: the rows whose four quaternion cells are numbers (empty or ``nan`` cells: no
  reference at that row), body (the IMU's axes) → ``--reference-earth`` (NED by default, ENU).
  Paired with the IMU samples by time like every reference (:mod:`triax.pairing`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from triax.conventions import ned_to_enu
from triax.datasets import DatasetError, Trial

from .streams import build_trial


def trial_name(path: Path) -> str:
    return path.stem


def find(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() == ".csv")
    if not files:
        raise DatasetError(f"{path}: no .csv files")
    return files


def _units(options):
    from triax.services.ingest.formats.columns import ColumnError, Units

    try:
        return Units(options.gyr_unit, options.acc_unit, options.mag_unit)
    except ColumnError as exc:
        raise DatasetError(str(exc)) from None


def read_rows(path: Path, options, notes: list[str]):
    """The column map and the numbers of every line that fits it (rows × fields)."""
    from triax.services.ingest.formats.columns import (
        ColumnError,
        columns_from_header,
        is_header,
        parse_columns,
        split_fields,
    )

    try:
        cmap = parse_columns(options.columns, quaternion=True) if options.columns else None
    except ColumnError as exc:
        raise DatasetError(f"--columns: {exc}") from None
    rows, bad, first_bad, header_at = [], 0, None, None
    with open(path, encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            fields = split_fields(line, options.delimiter)
            if header_at is None and not rows and is_header(fields):
                found = columns_from_header(fields, quaternion=True)
                if found is not None:  # the header (--columns, when given, wins)
                    cmap, header_at = cmap or found, lineno
                    continue
            values = cmap.values(fields) if cmap is not None else None
            if values is None:
                bad += 1
                first_bad = first_bad or lineno
                continue
            rows.append(values)
    if cmap is None:
        raise DatasetError(f"{path}: no --columns and no header line naming gx,gy,gz and "
                           "ax,ay,az")
    if bad:
        notes.append(f"{path.name}: {bad} lines that do not fit the columns "
                     f"({cmap.describe()}) skipped, the first: line {first_bad}")
    return cmap, np.array(rows, dtype=float).reshape(-1, cmap.width)


def _times_ns(cmap, data: np.ndarray, options, path: Path) -> np.ndarray:
    from triax.services.ingest.formats.columns import COUNTER_COLUMNS, TIME_COLUMNS, CounterUnwrap

    name = cmap.time
    if name is None:
        if not options.rate_hz or options.rate_hz <= 0:
            raise DatasetError(f"{path}: no time column (t_s, t_ms, t_us, t_ns): give "
                               "--csv-rate HZ")
        return np.rint(np.arange(data.shape[0]) * (1e9 / options.rate_hz)).astype(np.int64)
    t = data[:, cmap.index(name)]
    if name in COUNTER_COLUMNS and np.all((t >= 0) & (t < 2.0**32) & (t == np.rint(t))):
        t = CounterUnwrap().many(t).astype(float)
    return np.rint(t * TIME_COLUMNS[name]).astype(np.int64)


def load(path: Path, options) -> Trial:
    from triax.services.ingest.formats.columns import GAUSS_TO_UT, QUATERNION, VECTORS

    if not path.is_file():
        raise DatasetError(f"{path}: not a file")
    units = _units(options)
    notes: list[str] = []
    cmap, data = read_rows(path, options, notes)
    if data.shape[0] < 2:
        raise DatasetError(f"{path}: fewer than two lines fit the columns ({cmap.describe()})")
    t_ns = _times_ns(cmap, data, options, path)
    gyr = data[:, cmap.fields(VECTORS["gyr"])] * units.gyr_to_rad_s
    acc = data[:, cmap.fields(VECTORS["acc"])] * units.acc_to_m_s2
    mag = None
    if cmap.has_mag:
        mag = data[:, cmap.fields(VECTORS["mag"])] * (units.mag_to_gauss * GAUSS_TO_UT)
    else:
        notes.append("no magnetometer columns (mx,my,mz): every filter runs 6D")
    g = float(np.median(np.linalg.norm(acc, axis=1)))
    if units.acc == "m/s2" and 0.5 < g < 2.0:
        notes.append(f"the accelerometer's median magnitude is {g:.2f} m/s²: in g? "
                     "(--acc-unit g)")
    t_ref = q_ref = None
    if cmap.has_quaternion:
        q = data[:, cmap.fields(QUATERNION)]
        has = np.isfinite(q).all(axis=1)
        t_ref = t_ns[has]
        q_ref = q[has] if options.reference_earth == "ENU" else ned_to_enu(q[has])
    else:
        notes.append("no reference columns (qw,qx,qy,qz)")
    return build_trial(path.stem, t_imu_ns=t_ns, gyr=gyr, acc=acc, mag=mag, t_ref_ns=t_ref,
                       q_ref_enu=q_ref, tolerance_s=options.reference_tolerance_s,
                       source=str(path), notes=notes)
