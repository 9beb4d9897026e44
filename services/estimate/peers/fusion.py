"""``fusion`` — x-io Fusion (the ``imufusion`` package)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from .base import PeerFilter

_DEG = 180.0 / np.pi


class FusionPeer(PeerFilter):
    """x-io Fusion (``imufusion``): gain 0.5, acceleration and magnetic rejection 10°.

    Fusion takes the gyro in °/s and the accelerometer in g; it runs with its ENU convention.
    """

    order = 2

    name = "fusion"
    defaults: ClassVar[dict] = {
        "gain": 0.5,
        "acceleration_rejection": 10.0,
        "magnetic_rejection": 10.0,
        "rejection_timeout_s": 5.0,
        "gyroscope_range": 0.0,
        "gravity_m_s2": 9.80665,
    }

    def _import(self) -> None:
        import imufusion

        self._fusion = imufusion

    def _start(self, rate_hz, quat0_enu) -> None:
        f = self._fusion
        p = self.params
        settings = f.AhrsSettings()
        settings.sample_rate = float(rate_hz)
        settings.convention = f.CONVENTION_ENU
        settings.gain = float(p["gain"])
        settings.gyroscope_range = float(p["gyroscope_range"])
        settings.acceleration_rejection = float(p["acceleration_rejection"])
        settings.magnetic_rejection = float(p["magnetic_rejection"])
        settings.rejection_timeout = float(round(p["rejection_timeout_s"] * rate_hz))
        self._ahrs = f.Ahrs()
        self._ahrs.set_settings(settings)
        self._period = 1.0 / rate_hz
        if quat0_enu is not None:
            self._ahrs.set_quaternion(np.asarray(quat0_enu, dtype=np.float64))
            self._ahrs.skip_startup()

    def _step_enu(self, g, a, m, dt):
        period = self._period if dt is None else float(dt)
        self._ahrs.set_sample_period(period)
        gd = np.ascontiguousarray(g, dtype=np.float64) * _DEG
        ag = np.ascontiguousarray(a, dtype=np.float64) / self.params["gravity_m_s2"]
        if m is None:
            self._ahrs.update_no_magnetometer(gd, ag)
        else:
            self._ahrs.update(gd, ag, np.ascontiguousarray(m, dtype=np.float64))
        return np.asarray(self._ahrs.get_quaternion(), dtype=float)


PEER = FusionPeer
