"""The names the variants' compiled functions use, as ``K.<name>``: the code is in
:mod:`.algebra` (vectors, quaternions, DCM rows, TRIAD, the output), :mod:`.kalman` (the scalar
Kalman measurement update and the one write of P) and :mod:`.driver` (flags, the driver's state,
the magnetometer delay, the initial rest, time jumps and the entry points ``update``/``run``).
"""

from __future__ import annotations

from .algebra import (
    copy_into,
    cos_sin,
    cross_into,
    lowpass_alpha,
    norm3,
    normalize3,
    normalize_quat,
    north_row,
    output,
    quat_from_rows,
    quat_integrate,
    rotate_row_by_rate,
    rows_from_quat,
    triad,
)
from .driver import (
    DELAY_SAMPLES,
    DRIVER_STATE,
    DRIVER_WORK,
    F_ACC_DISTURBED,
    F_ACC_REJECTED,
    F_CALIBRATING,
    F_HELD,
    F_MAG_DISTURBED,
    F_NO_MAG,
    F_TIME_JUMP,
    F_UNINITIALISED,
    MAX_MAG_DELAY_S,
    PHASE_CALIBRATING,
    PHASE_RUNNING,
    PHASE_UNINITIALISED,
    check_mag_delay,
    compensate_mag_delay,
    compensate_mag_delay_batch,
    delay_compensate,
    delay_push,
    make_driver,
)
from .kalman import downdate, gain_block, gain_triple, gain_unit, symmetrize_from_upper

__all__ = [
    "DELAY_SAMPLES", "DRIVER_STATE", "DRIVER_WORK", "F_ACC_DISTURBED", "F_ACC_REJECTED",
    "F_CALIBRATING", "F_HELD", "F_MAG_DISTURBED", "F_NO_MAG", "F_TIME_JUMP", "F_UNINITIALISED",
    "MAX_MAG_DELAY_S", "PHASE_CALIBRATING", "PHASE_RUNNING", "PHASE_UNINITIALISED",
    "check_mag_delay", "copy_into", "compensate_mag_delay", "compensate_mag_delay_batch", "cos_sin",
    "cross_into", "delay_compensate", "delay_push", "downdate", "gain_block", "gain_triple",
    "gain_unit", "lowpass_alpha", "make_driver", "norm3", "normalize3", "normalize_quat",
    "north_row", "output", "quat_from_rows", "quat_integrate", "rotate_row_by_rate",
    "rows_from_quat", "symmetrize_from_upper", "triad",
]
