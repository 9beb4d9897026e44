"""Motion beyond the turntable for the simulator: hand-held, walking, vehicle (and the
turntable's own scenarios), with external accelerations of a given spectrum, magnetic
disturbances and shocks — every one drawn from a seed.

A :class:`Motion` gives the sensor body's attitude ``quat(t)`` (body→NED), its kinematic
acceleration ``accel_ned(t)`` (m/s², NED) and a body-frame specific force of its own
(``accel_body(t)``, the taps), callable at any times. :func:`simulate_motion` samples it:

- the gyro reads the *mean* body rate over each sample's interval, ``rotvec(q_{k−1}* ⊗ q_k)/dt``
  (an ideal integrating sensor: a filter integrating the error-free gyro reproduces the
  attitude exactly, so every error a filter shows comes from the error model or its own
  approximations, not from the truth's integration);
- the accelerometer the mean specific force ``Rᵀ(a − g) + f_body`` over the interval (substeps
  every 0.5 ms or finer);
- the magnetometer the field at ``t − delay`` (the error model's magnetometer lag);
- then the error model (:func:`.sim.apply_errors`).

Time warping makes rests: the motion runs on ``τ(t)``, whose rate ``w = τ'`` is 0 during the
initial rest and the breaks and ramps smoothly (over 1 s) to 1 — the attitude holds still
while τ stands, and the accelerations are scaled by ``w``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from triax.conventions import (
    GRAVITY_M_S2,
    euler_to_quat,
    quat_conj,
    quat_from_rotvec,
    quat_multiply,
    quat_rotate,
    quat_to_euler,
)

from .encoders import rad_to_counts, table_quat, wrap_counts
from .sim import (
    DEFAULT_LEVER_ARM_M,
    SCENARIOS,
    ErrorModel,
    SimResult,
    _body_rate,
    apply_errors,
    draw_mag_delay,
)

G_NED = np.array([0.0, 0.0, GRAVITY_M_S2])
#: the motion profiles :func:`make_motion` draws (the sim suite's families)
PROFILES = ("handheld", "walking", "vehicle", "turntable")
#: magnetic disturbances: none, a magnet fixed in the room the body moves near (earth frame),
#: one attached to the body (body frame), the field turned about the vertical with its norm
#: and dip unchanged (BROAD's stationary-magnet trials do that)
MAG_DISTURBANCES = ("none", "room_magnet", "attached_magnet", "turned_field")
RAMP_S = 1.0
#: turntable scenarios the suite draws from (not the static ones)
TURNTABLE = ("TN2-X", "TN2-Y", "TN2-Z", "TN2-XYZ", "TN2-AX", "TN2-AY", "TN2-AZ", "TN2-AXYZ")


# ---------------------------------------------------------------------------------------------
# random signals and time warping


class Band:
    """A random signal of RMS ``rms`` (each of ``dims`` components) with its power spread over
    ``[f_lo, f_hi]`` Hz, uniform in log-frequency: a sum of ``n`` sinusoids of random frequency
    and phase (smooth, callable at any time)."""

    def __init__(self, rng, rms: float, f_lo: float, f_hi: float, n: int = 10, dims: int = 1):
        self.f = np.exp(rng.uniform(np.log(f_lo), np.log(max(f_hi, f_lo * 1.0001)),
                                    size=(dims, n)))
        self.ph = rng.uniform(0.0, 2 * np.pi, size=(dims, n))
        self.amp = rms * np.sqrt(2.0 / n)
        self.dims = dims
        self.desc = f"RMS {rms:.3g} over {f_lo:g}–{f_hi:g} Hz"

    def __call__(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = np.empty(t.shape + (self.dims,))
        for d in range(self.dims):
            out[..., d] = self.amp * np.sin(
                2 * np.pi * t[..., None] * self.f[d] + self.ph[d]).sum(axis=-1)
        return out if self.dims > 1 else out[..., 0]


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _smoothstep_integral(u):
    """∫₀ᵘ smoothstep."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 - 0.5 * u ** 4


@dataclass(frozen=True)
class Warp:
    """``τ(t)``: stands still outside the moving intervals ``[a, b]``, runs at rate 1 inside
    them, with smooth ramps of ``RAMP_S`` at both ends."""

    moving: tuple[tuple[float, float], ...]

    def rate(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        w = np.zeros_like(t)
        for a, b in self.moving:
            w += np.minimum(_smoothstep((t - a) / RAMP_S), _smoothstep((b - t) / RAMP_S))
        return w

    def __call__(self, t) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        tau = np.zeros_like(t)
        r = RAMP_S
        for a, b in self.moving:
            up = r * _smoothstep_integral((t - a) / r)
            flat = np.clip(t - (a + r), 0.0, max(b - a - 2 * r, 0.0))
            down = r * (0.5 - _smoothstep_integral(1.0 - (t - (b - r)) / r))
            tau += up + flat + np.where(t > b - r, down, 0.0)
        return tau


def _warp(rng, duration_s: float, rest_s: float, breaks: int) -> Warp:
    """Moving from ``rest_s`` to 2 s before the end, with ``breaks`` rests of 5–10 s."""
    end = duration_s - 2.0
    if breaks == 0:
        return Warp(((rest_s, end),))
    lengths = rng.uniform(5.0, 10.0, size=breaks)
    span = end - rest_s
    starts = np.sort(rng.uniform(0.15, 0.85, size=breaks)) * span + rest_s
    moving, a = [], rest_s
    for s0, ln in zip(starts, lengths, strict=True):
        if s0 - a > 2 * RAMP_S + 1.0:
            moving.append((a, float(s0)))
            a = float(s0 + ln)
    if end - a > 2 * RAMP_S + 1.0:
        moving.append((a, end))
    return Warp(tuple(moving))


# ---------------------------------------------------------------------------------------------
# the motion


@dataclass
class Motion:
    profile: str
    description: str
    quat: Callable[[np.ndarray], np.ndarray]  #: (N, 4) body→NED
    accel_ned: Callable[[np.ndarray], np.ndarray]  #: (N, 3) kinematic acceleration, m/s²
    moving: Callable[[np.ndarray], np.ndarray]  #: (N,) bool: the body is moving
    accel_body: Callable[[np.ndarray], np.ndarray] | None = None  #: extra specific force
    lever_arm_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))


def _stack(*cols):
    return np.stack(cols, axis=-1)


def handheld(rng, duration_s: float, rest_s: float) -> Motion:
    """A device turned in the hand: rotations of a random vigour (slow to fast), translations
    with accelerations of a given RMS and band, with or without breaks."""
    v = rng.uniform(0.15, 1.0)
    breaks = int(rng.integers(0, 4)) if rng.uniform() < 0.5 else 0
    warp = _warp(rng, duration_s, rest_s, breaks)
    f_hi = 0.3 + 1.5 * v
    roll = Band(rng, np.deg2rad(35 * v), 0.03, f_hi)
    pitch = Band(rng, np.deg2rad(25 * v), 0.03, f_hi)
    yaw = Band(rng, np.deg2rad(80 * v), 0.01, 0.2 + 0.5 * v)
    e0 = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-np.pi, np.pi)])
    acc_rms = 0.3 + 2.2 * v
    acc = Band(rng, acc_rms, 0.2, 3.0, dims=3)
    lim = np.deg2rad(70.0)

    def quat(t):
        tau = warp(t)
        p = lim * np.tanh((e0[1] + pitch(tau)) / lim)
        return euler_to_quat(_stack(e0[0] + roll(tau), p, e0[2] + yaw(tau)))

    def accel_ned(t):
        a = acc(warp(t)) * warp.rate(t)[..., None]
        a[..., 2] *= 0.6
        return a

    return Motion("handheld", f"hand-held, vigour {v:.2f} (rotations up to ≈ "
                  f"{2 * np.pi * f_hi * 35 * v * 1.4:.0f}°/s), {breaks} breaks; translation "
                  f"accelerations {acc.desc} m/s²", quat, accel_ned,
                  lambda t: warp.rate(t) > 0)


def walking(rng, duration_s: float, rest_s: float) -> Motion:
    """A device carried in the hand while walking: step accelerations at the cadence (vertical,
    forward, lateral at half of it), sway, turns of 45–180°, breaks standing still."""
    f = rng.uniform(1.6, 2.2)
    av, af, al = rng.uniform(1.5, 3.0), rng.uniform(0.7, 1.5), rng.uniform(0.3, 0.8)
    ph = rng.uniform(0, 2 * np.pi, size=4)
    breaks = int(rng.integers(1, 4)) if rng.uniform() < 0.5 else 0
    warp = _warp(rng, duration_s, rest_s, breaks)
    n_turns = max(1, int(duration_s / 10))
    centres = np.sort(rng.uniform(3.0, duration_s, size=n_turns))
    widths = rng.uniform(1.0, 3.0, size=n_turns)
    turns = rng.choice([-1, 1], size=n_turns) * np.deg2rad(rng.uniform(45, 180, size=n_turns))
    hand = Band(rng, np.deg2rad(5.0), 0.05, 0.5, dims=3)
    e0 = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.7, 0.15), rng.uniform(-np.pi, np.pi)])
    sway = np.deg2rad(3.0)

    def heading(tau):
        h = np.full_like(tau, e0[2])
        for c, w_, a in zip(centres, widths, turns, strict=True):
            h = h + a * _smoothstep((tau - c) / w_ + 0.5)
        return h

    def quat(t):
        tau = warp(t)
        hnd = hand(tau)
        w = 2 * np.pi * f * tau
        return euler_to_quat(_stack(e0[0] + sway * np.sin(0.5 * w + ph[0]) + hnd[..., 0],
                                    e0[1] + sway * np.sin(w + ph[1]) + hnd[..., 1],
                                    heading(tau) + 1.5 * sway * np.sin(0.5 * w) + hnd[..., 2]))

    def accel_ned(t):
        tau = warp(t)
        w = 2 * np.pi * f * tau
        h = heading(tau)
        fwd = af * np.sin(w + ph[2])
        lat = al * np.sin(0.5 * w + ph[3])
        up = av * (np.sin(w) + 0.3 * np.sin(2 * w + ph[0]))
        a = _stack(fwd * np.cos(h) - lat * np.sin(h), fwd * np.sin(h) + lat * np.cos(h), -up)
        return a * warp.rate(t)[..., None]

    return Motion("walking", f"walking at {f:.2f} steps/s (vertical ±{av:.1f}, forward "
                  f"±{af:.1f}, lateral ±{al:.1f} m/s²), {n_turns} turns, {breaks} breaks",
                  quat, accel_ned, lambda t: warp.rate(t) > 0)


def _vehicle_profile(rng, duration_s: float, rest_s: float, hz: float = 100.0):
    """Speed and yaw rate on a grid: accelerate, cruise (with turns), brake, stop, repeat."""
    n = int(duration_s * hz) + 1
    a_long = np.zeros(n)
    r = np.zeros(n)
    k = int(rest_s * hz)
    v = 0.0
    while k < n - int(2 * hz):
        seg = []
        seg.append((rng.uniform(3.0, 8.0), rng.uniform(0.8, 2.5), 0.0))  # accelerate
        cruise = rng.uniform(4.0, 12.0)
        turn = rng.uniform(2.0, min(6.0, cruise))
        rate = rng.choice([-1, 1]) * np.deg2rad(rng.uniform(5.0, 20.0))
        pre = rng.uniform(0.0, cruise - turn)
        seg += [(pre, 0.0, 0.0), (turn, 0.0, rate), (cruise - turn - pre, 0.0, 0.0)]
        seg.append((None, -rng.uniform(1.5, 4.0), 0.0))  # brake to a stop
        seg.append((rng.uniform(2.0, 5.0), 0.0, 0.0))  # stopped
        for length, acc, yr in seg:
            if length is None:  # until stopped
                length = v / -acc
            m = min(int(length * hz), n - k)
            a_long[k:k + m] = acc
            r[k:k + m] = yr
            v = max(v + acc * m / hz, 0.0)
            k += m
            if k >= n:
                break
    # smooth the steps (0.5 s): jerk-limited, as a driver's
    ker = np.ones(int(0.5 * hz)) / int(0.5 * hz)
    a_long = np.convolve(a_long, ker, mode="same")
    r = np.convolve(r, ker, mode="same")
    speed = np.maximum(np.cumsum(a_long) / hz, 0.0)
    a_long = np.where(speed > 0, a_long, np.maximum(a_long, 0.0))
    # turns only while moving, and gently enough that the lateral acceleration stays below
    # 4 m/s² (ordinary driving)
    r = np.where(speed > 2.0, np.clip(r, -4.0 / np.maximum(speed, 1.0),
                                      4.0 / np.maximum(speed, 1.0)), 0.0)
    yaw = np.cumsum(r) / hz
    return np.arange(n) / hz, a_long, speed, r, yaw


def vehicle(rng, duration_s: float, rest_s: float) -> Motion:
    """A device in a car: sustained accelerations and braking (1–4 m/s² for seconds), turns
    (centripetal ``v·ψ̇``), pitch and roll of the suspension, road slope, engine and road
    vibration; mounted at a random heading and a small tilt."""
    from scipy.interpolate import CubicSpline, PchipInterpolator

    tg, a_long, speed, r, yaw = _vehicle_profile(rng, duration_s, rest_s)
    sp = {k: CubicSpline(tg, v) for k, v in
          (("a", a_long), ("v", speed), ("r", r), ("yaw", yaw))}
    # the distance driven (m), monotone: flat while the car stands
    sp["x"] = PchipInterpolator(tg, np.cumsum(speed) * (tg[1] - tg[0]))
    k_susp = np.deg2rad(rng.uniform(0.3, 1.0))  # rad per m/s²
    # the road's slope changes with the distance driven, not while the car stands: hills of
    # 330 m–2 km (0.005–0.03 Hz at 10 m/s)
    road = Band(rng, np.deg2rad(2.0), 0.005, 0.03)

    def slope(t):
        return road(sp["x"](t) / 10.0)

    rough = Band(rng, np.deg2rad(0.3), 0.5, 3.0, dims=2)
    vib_rms = rng.uniform(0.2, 1.0)
    vib = Band(rng, vib_rms, 8.0, 30.0, n=16, dims=3)
    bumps = Band(rng, 0.3, 1.0, 5.0)
    yaw0 = rng.uniform(-np.pi, np.pi)
    q_mount = euler_to_quat(np.array([rng.uniform(-0.17, 0.17), rng.uniform(-0.17, 0.17),
                                      rng.uniform(-np.pi, np.pi)]))
    moving = speed > 0

    def lateral(t):
        return sp["v"](t) * sp["r"](t)

    def quat(t):
        t = np.asarray(t, dtype=float)
        rr = rough(t) * (sp["v"](t) > 0.1)[..., None]
        qv = euler_to_quat(_stack(k_susp * lateral(t) + rr[..., 0],
                                  -k_susp * sp["a"](t) + slope(t) + rr[..., 1],
                                  yaw0 + sp["yaw"](t)))
        return quat_multiply(qv, np.broadcast_to(q_mount, qv.shape))

    def accel_ned(t):
        t = np.asarray(t, dtype=float)
        h = yaw0 + sp["yaw"](t)
        al, at = sp["a"](t), lateral(t)
        on = (sp["v"](t) > 0.1)[..., None]
        a = _stack(al * np.cos(h) - at * np.sin(h), al * np.sin(h) + at * np.cos(h),
                   np.zeros_like(h))
        a = a + on * vib(t)
        a[..., 2] += (sp["v"](t) > 0.1) * bumps(t)
        return a

    return Motion("vehicle", f"vehicle: up to {speed.max():.0f} m/s, accelerations "
                  f"{a_long.min():.1f}…{a_long.max():.1f} m/s², yaw rate up to "
                  f"{np.rad2deg(np.abs(r).max()):.0f}°/s, vibration {vib.desc} m/s²",
                  quat, accel_ned, lambda t: np.interp(t, tg, moving.astype(float)) > 0)


def turntable(rng, duration_s: float, rest_s: float) -> Motion:
    """One of the thesis's turntable tests (a random one), the IMU at the rig's lever arm."""
    name = TURNTABLE[int(rng.integers(len(TURNTABLE)))]
    scn = dataclasses.replace(SCENARIOS[name], rest_s=rest_s)
    r = DEFAULT_LEVER_ARM_M

    def quat(t):
        return table_quat(scn.angles(t))

    def accel_ned(t):
        t = np.asarray(t, dtype=float)
        w = _body_rate(scn, t)
        ha = 1e-4
        alpha = (_body_rate(scn, t + ha) - _body_rate(scn, t - ha)) / (2 * ha)
        return quat_rotate(quat(t), np.cross(alpha, r) + np.cross(w, np.cross(w, r)))

    return Motion("turntable", f"turntable {name}: {scn.description}", quat, accel_ned,
                  lambda t: np.asarray(t) >= rest_s, lever_arm_m=np.array(r))


MAKERS = {"handheld": handheld, "walking": walking, "vehicle": vehicle, "turntable": turntable}


def make_motion(profile: str, seed: int, duration_s: float, rest_s: float = 3.0) -> Motion:
    try:
        maker = MAKERS[profile]
    except KeyError:
        raise ValueError(f"unknown motion profile {profile!r}; known: {', '.join(MAKERS)}") \
            from None
    return maker(np.random.default_rng([seed, 0x40710]), duration_s, rest_s)


# ---------------------------------------------------------------------------------------------
# magnetic disturbances and shocks


@dataclass
class Disturbances:
    """What disturbs the sensor besides the motion: ``mag`` one of :data:`MAG_DISTURBANCES`
    over ``mag_window`` (s), of ``mag_strength`` (a fraction of the earth field, or the turn
    in degrees); ``taps`` the times of shocks, with their peak specific force (m/s²)."""

    mag: str = "none"
    mag_window: tuple[float, float] = (0.0, 0.0)
    mag_strength: float = 0.0
    mag_dir: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    taps: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    tap_peak: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    tap_dir: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    tap_axis: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))

    def mag_level(self, t) -> np.ndarray:
        a, b = self.mag_window
        if self.mag == "none" or b <= a:
            return np.zeros_like(np.asarray(t, dtype=float))
        return np.minimum(_smoothstep((t - a) / 2.0), _smoothstep((b - t) / 2.0))

    def describe(self) -> str:
        parts = []
        if self.mag == "turned_field":
            parts.append(f"field turned by {self.mag_strength:.0f}° about the vertical over "
                         f"{self.mag_window[0]:.0f}–{self.mag_window[1]:.0f} s")
        elif self.mag != "none":
            parts.append(f"{self.mag.replace('_', ' ')} of {self.mag_strength:.2f} × the earth "
                         f"field over {self.mag_window[0]:.0f}–{self.mag_window[1]:.0f} s")
        if len(self.taps):
            parts.append(f"{len(self.taps)} taps of up to {self.tap_peak.max() / 9.81:.0f} g")
        return "; ".join(parts) or "no disturbance"


def draw_disturbances(seed: int, duration_s: float, rest_s: float, mag: str | None = None,
                      taps: bool | None = None) -> Disturbances:
    """A recording's disturbances: the magnetic kind uniform over :data:`MAG_DISTURBANCES` (or
    ``mag``), taps with probability 1/4 (or ``taps``)."""
    rng = np.random.default_rng([seed, 0xD157])
    kind = mag if mag is not None else MAG_DISTURBANCES[int(rng.integers(len(MAG_DISTURBANCES)))]
    d = Disturbances(kind)
    span = duration_s - rest_s
    if kind != "none":
        length = min(rng.uniform(10.0, 30.0), 0.6 * span)
        a = rest_s + rng.uniform(0.1, 0.9) * (span - length)
        d.mag_window = (float(a), float(a + length))
        d.mag_strength = float(rng.uniform(5.0, 15.0) if kind == "turned_field"
                               else rng.uniform(0.2, 1.2))
        u = rng.normal(size=3)
        d.mag_dir = u / np.linalg.norm(u)
    if taps if taps is not None else rng.uniform() < 0.25:
        length = min(rng.uniform(8.0, 20.0), 0.6 * span)
        a = rest_s + rng.uniform(0.1, 0.9) * (span - length)
        times = a + np.cumsum(rng.uniform(0.3, 1.5, size=int(length / 0.3)))
        d.taps = times[times < a + length]
        m = len(d.taps)
        d.tap_peak = rng.uniform(3.0, 15.0, size=m) * GRAVITY_M_S2
        dirs = rng.normal(size=(m, 3)) * np.array([0.4, 0.4, 1.0])
        d.tap_dir = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        ax = rng.normal(size=(m, 3))
        d.tap_axis = ax / np.linalg.norm(ax, axis=1, keepdims=True) * np.deg2rad(
            rng.uniform(0.2, 1.0, size=(m, 1)))
    return d


_TAP_S = 0.005  # half-sine impulse length
_JOLT_S = 0.015  # σ of the angular jolt's envelope
_JOLT_HZ = 25.0


def _tap_force(d: Disturbances, t) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    out = np.zeros(t.shape + (3,))
    for tk, pk, u in zip(d.taps, d.tap_peak, d.tap_dir, strict=True):
        x = (t - tk) / _TAP_S
        on = (x >= 0) & (x <= 1)
        if on.any():
            out[on] += (pk * np.sin(np.pi * x[on]))[:, None] * u
    return out


def _tap_jolt(d: Disturbances, t, q):
    """The attitude shaken by each tap: a decaying 25 Hz rotation of 0.2–1°."""
    if not len(d.taps):
        return q
    t = np.asarray(t, dtype=float)
    rv = np.zeros(t.shape + (3,))
    for tk, ax in zip(d.taps, d.tap_axis, strict=True):
        x = t - tk
        near = np.abs(x) < 5 * _JOLT_S
        if near.any():
            g = np.exp(-(x[near] / _JOLT_S) ** 2) * np.sin(2 * np.pi * _JOLT_HZ * x[near])
            rv[near] += g[:, None] * ax
    return quat_multiply(q, quat_from_rotvec(rv))


def _field_ned(d: Disturbances, t, earth: np.ndarray) -> np.ndarray:
    lvl = d.mag_level(t)
    if d.mag == "room_magnet":
        return earth + lvl[..., None] * d.mag_strength * np.linalg.norm(earth) * d.mag_dir
    if d.mag == "turned_field":
        ang = np.deg2rad(d.mag_strength) * lvl * np.sign(d.mag_dir[0])
        c, s = np.cos(ang), np.sin(ang)
        return _stack(c * earth[0] - s * earth[1], s * earth[0] + c * earth[1],
                      np.full_like(ang, earth[2]))
    return np.broadcast_to(earth, np.shape(t) + (3,))


# ---------------------------------------------------------------------------------------------
# sampling


def earth_field(seed: int) -> np.ndarray:
    """The site's field (gauss, NED, magnetic north): dip 30–75°, 0.25–0.6 G."""
    rng = np.random.default_rng([seed, 0xF1E1D])
    dip, norm = np.deg2rad(rng.uniform(30.0, 75.0)), rng.uniform(0.25, 0.6)
    return norm * np.array([np.cos(dip), 0.0, np.sin(dip)])


def simulate_motion(profile: str, rate_hz: float, duration_s: float, seed: int, *,
                    errors: ErrorModel | None = None, rest_s: float = 3.0,
                    disturbances: Disturbances | None = None, encode: bool = False,
                    mag_delay_s: float | None = None) -> SimResult:
    """Sample a motion profile through the error model; reproducible from ``seed``.

    ``mag_delay_s`` None: drawn from the error model (:func:`.sim.draw_mag_delay`).
    ``encode``: also the ADIS16405 burst words and encoder counts (the live ``triax sim``);
    the encoders then carry the truth's Z-Y-X Euler angles."""
    if rate_hz <= 0 or duration_s <= rest_s + 5.0:
        raise ValueError("rate must be positive and the duration longer than the rest + 5 s")
    em = errors or ErrorModel()
    motion = make_motion(profile, seed, duration_s, rest_s)
    dist = disturbances or draw_disturbances(seed, duration_s, rest_s)
    delay = draw_mag_delay(em, seed) if mag_delay_s is None else float(mag_delay_s)
    rng = np.random.default_rng(seed)
    n = max(2, int(round(duration_s * rate_hz)))
    dt = 1.0 / rate_hz
    t_us = np.rint(np.arange(n) * 1e6 / rate_hz).astype(np.int64)
    t = t_us * 1e-6
    q_mount = quat_from_rotvec(rng.normal(0.0, np.deg2rad(em.misalignment_deg), 3))

    def q_sensor(tt):
        return quat_multiply(_tap_jolt(dist, tt, motion.quat(tt)),
                             np.broadcast_to(q_mount, np.shape(tt) + (4,)))

    q_true = q_sensor(t)
    q_prev = q_sensor(t - dt)
    dq = quat_multiply(quat_conj(q_prev), q_true)
    dq = np.where(dq[:, :1] < 0, -dq, dq)
    v = dq[:, 1:]
    sn = np.linalg.norm(v, axis=1, keepdims=True)
    ang = 2 * np.arctan2(sn, dq[:, :1])
    gyr_true = np.where(sn > 1e-15, ang / np.where(sn > 1e-15, sn, 1.0), 2.0) * v / dt
    # the mean specific force over each interval, on substeps of at most 0.5 ms
    m = max(1, int(np.ceil(dt / 0.0005)))
    acc_true = np.zeros((n, 3))
    for j in range(m):
        ts = t - dt + (j + 0.5) * dt / m
        qs = q_sensor(ts)
        f = quat_rotate(quat_conj(qs), motion.accel_ned(ts) - G_NED)
        if len(dist.taps):
            f = f + _tap_force(dist, ts)
        acc_true += f / m
    earth = earth_field(seed)
    td = t - delay
    field = _field_ned(dist, td, earth)
    mag_true = quat_rotate(quat_conj(q_sensor(td)), field)
    if dist.mag == "attached_magnet":
        mag_true = mag_true + (dist.mag_level(td)[:, None] * dist.mag_strength
                               * np.linalg.norm(earth) * dist.mag_dir)
    gyr, acc, mag, err = apply_errors(em, seed, t, rate_hz, gyr_true, acc_true, mag_true,
                                      rng=rng)
    q_true = np.where(q_true[:, :1] < 0, -q_true, q_true)
    q_body = motion.quat(t)
    angles = np.unwrap(quat_to_euler(q_body), axis=0)
    if encode:
        from .adis16405 import encode_bursts

        words = encode_bursts(gyr, acc, mag, err.temp_c, err.supply_v, 0.0)
    else:
        words = np.zeros((n, 0), dtype=np.uint16)
    counts = rad_to_counts(angles)
    moving = motion.moving(t)
    return SimResult(
        scenario=profile, rate_hz=float(rate_hz), seed=int(seed), t_s=t, t_us=t_us,
        angles_rad=angles, quat_table=q_body, quat_true_ned=q_true,
        euler_true_rad=quat_to_euler(q_true), gyr_true=gyr_true, acc_true=acc_true,
        mag_true=mag_true, gyr=gyr, acc=acc, mag=mag, temp_c=err.temp_c, supply_v=err.supply_v,
        words=words, encoder_counts=counts, encoder_counts_raw=wrap_counts(counts),
        q_mount=q_mount, lever_arm_m=motion.lever_arm_m, gyro_bias=err.gyro_bias,
        accel_bias=err.accel_bias, hard_iron=err.hard_iron, soft_iron=err.soft_iron,
        magnet_on=dist.mag_level(t) > 0,
        extra={"mag_delay_s": delay, "motion": motion.description,
               "disturbances": dist.describe(), "mag_disturbance": dist.mag,
               "taps": int(len(dist.taps)), "moving": moving, "gyro_matrix": err.gyro_matrix,
               "accel_matrix": err.accel_matrix},
    )
