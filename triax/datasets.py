"""Recorded trials with ground truth: BROAD (``.hdf5`` / ``.mat``) and RepoIMU (``.csv``).

A :class:`Trial` holds the raw IMU arrays (SI units) and the reference as body→**ENU**
quaternions (``quat_ref_enu``; for RepoIMU the reference frame is unknown and only meaningful
after alignment, see :mod:`.align`). Every source of trials gives this one structure — these
loaders, the recording readers of :mod:`triax.readers` (ROS 2 bags, EuRoC folders, CSV files)
— so ``triax evaluate``, ``triax tune`` and ``triax import`` treat them all alike.
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from triax.pairing import Pairing

BROAD_SUFFIXES = (".hdf5", ".h5", ".mat")
_BROAD_ARRAYS = ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement")
REPOIMU_RATE_HZ = 100.0
#: Where tests and examples look for BROAD when ``TRIAX_BROAD_DIR`` is not set.
DEFAULT_BROAD_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "broad"


class DatasetError(ValueError):
    """A data file or directory that cannot be read as the expected format."""


@dataclass
class Trial:
    """One recording, per IMU sample (N samples).

    The reference is already at the IMU samples (a recording whose reference has its own times
    is paired by :func:`triax.pairing.pair_reference` when it is read, and says how in
    ``pairing``); ``movement`` marks the samples that are scored.
    """

    name: str
    rate_hz: float
    gyr: np.ndarray  #: (N, 3) rad/s
    acc: np.ndarray  #: (N, 3) m/s²
    mag: np.ndarray | None  #: (N, 3) any unit (direction only), or None
    quat_ref_enu: np.ndarray  #: (N, 4) reference, scalar-first, body→ENU (NaN where missing)
    movement: np.ndarray  #: (N,) bool: samples that are scored
    groups: list[str] = field(default_factory=lambda: ["all_trials"])
    source: str = ""
    timestamps_s: np.ndarray | None = None
    reference_frame_known: bool = True  #: False: the reference needs alignment to be scored
    t0_ns: int = 0  #: stamp of the first sample, ns (its source's clock); timestamps_s from it
    pairing: Pairing | None = None  #: how a reference with its own times was paired
    notes: list[str] = field(default_factory=list)  #: what reading it did, for the user
    #: the motion family: trials of one family are held out together by leave-one-family-out
    #: cross-validation (``triax tune --folds family``); "" = the trial's own groups (see
    #: :func:`family_of`)
    family: str = ""

    def __len__(self) -> int:
        return self.gyr.shape[0]


#: Groups that say nothing about a trial's family (every trial, or half of them, has them).
_NOT_FAMILY = ("all_trials", "undisturbed", "disturbed")


def family_of(trial: Trial) -> str:
    """The trial's motion family: ``trial.family`` when set, else its groups but the broad
    ones, joined by ``+`` — BROAD's ``rotation+slow+no_breaks``, ``tapping``,
    ``stationary_magnet``; a trial with no other group is a family of its own (its name)."""
    if trial.family:
        return trial.family
    rest = [g for g in trial.groups if g not in _NOT_FAMILY]
    return "+".join(rest) if rest else trial.name


def broad_dir_from_env() -> Path:
    """``$TRIAX_BROAD_DIR`` or the default ``<repo>/../shared/data/broad``."""
    return Path(os.environ.get("TRIAX_BROAD_DIR") or DEFAULT_BROAD_DIR)


def _check_file(path: Path, suffixes: tuple[str, ...], what: str) -> Path:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {path}")
    if path.suffix.lower() not in suffixes:
        raise DatasetError(f"{path}: expected a {what} file ending in {', '.join(suffixes)}")
    return path


def _read_broad_arrays(path: Path) -> tuple[dict[str, np.ndarray], float]:
    if path.suffix.lower() == ".mat":
        import scipy.io

        try:
            raw = scipy.io.loadmat(str(path))
        except Exception as exc:  # scipy raises several types for a bad file
            raise DatasetError(f"{path}: not a readable MATLAB file ({exc})") from exc
        missing = [k for k in (*_BROAD_ARRAYS, "sampling_rate") if k not in raw]
        if missing:
            raise DatasetError(f"{path}: not a BROAD trial, missing variables {missing}")
        arrays = {k: np.asarray(raw[k]) for k in _BROAD_ARRAYS}
        arrays["movement"] = arrays["movement"].reshape(-1)
        rate = float(np.asarray(raw["sampling_rate"]).squeeze())
        return arrays, rate
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path}: not a readable HDF5 file ({exc})") from exc
    with f:
        missing = [k for k in _BROAD_ARRAYS if k not in f]
        if missing:
            raise DatasetError(f"{path}: not a BROAD trial, missing datasets {missing}")
        try:
            arrays = {k: np.asarray(f[k][()]) for k in _BROAD_ARRAYS}
        except (OSError, ValueError, TypeError) as exc:  # a damaged dataset
            raise DatasetError(f"{path}: damaged, cannot read its data "
                               f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
                               ) from exc
        if "sampling_rate" in f.attrs:
            rate = float(np.asarray(f.attrs["sampling_rate"]).squeeze())
        elif "sampling_rate" in f:
            rate = float(np.asarray(f["sampling_rate"][()]).squeeze())
        else:
            raise DatasetError(f"{path}: no 'sampling_rate' attribute or dataset")
    return arrays, rate


def load_broad(path, groups: list[str] | None = None) -> Trial:
    """One BROAD trial from ``.hdf5`` or ``.mat``."""
    path = _check_file(Path(path), BROAD_SUFFIXES, "BROAD trial (.hdf5 or .mat)")
    a, rate = _read_broad_arrays(path)
    n = a["imu_gyr"].shape[0]
    shapes = {"imu_gyr": (n, 3), "imu_acc": (n, 3), "imu_mag": (n, 3), "opt_quat": (n, 4),
              "movement": (n,)}
    for k, want in shapes.items():
        if a[k].shape != want:
            raise DatasetError(f"{path}: {k} has shape {a[k].shape}, expected {want}")
    if not rate > 0:
        raise DatasetError(f"{path}: sampling_rate must be positive, got {rate}")
    return Trial(
        name=path.stem,
        rate_hz=rate,
        gyr=np.ascontiguousarray(a["imu_gyr"], dtype=np.float64),
        acc=np.ascontiguousarray(a["imu_acc"], dtype=np.float64),
        mag=np.ascontiguousarray(a["imu_mag"], dtype=np.float64),
        quat_ref_enu=np.ascontiguousarray(a["opt_quat"], dtype=np.float64),
        movement=a["movement"].astype(bool),
        groups=list(groups) if groups else ["all_trials"],
        source=str(path),
    )


def _trial_groups(directory: Path) -> dict[str, list[str]]:
    meta = directory / "trials.json"
    if not meta.is_file():
        return {}
    try:
        data = json.loads(meta.read_text())
        return {name: list(info.get("groups", [])) for name, info in data["trials"].items()}
    except (ValueError, KeyError, AttributeError) as exc:
        raise DatasetError(f"{meta}: expected {{'trials': {{NAME: {{'groups': [...]}}}}}}") from exc


def _list_dir(directory, suffixes: tuple[str, ...], what: str) -> tuple[Path, list[Path]]:
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"data directory not found: {directory}")
    files = sorted(p for p in directory.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
    if not files:
        raise DatasetError(
            f"{directory}: no {what} files found (expected files ending in {', '.join(suffixes)})"
        )
    return directory, files


def _load_each(files: list[Path], load, skipped: dict[str, str] | None) -> list[Trial]:
    """``load(path)`` for every file, sorted by trial name. A file that cannot be read raises
    :class:`DatasetError` — or, with ``skipped``, is left out and its reason kept there by
    file name."""
    trials = []
    for p in files:
        try:
            trials.append(load(p))
        except (DatasetError, OSError) as exc:
            if skipped is None:
                raise
            skipped[p.stem] = str(exc)
    return sorted(trials, key=lambda t: t.name)


def load_broad_dir(directory, names: list[str] | None = None,
                   skipped: dict[str, str] | None = None) -> list[Trial]:
    """All BROAD trials of a directory, sorted by name, with groups from ``trials.json``.

    ``names`` (file stems) restricts the selection. Without ``trials.json`` every trial is in
    ``all_trials`` only. ``skipped``: see :func:`_load_each`.
    """
    directory, files = _list_dir(directory, BROAD_SUFFIXES, "BROAD trial")
    if names is not None:
        wanted = set(names)
        files = [p for p in files if p.stem in wanted]
        missing = wanted - {p.stem for p in files}
        if missing:
            raise DatasetError(f"{directory}: no trial named {sorted(missing)}")
    groups = _trial_groups(directory)
    return _load_each(files, lambda p: load_broad(p, groups.get(p.stem)), skipped)


# -- RepoIMU ------------------------------------------------------------------------------------

_REPOIMU_COLUMNS = 14  # time; qw qx qy qz; acc x y z; gyr x y z; mag x y z


def load_repoimu(path) -> Trial:
    """One RepoIMU trial (CSV, ';'-separated, two header lines, 100 Hz).

    Columns: time (s); Vicon quaternion w, x, y, z; accelerometer m/s² x, y, z; gyroscope rad/s
    x, y, z; magnetometer x, y, z. The Vicon frame is not ENU: score it with alignment.
    """
    path = _check_file(Path(path), (".csv",), "RepoIMU (.csv)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "Empty input file"
            data = np.genfromtxt(path, delimiter=";", skip_header=2, dtype=float)
    except ValueError as exc:
        raise DatasetError(f"{path}: not a RepoIMU CSV ({exc})") from exc
    if data.size == 0:
        raise DatasetError(f"{path}: no data rows after the two header lines")
    if data.ndim == 1:
        data = data.reshape(1, -1)
    if data.shape[1] < _REPOIMU_COLUMNS:
        raise DatasetError(
            f"{path}: expected {_REPOIMU_COLUMNS} ';'-separated columns (time; quat w,x,y,z; "
            f"acc x,y,z; gyr x,y,z; mag x,y,z) after two header lines, got {data.shape[1]}"
        )
    if data.shape[0] == 0:
        raise DatasetError(f"{path}: no data rows after the two header lines")
    empty = np.flatnonzero(~np.isfinite(data[:, :_REPOIMU_COLUMNS]).any(axis=0))
    if empty.size:
        raise DatasetError(
            f"{path}: columns {[int(c) + 1 for c in empty]} hold no numbers; expected time; "
            "quat w,x,y,z; acc x,y,z; gyr x,y,z; mag x,y,z"
        )
    prefix = path.stem.split("_")[0]
    n = data.shape[0]
    return Trial(
        name=path.stem,
        rate_hz=REPOIMU_RATE_HZ,
        gyr=np.ascontiguousarray(data[:, 8:11]),
        acc=np.ascontiguousarray(data[:, 5:8]),
        mag=np.ascontiguousarray(data[:, 11:14]),
        quat_ref_enu=np.ascontiguousarray(data[:, 1:5]),
        movement=np.ones(n, dtype=bool),
        groups=["all_trials", prefix] if prefix and prefix != "all_trials" else ["all_trials"],
        source=str(path),
        timestamps_s=np.ascontiguousarray(data[:, 0]),
        reference_frame_known=False,
    )


def load_repoimu_dir(directory, skipped: dict[str, str] | None = None) -> list[Trial]:
    """All RepoIMU CSV files of a directory, sorted by name (``skipped``: see
    :func:`_load_each`)."""
    _, files = _list_dir(directory, (".csv",), "RepoIMU .csv")
    return _load_each(files, load_repoimu, skipped)


FORMATS = {"broad": load_broad_dir, "repoimu": load_repoimu_dir}


def load_dir(directory, fmt: str = "broad") -> list[Trial]:
    try:
        loader = FORMATS[fmt]
    except KeyError:
        raise DatasetError(f"unknown format {fmt!r}; known: {', '.join(FORMATS)}") from None
    return loader(directory)


# -- triax MCAP recordings ----------------------------------------------------------------------


def load_recording(path, rig: str | None = None) -> Trial:
    """The IMU stream of a triax MCAP recording as a :class:`Trial` (rig ``rig``, or the only
    one). The reference (``ReferenceAttitude``, body→NED) is joined by ``seq`` and converted to
    ENU; samples without one are NaN there and not in ``movement``. Timestamps are the device
    times; the rate is their median."""
    from triax.conventions import ned_to_enu
    from triax.recording import LogReader
    from triax.schemas import ImuSample, ReferenceAttitude

    path = _check_file(Path(path), (".mcap",), "triax MCAP recording (.mcap)")
    imu: dict[str, list] = {}
    ref: dict[str, dict[int, list[float]]] = {}
    for rec in LogReader(path):
        b = rec.batch() if rec.is_bus else None  # CDR batches, JSON batches or messages
        if b is None:
            continue
        if b.sample is ImuSample:
            imu.setdefault(b.rig, []).extend(zip(
                b.seq.tolist(), b.t_device_ns.tolist(), b.gyr_rad_s.tolist(),
                b.acc_m_s2.tolist(), b.mag_gauss.tolist(), strict=True))
        elif b.sample is ReferenceAttitude:
            ref.setdefault(b.rig, {}).update(zip(b.seq.tolist(), b.quat_wxyz.tolist(),
                                                 strict=True))
    if not imu:
        raise DatasetError(f"{path}: no {ImuSample.SCHEMA_NAME} messages")
    if rig is None:
        if len(imu) > 1:
            raise DatasetError(f"{path}: several rigs ({', '.join(sorted(imu))}); choose one")
        rig = next(iter(imu))
    if rig not in imu:
        raise DatasetError(f"{path}: no IMU samples of rig {rig!r}; rigs: {', '.join(imu)}")
    rows = sorted(imu[rig], key=lambda r: r[1])
    t_s = np.array([r[1] for r in rows], dtype=np.float64) * 1e-9
    dts = np.diff(t_s)
    good = dts[dts > 0]
    if good.size == 0:
        raise DatasetError(f"{path}: fewer than two IMU samples with increasing device time")
    refs = ref.get(rig, {})
    q = np.full((len(rows), 4), np.nan)
    for i, r in enumerate(rows):
        if r[0] in refs:
            q[i] = refs[r[0]]
    has = np.isfinite(q).all(axis=1)
    q[has] = ned_to_enu(q[has])
    return Trial(
        name=path.stem,
        rate_hz=float(1.0 / np.median(good)),
        gyr=np.array([r[2] for r in rows], dtype=np.float64),
        acc=np.array([r[3] for r in rows], dtype=np.float64),
        mag=np.array([r[4] for r in rows], dtype=np.float64),
        quat_ref_enu=q,
        movement=has,
        source=str(path),
        timestamps_s=t_s - t_s[0],
    )


def load_any(path) -> Trial:
    """One trial from a BROAD file, a RepoIMU CSV or a triax MCAP recording, by its suffix."""
    suffix = Path(path).suffix.lower()
    if suffix in BROAD_SUFFIXES:
        return load_broad(path)
    if suffix == ".csv":
        return load_repoimu(path)
    if suffix == ".mcap":
        return load_recording(path)
    raise DatasetError(f"{path}: expected a BROAD trial ({', '.join(BROAD_SUFFIXES)}), a RepoIMU "
                       ".csv or a triax .mcap recording")
