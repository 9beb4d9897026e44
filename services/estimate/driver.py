"""The per-sample driver every variant runs in: bad input, the magnetometer delay, the initial
rest (gyro-bias) calibration, time jumps, and the compiled entry points ``update`` and ``run``.

A variant writes two functions, ``init(s, p, w, q, acc_mean, mag_mean, has_mag)`` and
``update(s, p, w, gyr, acc, mag, use_mag, dt) -> flags``; :func:`make_driver` wraps them into the
compiled entry points ``update`` (one sample, then the output) and ``run`` (a batch loop over the
same ``step``), so the batch result is by construction the result of successive single updates.
``s``, ``p``, ``w`` are the records of :mod:`.layout`: the state (the driver's fields below plus
the variant's), the parameters and the scratch. Nothing here allocates per sample.
"""

from __future__ import annotations

import math

import numpy as np

from .algebra import copy_into, lowpass_alpha, output, rotate_row_by_rate, triad
from .jit import compile_lock, is_cached, kernel
from .layout import Var

# Flags returned per sample (a bitmask); documented in base.Flag.
F_HELD = 1
F_NO_MAG = 2
F_ACC_REJECTED = 4
F_CALIBRATING = 8
F_UNINITIALISED = 16
F_MAG_DISTURBED = 32
F_ACC_DISTURBED = 64
F_TIME_JUMP = 128

PHASE_UNINITIALISED, PHASE_CALIBRATING, PHASE_RUNNING = 0, 1, 2

#: Gyro samples the magnetometer-delay compensation remembers (0.1 s at up to 2.5 kHz).
DELAY_SAMPLES = 256
#: The largest ``mag_delay_s`` accepted (s).
MAX_MAG_DELAY_S = 0.1

#: The driver's own state, first in every variant's state record.
DRIVER_STATE = (
    Var("q", 4, "the estimate: body→NED quaternion, scalar first"),
    Var("phase", (), "0: no valid sample yet, 1: initial rest (calibrating), 2: running", "i8"),
    Var("flags", (), "the last sample's Flag bits", "i8"),
    Var("bias", 3, "gyro bias subtracted before the filter sees the gyro (rad/s)"),
    Var("acc_innov_sq", (), "squared norm of the last accelerometer innovation (the "
        "variant's measurement units: unit vector or g)"),
    Var("mag_innov_sq", (), "squared norm of the last magnetometer innovation (unit vector)"),
    Var("time_jumps", (), "samples whose dt exceeded max_dt_s (re-initialised)", "i8"),
    Var("has_q0", (), "an initial quaternion was given", "?", public=False),
    Var("q0", 4, "the initial quaternion given, body→NED", public=False),
    Var("rest_n", (), "samples in the initial rest", public=False),
    Var("rest_t", (), "seconds in the initial rest", public=False),
    Var("rest_gyr_sum", 3, "sum of the gyro over the rest", public=False),
    Var("rest_acc_sum", 3, "sum of the accelerometer over the rest", public=False),
    Var("rest_mag_sum", 3, "sum of the magnetometer over the rest", public=False),
    Var("rest_mag_n", (), "magnetometer samples in the rest", public=False),
    Var("rest_gyr_lp", 3, "the gyro low-passed over rest_filter_tau_s, tested against the "
        "tolerances", public=False),
    Var("rest_acc_lp", 3, "the accelerometer, likewise", public=False),
    Var("rest_mark", (2, 5), "[samples, seconds, gyro sum] of the rest at its last two marks "
        "(one every 2·rest_filter_tau_s): the bias is the older one's", public=False),
    Var("rest_block_t", (), "seconds since the last mark", public=False),
    Var("rest_bias_t", (), "seconds of rest the gyro bias was averaged over (0: none)",
        public=False),
    Var("delay_head", (), "index of the newest entry of the gyro history", "i8", public=False),
    Var("delay_count", (), "entries in the gyro history", "i8", public=False),
    Var("delay_gyr", (DELAY_SAMPLES, 3), "recent bias-corrected gyro samples (ring)",
        public=False),
    Var("delay_dt", DELAY_SAMPLES, "their intervals (s)", public=False),
)

#: The driver's scratch, first in every variant's scratch record.
DRIVER_WORK = (
    Var("gyr_in", 3, "the sample's gyro (rad/s)"),
    Var("acc_in", 3, "the sample's accelerometer (m/s², specific force)"),
    Var("mag_in", 3, "the sample's magnetometer"),
    Var("gyr_c", 3, "the bias-corrected gyro handed to the variant"),
    Var("mag_c", 3, "the delay-compensated magnetometer handed to the variant"),
    Var("acc_mean", 3, "mean accelerometer over the rest"),
    Var("mag_mean", 3, "mean magnetometer over the rest"),
    Var("q_init", 4, "the attitude handed to the variant's init"),
    Var("rows", (3, 3), "DCM rows for TRIAD"),
)

# ---------------------------------------------------------------------------------------------
# Magnetometer delay: the sample measured the field ``delay`` seconds ago; rotate it forward by
# the body's rotation since then. A body vector fixed in the earth frame obeys ṁ = m × ω, so m is
# propagated through the gyro samples of the last ``delay`` seconds, oldest first (the oldest in
# part), each with its own interval.


@kernel(shared=True)
def delay_push(hist_gyr, hist_dt, head, count, gyr, dt):
    """Add one gyro sample to the ring; returns the new ``(head, count)``."""
    size = hist_dt.shape[0]
    head = (head + 1) % size
    hist_gyr[head, 0] = gyr[0]
    hist_gyr[head, 1] = gyr[1]
    hist_gyr[head, 2] = gyr[2]
    hist_dt[head] = dt
    return head, min(count + 1, size)


@kernel(shared=True)
def delay_compensate(hist_gyr, hist_dt, head, count, delay, mag, out):
    """``out`` = ``mag`` carried forward over the last ``delay`` seconds of the ring."""
    size = hist_dt.shape[0]
    out[0], out[1], out[2] = mag[0], mag[1], mag[2]
    # how far back the delay reaches: k samples in full before the partial oldest one
    covered = 0.0
    k = 0
    while k < count and covered + hist_dt[(head - k) % size] < delay:
        covered += hist_dt[(head - k) % size]
        k += 1
    if k < count:
        i = (head - k) % size
        rotate_row_by_rate(out, hist_gyr[i, 0], hist_gyr[i, 1], hist_gyr[i, 2], delay - covered)
    for back in range(k - 1, -1, -1):
        i = (head - back) % size
        rotate_row_by_rate(out, hist_gyr[i, 0], hist_gyr[i, 1], hist_gyr[i, 2], hist_dt[i])


@kernel(entry="compensate_mag_delay")
def compensate_mag_delay_batch(gyr, mag, dts, delay, out):
    hist_gyr = np.zeros((DELAY_SAMPLES, 3))
    hist_dt = np.zeros(DELAY_SAMPLES)
    head, count = 0, 0
    for k in range(gyr.shape[0]):
        ok = math.isfinite(gyr[k, 0] + gyr[k, 1] + gyr[k, 2] + dts[k]) and dts[k] > 0.0
        if ok:
            head, count = delay_push(hist_gyr, hist_dt, head, count, gyr[k], dts[k])
        delay_compensate(hist_gyr, hist_dt, head, count, delay if ok else 0.0, mag[k], out[k])


def compensate_mag_delay(gyr, mag, dts, delay_s: float) -> np.ndarray:
    """The magnetometer (N, 3) carried forward by ``delay_s`` through the gyro (N, 3, rad/s;
    bias not removed) with per-sample intervals ``dts`` (N,): the compensation every variant
    applies at its input with ``mag_delay_s``, for filters that have none (the peers).
    Causal; samples with a non-finite gyro or dt add no rotation."""
    gyr = np.ascontiguousarray(gyr, dtype=np.float64)
    mag = np.ascontiguousarray(mag, dtype=np.float64)
    dts = np.ascontiguousarray(dts, dtype=np.float64).reshape(-1)
    if gyr.shape != mag.shape or gyr.ndim != 2 or gyr.shape[1] != 3 or dts.shape[0] != len(gyr):
        raise ValueError(f"gyr and mag must be (N, 3) with dts (N,), got {gyr.shape}, "
                         f"{mag.shape}, {dts.shape}")
    check_mag_delay(delay_s, float(np.median(dts[dts > 0])) if np.any(dts > 0) else None)
    out = np.empty_like(mag)
    compensate_mag_delay_batch(gyr, mag, dts, float(delay_s), out)
    return out


def check_mag_delay(delay_s: float, dt_s: float | None) -> None:
    """A clear error when the gyro history cannot cover ``delay_s`` at intervals of ``dt_s``."""
    if not (0.0 <= delay_s <= MAX_MAG_DELAY_S):
        raise ValueError(f"mag_delay_s must be within [0, {MAX_MAG_DELAY_S}] s, got {delay_s}")
    if delay_s > 0 and dt_s is not None and delay_s / dt_s > DELAY_SAMPLES - 1:
        raise ValueError(
            f"mag_delay_s {delay_s} s spans {delay_s / dt_s:.0f} samples at {1 / dt_s:g} Hz; "
            f"the gyro history holds {DELAY_SAMPLES - 1}")


# ---------------------------------------------------------------------------------------------
# The per-sample driver. What does not depend on the variant (the initial rest, TRIAD, the
# magnetometer delay) is compiled once, for the driver's own records (compile_shared), and cached:
# each variant then compiles only its own functions and the small step and entry points.


@kernel(inline=True)
def _rest_reset(s, gyr, acc):
    s.rest_n = 0.0
    s.rest_t = 0.0
    s.rest_mag_n = 0.0
    s.rest_block_t = 0.0
    s.rest_bias_t = 0.0
    s.rest_mark[:] = 0.0
    for i in range(3):
        s.rest_gyr_sum[i] = 0.0
        s.rest_acc_sum[i] = 0.0
        s.rest_mag_sum[i] = 0.0
        s.bias[i] = 0.0
        s.rest_gyr_lp[i] = gyr[i]
        s.rest_acc_lp[i] = acc[i]


@kernel(inline=True)
def _rest_add(s, p, gyr, acc, mag, mag_ok, dt):
    s.rest_n += 1.0
    s.rest_t += dt
    for i in range(3):
        s.rest_gyr_sum[i] += gyr[i]
        s.rest_acc_sum[i] += acc[i]
    if mag_ok:
        s.rest_mag_n += 1.0
        for i in range(3):
            s.rest_mag_sum[i] += mag[i]
    s.rest_block_t += dt
    # half a sample short of 2 τ: a mark falls on the same sample whatever the rounding of the
    # intervals (a sum of ten 0.01 s is 0.0999…)
    if s.rest_block_t >= 2.0 * p.rest_filter_tau_s - 0.5 * dt:
        s.rest_block_t = 0.0
        for j in range(5):
            s.rest_mark[1, j] = s.rest_mark[0, j]
        s.rest_mark[0, 0] = s.rest_n
        s.rest_mark[0, 1] = s.rest_t
        for i in range(3):
            s.rest_mark[0, 2 + i] = s.rest_gyr_sum[i]


@kernel(inline=True)
def _at_rest(s, p, gyr, acc, dt):
    """Still at rest: the low-passed gyro and accel both within a tolerance of their means so
    far, and the gyro below the largest plausible bias (a steady rotation is not a rest). The
    low-pass keeps a noisy sensor's single samples from ending the rest: at 1 kHz an ADIS16405's
    gyro noise alone leaves the tolerance every twentieth sample."""
    a = lowpass_alpha(dt, p.rest_filter_tau_s)
    g, f = s.rest_gyr_lp, s.rest_acc_lp
    n = s.rest_n
    g2 = 0.0
    dg = 0.0
    da = 0.0
    for i in range(3):
        g[i] += a * (gyr[i] - g[i])
        f[i] += a * (acc[i] - f[i])
        g2 += g[i] * g[i]
        e = g[i] - s.rest_gyr_sum[i] / n
        dg += e * e
        e = f[i] - s.rest_acc_sum[i] / n
        da += e * e
    if s.rest_t < 2.0 * p.rest_filter_tau_s - 0.5 * dt:
        # the first samples' mean is as noisy as they are: no tolerance test before the
        # low-pass has settled
        return g2 <= p.rest_gyr_max_rad_s ** 2
    return (g2 <= p.rest_gyr_max_rad_s ** 2 and dg <= p.rest_gyr_tol_rad_s ** 2
            and da <= p.rest_acc_tol_m_s2 ** 2)


@kernel(inline=True)
def _rest_means(s, w):
    """Mean accel and mag of the rest into ``w.acc_mean``, ``w.mag_mean``; True if any mag."""
    n = s.rest_n
    nm = max(s.rest_mag_n, 1.0)
    for i in range(3):
        w.acc_mean[i] = s.rest_acc_sum[i] / n
        w.mag_mean[i] = s.rest_mag_sum[i] / nm
    return s.rest_mag_n > 0.0


@kernel(inline=True)
def _rest_attitude(s, w):
    """The attitude during the rest: the given q0, else TRIAD of the means so far."""
    has_mag = _rest_means(s, w)
    if s.has_q0:
        copy_into(s.q, s.q0)
    else:
        triad(w.acc_mean, w.mag_mean, has_mag, s.q, w.rows)
    return has_mag


@kernel(inline=True)
def _rest_finish(s, p, w, use_bias):
    """End the initial rest: take the gyro bias if the rest was long enough; leave the attitude
    seen at rest in ``w.q_init`` and the means in ``w`` for the variant's init. The bias is the
    mean up to the older mark, 2–4 low-pass time constants back: the low-pass sees a motion
    late, and the samples of its start would be taken for bias."""
    m = s.rest_mark
    if use_bias and m[1, 1] >= p.rest_min_s:
        for i in range(3):
            s.bias[i] = m[1, 2 + i] / m[1, 0]
        s.rest_bias_t = m[1, 1]
    has_mag = _rest_attitude(s, w)
    copy_into(w.q_init, s.q)
    s.phase = PHASE_RUNNING
    return has_mag


@kernel(shared=True)
def start(s, p, w, gyr, acc, mag, mag_ok, dt):
    """Phases 0 and 1: the first valid sample, then the initial rest. Returns ``(flags, init,
    has_mag)``: flags -1 when the sample should go on to the filter, else the flags to report;
    ``init``: the variant's init is due now, from ``w.q_init``, ``w.acc_mean``, ``w.mag_mean``
    and ``has_mag``."""
    nomag = 0 if mag_ok else F_NO_MAG
    if s.phase == PHASE_UNINITIALISED:
        if acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2] == 0.0:
            return F_HELD | F_UNINITIALISED, False, False
        _rest_reset(s, gyr, acc)
        _rest_add(s, p, gyr, acc, mag, mag_ok, dt)
        g2 = gyr[0] * gyr[0] + gyr[1] * gyr[1] + gyr[2] * gyr[2]
        if p.gyro_bias_from_rest and g2 <= p.rest_gyr_max_rad_s ** 2:
            s.phase = PHASE_CALIBRATING
            _rest_attitude(s, w)
            return F_CALIBRATING | nomag, False, False
        # the attitude comes from this very sample: no gyro step over the interval before it
        return nomag, True, _rest_finish(s, p, w, False)
    if _at_rest(s, p, gyr, acc, dt) and s.rest_t < p.rest_max_s:
        _rest_add(s, p, gyr, acc, mag, mag_ok, dt)
        _rest_attitude(s, w)
        return F_CALIBRATING | nomag, False, False
    return -1, True, _rest_finish(s, p, w, True)


@kernel(shared=True)
def relocate(s, w, acc, mag, mag_ok):
    """After a time jump: the attitude from this sample alone (TRIAD) into ``s.q`` and
    ``w.q_init``, for the variant's init; the gyro bias is kept."""
    triad(acc, mag, mag_ok, w.q_init, w.rows)
    copy_into(s.q, w.q_init)
    s.time_jumps += 1


#: What the shared functions are compiled for, in order (a callee before its callers): name →
#: the argument types, from the driver's records (s, p, w) and their fields.
def _shared_signatures(s_t, p_t, w_t) -> list:
    from numba.core import types

    v3, q4, rows = w_t.typeof("gyr_in"), w_t.typeof("q_init"), w_t.typeof("rows")
    ring, ring_dt = s_t.typeof("delay_gyr"), s_t.typeof("delay_dt")
    i8, f8, b1 = types.int64, types.float64, types.boolean
    return [
        (triad, (v3, v3, b1, q4, rows)),
        (delay_push, (ring, ring_dt, i8, i8, v3, f8)),
        (delay_compensate, (ring, ring_dt, i8, i8, f8, v3, v3)),
        (start, (s_t, p_t, w_t, v3, v3, v3, b1, f8)),
        (relocate, (s_t, w_t, v3, v3, b1)),
    ]


def compile_shared(params_record: np.dtype, progress=None) -> None:
    """Compile (or load from the cache) the shared functions for the driver's own records, once
    per process, then close them to further compiles: a variant's call then takes them for its
    records by subtyping (jit.py). ``params_record``: the record of the CommonParams (a prefix
    of every variant's parameters). ``progress(waited)`` is called once the lock is held
    (``waited``: another process held it), or with None when this process has them already."""
    from numba import typeof

    from .layout import record

    if start.signatures:  # done in this process
        if progress is not None:
            progress(None)
        return
    s_t = typeof(np.zeros(1, record(DRIVER_STATE))[0])
    p_t = typeof(np.zeros(1, params_record)[0])
    w_t = typeof(np.zeros(1, record(DRIVER_WORK))[0])
    with compile_lock(start, "driver") as waited:
        if progress is not None:
            progress(waited)
        for fn, sig in _shared_signatures(s_t, p_t, w_t):
            fn.compile(sig)
    start.disable_compile()
    relocate.disable_compile()


def shared_cached(params_record: np.dtype) -> bool | None:
    """Whether the disk cache holds the shared functions (None: cannot tell)."""
    from numba import typeof

    from .layout import record

    s_t = typeof(np.zeros(1, record(DRIVER_STATE))[0])
    p_t = typeof(np.zeros(1, params_record)[0])
    w_t = typeof(np.zeros(1, record(DRIVER_WORK))[0])
    found = [is_cached(fn, sig) for fn, sig in _shared_signatures(s_t, p_t, w_t)]
    return None if None in found else all(found)


def make_driver(core_init, core_update, name: str):
    """The compiled entry points ``(update, run)`` of a variant from its two functions.

    ``update(buf, gyr, acc, mag, use_mag, dt, enu, out_q, out_euler) -> flags``: one sample,
    then ``out_q`` = its quaternion (ENU when ``enu``) and ``out_euler`` = its Euler angles; -1
    (nothing done) if an input has not 3 entries. ``run(buf, gyr, acc, mag, use_mag, dts, out_q,
    out_flags)``: N samples. ``buf`` is the variant's one-record buffer.
    """

    @kernel(inline=True)
    def step(s, p, w, use_mag, dt):
        """One sample, from ``w.gyr_in``, ``w.acc_in``, ``w.mag_in`` (copied there by the
        entry points, so that no array view is made per sample)."""
        gyr, acc, mag = w.gyr_in, w.acc_in, w.mag_in
        # one finiteness test for six values: any NaN or ±inf makes the sum non-finite
        t = gyr[0] + gyr[1] + gyr[2] + acc[0] + acc[1] + acc[2]
        if not (math.isfinite(t) and math.isfinite(dt) and dt > 0.0):
            return F_HELD | (F_UNINITIALISED if s.phase == PHASE_UNINITIALISED else 0)
        mag_ok = (
            use_mag
            and math.isfinite(mag[0] + mag[1] + mag[2])
            and mag[0] * mag[0] + mag[1] * mag[1] + mag[2] * mag[2] > 0.0
        )
        gc = w.gyr_c
        for i in range(3):
            gc[i] = gyr[i] - s.bias[i]
        m = w.mag_c
        if p.mag_delay_s > 0.0:
            s.delay_head, s.delay_count = delay_push(s.delay_gyr, s.delay_dt, s.delay_head,
                                                     s.delay_count, gc, dt)
        if mag_ok and p.mag_delay_s > 0.0:
            delay_compensate(s.delay_gyr, s.delay_dt, s.delay_head, s.delay_count,
                             p.mag_delay_s, mag, m)
        else:
            m[0], m[1], m[2] = mag[0], mag[1], mag[2]
        jump = dt > p.max_dt_s
        if s.phase != PHASE_RUNNING:
            # a jump during the rest adds no time to it; the first sample has no interval
            jumped = jump and s.phase == PHASE_CALIBRATING
            f, init, has_mag = start(s, p, w, gyr, acc, m, mag_ok, 0.0 if jumped else dt)
            if init:
                core_init(s, p, w, w.q_init, w.acc_mean, w.mag_mean, has_mag)
            if f >= 0:
                return f | (F_TIME_JUMP if jumped else 0)
            if not jumped:
                for i in range(3):  # the rest has just set the bias
                    gc[i] = gyr[i] - s.bias[i]
        if jump:  # after the rest, or the rest ended with it: attitude from this sample
            relocate(s, w, acc, m, mag_ok)
            core_init(s, p, w, w.q_init, acc, m, mag_ok)
            return F_TIME_JUMP | (0 if mag_ok else F_NO_MAG)
        return core_update(s, p, w, gc, acc, m, mag_ok, dt)

    @kernel(entry=name)
    def update(buf, gyr, acc, mag, use_mag, dt, enu, out_q, out_euler):
        if gyr.shape[0] != 3 or acc.shape[0] != 3 or mag.shape[0] != 3:
            return -1
        b = buf[0]
        w = b.w
        for i in range(3):
            w.gyr_in[i] = gyr[i]
            w.acc_in[i] = acc[i]
            w.mag_in[i] = mag[i]
        f = step(b.s, b.p, w, use_mag, dt)
        b.s.flags = f
        output(b.s.q, enu, out_q, out_euler)
        return f

    @kernel(entry=name)
    def run(buf, gyr, acc, mag, use_mag, dts, out_q, out_flags):
        b = buf[0]
        s, p, w = b.s, b.p, b.w
        gi, ai, mi = w.gyr_in, w.acc_in, w.mag_in
        q = s.q
        f = s.flags
        for k in range(gyr.shape[0]):
            for i in range(3):
                gi[i] = gyr[k, i]
                ai[i] = acc[k, i]
                mi[i] = mag[k, i]
            f = step(s, p, w, use_mag, dts[k])
            out_flags[k] = f
            out_q[k, 0] = q[0]
            out_q[k, 1] = q[1]
            out_q[k, 2] = q[2]
            out_q[k, 3] = q[3]
        s.flags = f

    return update, run
