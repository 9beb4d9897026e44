"""``ahrs_madgwick`` — the ``ahrs`` package's Madgwick filter (pure Python)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from triax.conventions import quat_from_axis_angle, quat_multiply

from .base import PeerFilter

#: ``ahrs`` Madgwick's earth frame is x north, z up (NWU): ENU = Rz(90°) ⊗ NWU.
_Q_ENU_FROM_NWU = quat_from_axis_angle([0.0, 0.0, 1.0], np.pi / 2)


class AhrsMadgwickPeer(PeerFilter):
    """The ``ahrs`` package's Madgwick (pure Python), default gains.

    ``ahrs`` starts from an e-compass / accelerometer quaternion on the first sample and then
    integrates from the second; its earth frame is x north, z up, converted with
    ``q_ENU = [cos 45°, 0, 0, sin 45°] ⊗ q``.
    """

    order = 3

    name = "ahrs_madgwick"
    defaults: ClassVar[dict] = {"gain_imu": 0.033, "gain_marg": 0.041}

    def _import(self) -> None:
        from ahrs.common.orientation import acc2q, ecompass
        from ahrs.filters import Madgwick

        self._cls = Madgwick
        self._acc2q = acc2q
        self._ecompass = ecompass

    def _start(self, rate_hz, quat0_enu) -> None:
        self._madg = {
            mode: self._cls(frequency=rate_hz, gain=self.params[f"gain_{mode}"])
            for mode in ("imu", "marg")
        }
        self._dt = 1.0 / rate_hz
        # the internal (NWU) state; None: not started yet
        self._q_nwu = None if quat0_enu is None else quat_multiply(
            _Q_ENU_FROM_NWU * [1, -1, -1, -1], quat0_enu
        )

    def _first(self, a, m) -> np.ndarray:
        if m is None:
            return np.asarray(self._acc2q(a), dtype=float)
        return np.asarray(self._ecompass(a, m, frame="NED", representation="quaternion"), float)

    def _step_enu(self, g, a, m, dt):
        if self._q_nwu is None:
            self._q_nwu = self._first(a, m)
        elif m is None:
            self._q_nwu = self._madg["imu"].updateIMU(self._q_nwu, g, a, dt=dt or self._dt)
        else:
            self._q_nwu = self._madg["marg"].updateMARG(self._q_nwu, g, a, m, dt=dt or self._dt)
        return quat_multiply(_Q_ENU_FROM_NWU, self._q_nwu)

    def _batch_enu(self, g, a, m):
        n = g.shape[0]
        if n == 0:
            return np.empty((0, 4))
        if self._q_nwu is None and n > 1:  # the package's own batch path
            mode = "imu" if m is None else "marg"
            est = self._cls(gyr=g, acc=a, mag=m, frequency=self.rate_hz,
                            gain=self.params[f"gain_{mode}"])
            q = np.asarray(est.Q, dtype=float)
            self._q_nwu = q[-1].copy()
            return quat_multiply(_Q_ENU_FROM_NWU, q)
        return super()._batch_enu(g, a, m)


PEER = AhrsMadgwickPeer
