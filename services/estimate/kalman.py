"""The Kalman measurement update, one scalar at a time, P written once per batch.

For a scalar measurement z = h·x + v, v ~ N(0, r), with u = P h and s = hᵀ P h + r, the optimal
update is x ← x + u·ν/s and P ← P − u uᵀ/s. This equals the Joseph form
(I − k hᵀ) P (I − k hᵀ)ᵀ + r k kᵀ algebraically for the optimal gain k = u/s (joseph.py keeps the
Joseph form; the long-run test compares whole runs). A sample's m measurements are fused in
order, each against the state the previous ones left (sequential = batch for a diagonal R), but
P is written once: measurement k's u_k = P_{k−1} h_k = P h_k − Σ_{l<k} u_l (w_l·h_k) with
w_l = u_l/s_l, and the batch ends with P ← P − Σ_k u_k w_kᵀ, computed on the upper triangle and
written to both (P stays symmetric to the last bit). One division per measurement and one pass
over P, instead of m passes.
"""

from __future__ import annotations

import math

from .jit import kernel


@kernel(inline=True)
def _gain_tail(x, U, W, k, s, innov):
    """``U[k]`` holds u_k: finish measurement k (``W[k]``, the state). A non-positive ``s``
    drops the measurement (zero row)."""
    n = x.shape[0]
    uk, wk = U[k], W[k]
    if not (s > 0.0) or not math.isfinite(s):
        for a in range(n):
            uk[a] = 0.0
            wk[a] = 0.0
        return False
    inv = 1.0 / s
    g = innov * inv
    for a in range(n):
        wk[a] = uk[a] * inv
        x[a] += uk[a] * g
    return True


@kernel(inline=True)
def gain_unit(x, P, U, W, k, i, j, innov, r):
    """Measurement ``k`` of a batch with ``h = e_i`` (one state measured directly; ``j < 0``)
    or ``h = e_i + e_j``; ``innov`` = z − h·x at the current x. Updates x; P waits for
    :func:`downdate`. False if dropped (innovation variance not positive)."""
    n = x.shape[0]
    uk = U[k]
    if j >= 0:
        for a in range(n):
            uk[a] = P[i, a] + P[j, a]  # = (P h)_a, P symmetric
        for l in range(k):
            d = W[l, i] + W[l, j]
            for a in range(n):
                uk[a] -= U[l, a] * d
        s = uk[i] + uk[j] + r
    else:
        for a in range(n):
            uk[a] = P[i, a]
        for l in range(k):
            d = W[l, i]
            for a in range(n):
                uk[a] -= U[l, a] * d
        s = uk[i] + r
    return _gain_tail(x, U, W, k, s, innov)


@kernel(inline=True)
def gain_triple(x, P, U, W, k0, i, j, z0, z1, z2, r):
    """Measurements ``k0 .. k0+2`` (k0 = 0 or 3) of a batch: ``h_t = e_{i+t}`` (+ ``e_{j+t}``
    when j ≥ 0) for t = 0, 1, 2, each of variance ``r``, measured ``z_t`` — the three gyro axes,
    or one measured row of C. Equal to three :func:`gain_unit` calls, but the three gains are
    solved on their 3×3 block in registers and the state and batch rows written in two passes.
    """
    n = x.shape[0]
    jj = j if j >= 0 else i  # h_t·v = v[i+t] + wj·v[jj+t]
    wj = 1.0 if j >= 0 else 0.0
    U0, U1, U2 = U[k0], U[k0 + 1], U[k0 + 2]
    W0, W1, W2 = W[k0], W[k0 + 1], W[k0 + 2]
    # P_{k0} h_t: the rows of P, less the batch's earlier three measurements (k0 = 3)
    if k0 > 0:
        d00 = W[0, i] + wj * W[0, jj]
        d01 = W[1, i] + wj * W[1, jj]
        d02 = W[2, i] + wj * W[2, jj]
        d10 = W[0, i + 1] + wj * W[0, jj + 1]
        d11 = W[1, i + 1] + wj * W[1, jj + 1]
        d12 = W[2, i + 1] + wj * W[2, jj + 1]
        d20 = W[0, i + 2] + wj * W[0, jj + 2]
        d21 = W[1, i + 2] + wj * W[1, jj + 2]
        d22 = W[2, i + 2] + wj * W[2, jj + 2]
        for a in range(n):
            p0, p1, p2 = U[0, a], U[1, a], U[2, a]
            U0[a] = P[i, a] + wj * P[jj, a] - p0 * d00 - p1 * d01 - p2 * d02
            U1[a] = P[i + 1, a] + wj * P[jj + 1, a] - p0 * d10 - p1 * d11 - p2 * d12
            U2[a] = P[i + 2, a] + wj * P[jj + 2, a] - p0 * d20 - p1 * d21 - p2 * d22
    else:
        for a in range(n):
            U0[a] = P[i, a] + wj * P[jj, a]
            U1[a] = P[i + 1, a] + wj * P[jj + 1, a]
            U2[a] = P[i + 2, a] + wj * P[jj + 2, a]
    # the block h_t·P_{k0}·h_t' and the innovations at the current state
    b00 = U0[i] + wj * U0[jj]
    b01 = U0[i + 1] + wj * U0[jj + 1]
    b02 = U0[i + 2] + wj * U0[jj + 2]
    b11 = U1[i + 1] + wj * U1[jj + 1]
    b12 = U1[i + 2] + wj * U1[jj + 2]
    b22 = U2[i + 2] + wj * U2[jj + 2]
    v0 = z0 - (x[i] + wj * x[jj])
    v1 = z1 - (x[i + 1] + wj * x[jj + 1])
    v2 = z2 - (x[i + 2] + wj * x[jj + 2])
    # measurement 0, then 1 and 2 against what the earlier ones left (a dropped one: inverse 0)
    s0 = b00 + r
    i0 = 1.0 / s0 if s0 > 0.0 and math.isfinite(s0) else 0.0
    a1, a2, g0 = b01 * i0, b02 * i0, v0 * i0
    s1 = b11 - b01 * a1 + r
    i1 = 1.0 / s1 if s1 > 0.0 and math.isfinite(s1) else 0.0
    e12 = b12 - b02 * a1
    c2, g1 = e12 * i1, (v1 - b01 * g0) * i1
    s2 = b22 - b02 * a2 - e12 * c2 + r
    i2 = 1.0 / s2 if s2 > 0.0 and math.isfinite(s2) else 0.0
    g2 = (v2 - b02 * g0 - e12 * g1) * i2
    for a in range(n):
        u0 = U0[a]
        u1 = U1[a] - u0 * a1
        u2 = U2[a] - u0 * a2 - u1 * c2
        U1[a] = u1
        U2[a] = u2
        W0[a] = u0 * i0
        W1[a] = u1 * i1
        W2[a] = u2 * i2
        x[a] += u0 * g0 + u1 * g1 + u2 * g2


@kernel(inline=True)
def gain_block(x, P, U, W, k, h, c0, innov, r):
    """As :func:`gain_unit` for an ``h`` that is zero outside ``c0 .. c0+len(h)`` (``h`` holds
    those entries)."""
    n = x.shape[0]
    m = h.shape[0]
    uk = U[k]
    for a in range(n):
        acc = 0.0
        for j in range(m):
            acc += P[c0 + j, a] * h[j]
        uk[a] = acc
    for l in range(k):
        d = 0.0
        for j in range(m):
            d += W[l, c0 + j] * h[j]
        for a in range(n):
            uk[a] -= U[l, a] * d
    s = r
    for j in range(m):
        s += h[j] * uk[c0 + j]
    return _gain_tail(x, U, W, k, s, innov)


@kernel(inline=True)
def _downdate3(P, U, W, k0):
    """``P ← P − Σ_{k0 ≤ k < k0+3} u_k w_kᵀ`` on the upper triangle, mirrored. The u entries of
    row a are held in locals: P's stores could alias them (one record), so the compiler would
    reload them for every entry."""
    n = P.shape[0]
    for a in range(n):
        u0, u1, u2 = U[k0, a], U[k0 + 1, a], U[k0 + 2, a]
        for b in range(a, n):
            v = P[a, b] - u0 * W[k0, b] - u1 * W[k0 + 1, b] - u2 * W[k0 + 2, b]
            P[a, b] = v
            P[b, a] = v


@kernel(inline=True)
def _downdate6(P, U, W):
    n = P.shape[0]
    for a in range(n):
        u0, u1, u2 = U[0, a], U[1, a], U[2, a]
        u3, u4, u5 = U[3, a], U[4, a], U[5, a]
        for b in range(a, n):
            v = (P[a, b] - u0 * W[0, b] - u1 * W[1, b] - u2 * W[2, b]
                 - u3 * W[3, b] - u4 * W[4, b] - u5 * W[5, b])
            P[a, b] = v
            P[b, a] = v


@kernel(inline=True)
def downdate(P, U, W, m):
    """End of a batch of ``m`` measurements: ``P ← P − Σ_k u_k w_kᵀ`` (unrolled for the
    batches of whole triples the variants make)."""
    if m == 6 or m == 9:
        _downdate6(P, U, W)
        if m == 9:
            _downdate3(P, U, W, 6)
    elif m == 3:
        _downdate3(P, U, W, 0)
    else:
        n = P.shape[0]
        for a in range(n):
            for b in range(a, n):
                v = P[a, b]
                for k in range(m):
                    v -= U[k, a] * W[k, b]
                P[a, b] = v
                P[b, a] = v


@kernel
def symmetrize_from_upper(P):
    n = P.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            P[j, i] = P[i, j]

