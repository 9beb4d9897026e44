"""The Joseph-form scalar update the Kalman variants used before, kept as the reference the
tests compare the production update (:func:`.kernels.gain_unit`) with — never on a hot path.

``P ← (I − k hᵀ) P (I − k hᵀ)ᵀ + r k kᵀ = P − k uᵀ − u kᵀ + s k kᵀ`` with ``u = P h``,
``s = hᵀ P h + r``, ``k = u / s``: algebraically equal to ``P − u uᵀ/s`` for the optimal gain.
:func:`reference_variant` builds a Kalman variant with it (same state, parameters and
everything else), so whole runs can be compared.
"""

from __future__ import annotations

import math

import numpy as np

from .base import Variant
from .jit import kernel


@kernel
def _joseph_rank1(x, P, u, s, innov):
    """The shared tail, given ``u = P h`` and ``s``: only the upper triangle is computed and
    mirrored, each entry from terms that commute under the swap of its indices."""
    if not (s > 0.0) or not math.isfinite(s):
        return False
    n = x.shape[0]
    inv_s = 1.0 / s
    for i in range(n):
        x[i] += u[i] * inv_s * innov
    for a in range(n):
        ka = u[a] * inv_s
        for b in range(a, n):
            kb = u[b] * inv_s
            v = P[a, b] - (ka * u[b] + u[a] * kb) + s * (ka * kb)
            P[a, b] = v
            P[b, a] = v
    return True


@kernel
def _joseph_batch_row(x, P, U, W, k, s, innov):
    """Row ``k`` of the batch holds u = P h: update P at once, then leave the row zero."""
    ok = _joseph_rank1(x, P, U[k], s, innov)
    for a in range(x.shape[0]):
        U[k, a] = 0.0
        W[k, a] = 0.0
    return ok


@kernel
def joseph_unit(x, P, U, W, k, i, j, innov, r):
    """As :func:`.kernels.gain_unit` (``h = e_i`` or ``e_i + e_j``), but P updated at once in
    Joseph form (rows ``k`` of U and W left zero, so :func:`.kernels.downdate` changes nothing)."""
    n = x.shape[0]
    u = U[k]
    for a in range(n):
        u[a] = P[a, i] + P[a, j] if j >= 0 else P[a, i]
    s = u[i] + (u[j] if j >= 0 else 0.0) + r
    return _joseph_batch_row(x, P, U, W, k, s, innov)


@kernel
def joseph_triple(x, P, U, W, k0, i, j, z0, z1, z2, r):
    """As :func:`.kernels.gain_triple`: three :func:`joseph_unit` updates in turn."""
    for t in range(3):
        z = z0 if t == 0 else (z1 if t == 1 else z2)
        innov = z - (x[i + t] + x[j + t] if j >= 0 else x[i + t])
        joseph_unit(x, P, U, W, k0 + t, i + t, j + t if j >= 0 else -1, innov, r)


@kernel
def joseph_block(x, P, U, W, k, h, c0, innov, r):
    """As :func:`.kernels.gain_block` (``h`` dense on ``c0 .. c0+len(h)``), in Joseph form."""
    n = x.shape[0]
    m = h.shape[0]
    u = U[k]
    for a in range(n):
        acc = 0.0
        for j in range(m):
            acc += P[a, c0 + j] * h[j]
        u[a] = acc
    s = r
    for j in range(m):
        s += h[j] * u[c0 + j]
    return _joseph_batch_row(x, P, U, W, k, s, innov)


@kernel
def joseph_update(x, P, h, innov, r):
    """One scalar measurement with a dense ``h`` (NumPy-callable, for tests)."""
    n = x.shape[0]
    u = np.empty(n)
    s = r
    for a in range(n):
        acc = 0.0
        for j in range(n):
            acc += P[a, j] * h[j]
        u[a] = acc
        s += h[a] * acc
    return _joseph_rank1(x, P, u, s, innov)


def reference_variant(name: str) -> Variant:
    """The Kalman variant ``name`` with the Joseph-form update (named ``joseph_<name>``)."""
    from .dcm_rows import DERIVED, DERIVED_EXT, STATE, STATE_EXT, WORK, make_cascade
    from .variants import ekf_dcm, ekf_dcm_ext, ekf_quaternion

    v = {"ekf_quaternion": ekf_quaternion, "ekf_dcm": ekf_dcm, "ekf_dcm_ext": ekf_dcm_ext}[name]
    if name == "ekf_quaternion":
        init, update = v.init, v.make_update(joseph_triple, joseph_block)
        return Variant(f"joseph_{name}", v.EkfQuaternionParams, init, update, state=v.STATE,
                       work=v.WORK, derived=v.DERIVED)
    ext = name == "ekf_dcm_ext"
    init, update = make_cascade(ext, joseph_triple)
    return Variant(f"joseph_{name}", v.VARIANT.Params, init, update,
                   state=STATE_EXT if ext else STATE, work=WORK,
                   derived=DERIVED_EXT if ext else DERIVED)
