"""From timed streams (IMU, magnetometer, reference, each with its own stamps) to a
:class:`~triax.datasets.Trial`: the one path every recording reader ends in."""

from __future__ import annotations

import numpy as np

from triax.datasets import DatasetError, Trial
from triax.pairing import increasing, pair_reference

#: More stamps than this fraction out of order: the stamps are not a clock, say so.
_MAX_DROPPED_FRACTION = 0.5
UT_TO_GAUSS = 0.01  #: a trial's magnetometer is in µT; the live bounds are in gauss


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _bounded(gyr, acc, mag, notes: list[str]) -> tuple[np.ndarray, np.ndarray | None]:
    """The live formats' rule (:func:`triax.services.ingest.formats.base.usable`): the
    samples whose gyro and accelerometer are finite and within bounds, and the magnetometer
    with NaN where it is not (those samples run 6D, as live ones flagged "mag missing");
    what was not used is counted in ``notes``."""
    from triax.services.ingest.formats.base import (
        MAX_ACC_M_S2,
        MAX_GYR_RAD_S,
        MAX_MAG_GAUSS,
        usable,
    )

    ok, mag_ok = usable(gyr, acc, None if mag is None else mag * UT_TO_GAUSS)
    if not ok.all():
        bad = ~ok
        notes.append(f"IMU: {int(bad.sum())} samples with a gyro or accelerometer value that "
                     f"is not finite or beyond ±{MAX_GYR_RAD_S:g} rad/s, ±{MAX_ACC_M_S2:g} m/s² "
                     f"not used (the first at sample {_first(bad)})")
    if mag is not None and not mag_ok[ok].all():
        bad = ok & ~mag_ok
        notes.append(f"magnetometer: {int(bad.sum())} samples not finite, zero or beyond "
                     f"±{MAX_MAG_GAUSS:g} gauss: those run 6D (the first at sample "
                     f"{_first(bad)})")
        mag = np.where(mag_ok[:, None], mag, np.nan)
        if not mag_ok[ok].any():
            notes.append("no usable magnetometer sample: every filter runs 6D")
            mag = None
    return ok, mag


def _ordered(what: str, t_ns: np.ndarray, notes: list[str], hint: str = "") -> np.ndarray:
    """Mask of the samples with increasing stamps; the others are counted in ``notes``."""
    keep = increasing(t_ns)
    dropped = int((~keep).sum())
    if dropped and dropped > _MAX_DROPPED_FRACTION * keep.shape[0]:
        raise DatasetError(f"{what}: {dropped} of {keep.shape[0]} stamps are not later than "
                           f"the one before: these stamps are not a clock{hint}")
    if dropped:
        first = int(np.flatnonzero(~keep)[0])
        notes.append(f"{what}: {dropped} sample{'s' * (dropped != 1)} with a stamp not later "
                     f"than the one before skipped (the first at sample {first})")
    return keep


def _hold(t_imu_ns: np.ndarray, t_ns: np.ndarray, values: np.ndarray, what: str,
          notes: list[str]) -> np.ndarray:
    """``values`` (stamped ``t_ns``) at the IMU stamps: the latest at or before each (causal,
    as a live filter would have it); the samples before the first take the first."""
    j = np.searchsorted(t_ns, t_imu_ns, side="right") - 1
    early = int((j < 0).sum())
    if early:
        notes.append(f"{what}: the {early} IMU samples before its first sample take that one")
    return values[np.clip(j, 0, None)]


def build_trial(name: str, *, t_imu_ns, gyr, acc, mag=None, t_mag_ns=None, t_ref_ns=None,
                q_ref_enu=None, tolerance_s: float | None = None, source: str = "",
                groups: list[str] | None = None, notes: list[str] | None = None,
                reference_frame_known: bool = True, stamp_hint: str = "") -> Trial:
    """A trial from stamped streams (integer ns stamps).

    ``mag``: per IMU sample (``t_mag_ns`` None) or stamped on its own (held onto the IMU
    stamps, :func:`_hold`); None: no magnetometer (every filter runs 6D). ``q_ref_enu``
    (body→ENU, the IMU's body axes) at ``t_ref_ns``: paired with the IMU samples
    (:func:`triax.pairing.pair_reference`); None: no reference (the trial cannot be scored, but
    can be imported). Samples whose stamp is not later than the one before are skipped and
    counted in ``notes``.
    """
    notes = list(notes or [])
    t_imu = np.asarray(t_imu_ns, dtype=np.int64).reshape(-1)
    gyr = np.asarray(gyr, dtype=np.float64).reshape(-1, 3)
    acc = np.asarray(acc, dtype=np.float64).reshape(-1, 3)
    if mag is not None:
        mag = np.asarray(mag, dtype=np.float64).reshape(-1, 3)
    if not t_imu.shape[0] == gyr.shape[0] == acc.shape[0] or (
            mag is not None and t_mag_ns is None and mag.shape[0] != t_imu.shape[0]):
        raise ValueError("IMU stamps and arrays differ in length")
    if mag is not None and t_mag_ns is not None:
        t_mag = np.asarray(t_mag_ns, dtype=np.int64).reshape(-1)
        if t_mag.shape[0] == 0:
            raise DatasetError(f"{source or name}: no magnetometer samples")
        k = _ordered("magnetometer", t_mag, notes, stamp_hint)
        mag = _hold(t_imu, t_mag[k], mag[k], "magnetometer", notes)
    used, mag = _bounded(gyr, acc, mag, notes)
    t_imu, gyr, acc = t_imu[used], gyr[used], acc[used]
    mag = None if mag is None else mag[used]
    keep = _ordered("IMU", t_imu, notes, stamp_hint)
    t_imu, gyr, acc = t_imu[keep], gyr[keep], acc[keep]
    if t_imu.shape[0] < 2:
        raise DatasetError(f"{source or name}: fewer than two IMU samples")
    mag = None if mag is None else mag[keep]
    pairing = None
    n = t_imu.shape[0]
    q = np.full((n, 4), np.nan)
    if q_ref_enu is not None:
        t_ref = np.asarray(t_ref_ns, dtype=np.int64).reshape(-1)
        q_in = np.asarray(q_ref_enu, dtype=float).reshape(-1, 4)
        finite = np.isfinite(q_in).all(axis=1) & (np.linalg.norm(q_in, axis=1) > 0.5)
        if (~finite).any():
            notes.append(f"reference: {int((~finite).sum())} samples without a finite unit "
                         "quaternion skipped")
        t_ref, q_in = t_ref[finite], q_in[finite]
        k = _ordered("reference", t_ref, notes, stamp_hint)
        q, pairing = pair_reference(t_imu, t_ref[k], q_in[k], tolerance_s)
    t_s = (t_imu - t_imu[0]) * 1e-9
    return Trial(
        name=name,
        rate_hz=float(1.0 / np.median(np.diff(t_s))),
        gyr=np.ascontiguousarray(gyr),
        acc=np.ascontiguousarray(acc),
        mag=None if mag is None else np.ascontiguousarray(mag),
        quat_ref_enu=q,
        movement=np.isfinite(q).all(axis=1),
        groups=list(groups or ["all_trials"]),
        source=source,
        timestamps_s=t_s,
        reference_frame_known=reference_frame_known,
        t0_ns=int(t_imu[0]),
        pairing=pairing,
        notes=notes,
    )
