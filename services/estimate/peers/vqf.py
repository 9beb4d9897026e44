"""``vqf`` — VQF (Laidig & Seel 2023), the ``vqf`` package's C++ core."""

from __future__ import annotations

import numpy as np

from .base import PeerFilter


class VqfPeer(PeerFilter):
    """VQF (Laidig & Seel 2023), the ``vqf`` package's C++ core, default parameters."""

    order = 1

    name = "vqf"

    def _import(self) -> None:
        import vqf

        self._vqf_mod = vqf

    def _start(self, rate_hz, quat0_enu) -> None:
        if quat0_enu is not None:
            raise NotImplementedError("vqf: an initial quaternion is not supported")
        self._vqf = self._vqf_mod.VQF(1.0 / rate_hz)

    def _step_enu(self, g, a, m, dt):
        g = np.ascontiguousarray(g, dtype=np.float64)
        a = np.ascontiguousarray(a, dtype=np.float64)
        if m is None:
            self._vqf.update(g, a)
            return self._vqf.getQuat6D()
        self._vqf.update(g, a, np.ascontiguousarray(m, dtype=np.float64))
        return self._vqf.getQuat9D()

    def _batch_enu(self, g, a, m):
        g = np.ascontiguousarray(g, dtype=np.float64)
        a = np.ascontiguousarray(a, dtype=np.float64)
        if m is None:
            return self._vqf.updateBatch(g, a)["quat6D"]
        return self._vqf.updateBatch(g, a, np.ascontiguousarray(m, dtype=np.float64))["quat9D"]


PEER = VqfPeer
