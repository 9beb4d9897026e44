"""Turntable encoders (thesis-notes §5): three 16-bit counters → table angles.

2500 lines ×4 = 10000 counts/rev; angle = ``(ENC − 32000) · 360 / 10000`` °. The counters are
16 bits wide, so a table turning continuously wraps them every 6.5536 turns;
:class:`EncoderUnwrapper` removes the wrap (assuming less than half a counter range,
32768 counts ≈ 3.3 turns, between two samples).

Turntable kinematics (see docs/wire-protocol.md): channel 0 = x (inner axis, roll), channel 1 =
y (middle axis, pitch), channel 2 = z (outer axis, yaw, vertical). At 32000 counts on every
channel the IMU body axes coincide with NED. The inner axis rides on the middle one, which
rides on the outer one, so the table composes like the Z-Y-X Euler sequence:
``q_body→NED = qz(z) ⊗ qy(y) ⊗ qx(x)``.
"""

from __future__ import annotations

import numpy as np

from triax.conventions import euler_to_quat, quat_canonical, quat_to_euler

COUNTS_PER_REV = 10000
ZERO_COUNT = 32000
COUNTER_MODULUS = 1 << 16


def counts_to_deg(counts) -> np.ndarray:
    """(ENC − 32000)·360/10000, for (unwrapped) counts."""
    return (np.asarray(counts, dtype=float) - ZERO_COUNT) * 360.0 / COUNTS_PER_REV


def counts_to_rad(counts) -> np.ndarray:
    return np.deg2rad(counts_to_deg(counts))


def rad_to_counts(angles_rad) -> np.ndarray:
    """Inverse, quantised to whole counts, *unwrapped* (may exceed 16 bits)."""
    a = np.asarray(angles_rad, dtype=float)
    return (ZERO_COUNT + np.rint(np.rad2deg(a) * COUNTS_PER_REV / 360.0)).astype(np.int64)


def wrap_counts(counts) -> np.ndarray:
    """Unwrapped counts → what a 16-bit counter shows."""
    return np.asarray(counts, dtype=np.int64) % COUNTER_MODULUS


class EncoderUnwrapper:
    """Removes the 16-bit wrap of each counter, sample by sample."""

    def __init__(self) -> None:
        self._last: tuple[int, ...] | None = None  # last raw
        self._acc: tuple[int, ...] | None = None  # last unwrapped

    def reset(self) -> None:
        self._last = self._acc = None

    def update(self, raw_counts) -> np.ndarray:
        return np.array(self.update_counts(raw_counts), dtype=np.int64)

    def update_counts(self, raw_counts) -> tuple[int, ...]:
        """:meth:`update` in plain ints (the decoder's per-frame path)."""
        raw = tuple(int(c) % COUNTER_MODULUS for c in raw_counts)
        if self._last is None:
            self._acc = raw
        else:
            half = COUNTER_MODULUS // 2
            steps = ((r - last) % COUNTER_MODULUS for r, last in zip(raw, self._last,
                                                                     strict=True))
            self._acc = tuple(a + (d - COUNTER_MODULUS if d >= half else d)
                              for a, d in zip(self._acc, steps, strict=True))
        self._last = raw
        return self._acc


def table_quat(angles_rad) -> np.ndarray:
    """Table angles [x, y, z] (rad) → body→NED quaternion ``qz ⊗ qy ⊗ qx``, w ≥ 0."""
    return quat_canonical(euler_to_quat(np.asarray(angles_rad, dtype=float)))


def table_euler(angles_rad) -> np.ndarray:
    """Table angles → Z-Y-X Euler [roll, pitch, yaw] in the conventions' ranges."""
    return quat_to_euler(table_quat(angles_rad))
