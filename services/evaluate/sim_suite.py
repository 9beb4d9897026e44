"""The sim suite: N simulated recordings with their ground truth, a second development set
independent of BROAD (``triax evaluate --sim-suite N``, ``triax tune --sim-suite N``).

Recording *i* of a suite with seed *S* is fully determined by ``(S, i)``:

- its **error model** cycles through :data:`~triax.services.ingest.sim.ERROR_MODELS` (``i mod
  M``), its **motion profile** through :data:`~triax.services.ingest.sim_motion.PROFILES`
  (``(i div M) mod P``) and its **magnetic disturbance** through
  :data:`~triax.services.ingest.sim_motion.MAG_DISTURBANCES` (``(i div MP) mod D``), so every
  combination of the three comes round equally often (N = 64: each error model × profile
  once per disturbance kind);
- its rate is log-uniform in 100–1000 Hz, its length uniform in 60–120 s (3 s of rest first),
  taps with probability 1/4, and everything random inside the profile and the error model is
  drawn from the recording's own seed ``1000·S + i``.

Each becomes a :class:`~triax.datasets.Trial` like a BROAD trial: IMU arrays, the true
attitude as the body→ENU reference, the rate, ``movement`` (the samples after the initial rest
while the body moves: the breaks are not scored, as BROAD's movement mask leaves its breaks
out), groups (``errors:<model>``, ``motion:<profile>``, ``mag:<kind>``, ``taps``,
``rate:<band>``) and the profile as its family (``triax tune --folds family``).

Recordings are cached as ``.npz`` under ``$TRIAX_CACHE_DIR`` (default ``~/.cache/triax``)
``/sim-suite/<code hash>/``: the hash covers the simulator's source, so a change to it makes a
new suite rather than reading a stale one.
"""

from __future__ import annotations

import hashlib
import inspect
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from triax.conventions import ned_to_enu
from triax.datasets import Trial

RATE_RANGE_HZ = (100.0, 1000.0)
DURATION_RANGE_S = (60.0, 120.0)
REST_S = 3.0
TAP_PROBABILITY = 0.25
#: the rate bands of the per-group tables
RATE_BANDS = ((0.0, 200.0, "rate:100-200Hz"), (200.0, 500.0, "rate:200-500Hz"),
              (500.0, 1e9, "rate:500-1000Hz"))


@dataclass(frozen=True)
class Entry:
    """What recording ``index`` of a suite is."""

    index: int
    seed: int
    errors: str
    profile: str
    mag: str
    taps: bool
    rate_hz: float
    duration_s: float

    @property
    def name(self) -> str:
        return f"sim{self.index:03d}_{self.profile}_{self.errors}_{self.rate_hz:g}Hz"

    def groups(self) -> list[str]:
        g = ["all_trials", f"errors:{self.errors}", f"motion:{self.profile}", f"mag:{self.mag}"]
        if self.taps:
            g.append("taps")
        g.append(next(name for lo, hi, name in RATE_BANDS if lo < self.rate_hz <= hi))
        return g


def entries(n: int, seed: int = 0) -> list[Entry]:
    """The recordings of a suite of ``n`` with ``seed`` (see the module's docstring)."""
    from triax.services.ingest.sim import ERROR_MODELS
    from triax.services.ingest.sim_motion import MAG_DISTURBANCES, PROFILES

    if n < 1:
        raise ValueError(f"a sim suite needs at least one recording, got {n}")
    models, m, p = list(ERROR_MODELS), len(ERROR_MODELS), len(PROFILES)
    out = []
    for i in range(n):
        rs = 1000 * seed + i
        rng = np.random.default_rng([rs, 0x5017E])
        lo, hi = RATE_RANGE_HZ
        rate = float(round(np.exp(rng.uniform(np.log(lo), np.log(hi)))))
        out.append(Entry(
            index=i, seed=rs, errors=models[i % m], profile=PROFILES[(i // m) % p],
            mag=MAG_DISTURBANCES[(i // (m * p)) % len(MAG_DISTURBANCES)],
            taps=bool(rng.uniform() < TAP_PROBABILITY), rate_hz=rate,
            duration_s=float(round(rng.uniform(*DURATION_RANGE_S), 1))))
    return out


#: each platform's external acceleration as the claim takes it (``budget_ext_acc_g`` in g per
#: body axis, ``budget_ext_acc_hz``): the zero-DC model of a velocity that returns to rest,
#: read off the truth by its two moments — the medians per profile over suite seed 0 of
#: ``triax evaluate --sim-suite 64 --motion`` (services/evaluate/motion.py), what a user would
#: measure on a recording of their platform. A vehicle's return is slow (0.06 Hz: phases of
#: seconds of accelerating and braking), so this covers its sustained acceleration too
PLATFORM_MOTION = {"handheld": (0.174, 0.275), "walking": (0.116, 1.603),
                   "vehicle": (0.114, 0.064), "turntable": (0.015, 0.097)}
#: the same platform stated for a claim without a_e states (ekf_dcm, whose accelerometer
#: variance is its model of the short accelerations): only what outlasts them, as a
#: first-order process (std per body axis in g, correlation time in s). Ordinary driving
#: accelerates and brakes at 1–4 m/s² and turns at up to 4 m/s², in phases of 2–8 s about
#: half the time (≈ 1 m/s² RMS per horizontal axis); a hand, a walker and a turntable have none
PLATFORM_ACC = {"vehicle": (0.1, 4.0)}
#: the budget fields a claim with the zero-DC model does not take besides it (it is the
#: platform's whole acceleration)
FIRST_ORDER = ("budget_platform_acc_g", "budget_platform_acc_tau_s")


def datasheet_budget(errors: str, duration_s: float, profile: str) -> dict[str, float]:
    """The DCM cascades' error budget (``budget_*``, services/estimate/error_budget.py) for a
    recording of ``duration_s`` from the chip of error model ``errors`` on the platform of motion
    ``profile``, as their datasheets would give it — what a user would set, not a fit. Each a
    root sum of squares of that model's terms:

    - gyro bias: the bias instability, the random walk's RMS over the recording (``rw·√(T/2)``)
      and the temperature coefficient times the mean warming (the rest calibration takes the
      initial bias);
    - gyro scale: the scale-factor error and the axis misalignment, twice (the two other axes'
      rates, taken as large as the axis's own);
    - accelerometer bias: its bias, random walk and temperature terms, and scale and axis
      errors on 1 g;
    - magnetometer: the hard-iron residual over the horizontal field and the soft-iron error on
      the whole field over the horizontal one (the heading error each makes); its delay;
    - the noise: the gyro's and the accelerometer's densities (not the magnetometer's: its
      tuned variance is the claim's only model of the field's disturbances, as ekf_dcm's
      accelerometer variance is of the external acceleration; docs/accuracy.md);
    - the motion: no white angular acceleration (``budget_ang_acc_psd`` 0), as for any rigid
      body: the simulator's motions, taps' jolts too, have a continuous angular velocity; the
      platform's external acceleration, :data:`PLATFORM_MOTION`, in place of the a_e states'
      own first-order model (``ekf_dcm_ext``), or for a claim without such states
      (``ekf_dcm``) its sustained part, :data:`PLATFORM_ACC` (:func:`for_variant`).
    """
    from triax.services.ingest.sim import _INC, ERROR_MODELS
    from triax.services.ingest.sim import _TOT as _TOT_GAUSS

    em = ERROR_MODELS[errors]
    T = duration_s
    warm = em.temp_rise_c * (1.0 - em.temp_tau_s / T * (1.0 - math.exp(-T / em.temp_tau_s)))
    gb = math.hypot(em.gyro_bias_instability_dps, em.gyro_bias_rw_dps_rts * math.sqrt(T / 2),
                    em.gyro_temp_dps_c * warm)
    axis_g, axis_a = 2 * (em.gyro_axis_mrad * 1e-3) ** 2, 2 * (em.accel_axis_mrad * 1e-3) ** 2
    ab = math.sqrt((em.accel_bias_mg ** 2 + em.accel_bias_rw_mg_rts ** 2 * T / 2
                    + (em.accel_temp_mg_c * warm) ** 2) * 1e-6
                   + em.accel_scale_sigma ** 2 + axis_a)
    return {
        "budget_gyro_bias_rad_s": math.radians(gb),
        "budget_gyro_scale": math.sqrt(em.gyro_scale_sigma ** 2 + axis_g),
        "budget_acc_bias_g": ab,
        "budget_mag_err": math.hypot(em.hard_iron_sigma_gauss / (_TOT_GAUSS * math.cos(_INC)),
                                     em.soft_iron_sigma / math.cos(_INC)),
        "budget_mag_delay_s": em.mag_delay_s,
        "budget_gyro_noise_rad_s_rthz": math.radians(em.gyro_noise_dps_rthz),
        "budget_acc_noise_g_rthz": 1e-3 * em.accel_noise_mg_rthz,
        "budget_ang_acc_psd": 0.0,
        "budget_platform_acc_g": PLATFORM_ACC.get(profile, (0.0, 4.0))[0],
        "budget_platform_acc_tau_s": PLATFORM_ACC.get(profile, (0.0, 4.0))[1],
        "budget_ext_acc_g": PLATFORM_MOTION[profile][0],
        "budget_ext_acc_hz": PLATFORM_MOTION[profile][1],
    }


def for_variant(budget: dict[str, float], fields) -> dict[str, float]:
    """The budget a variant with the budget ``fields`` takes: its own fields, and the
    first-order platform term only where the zero-DC model is not one of them."""
    zero_dc = "budget_ext_acc_g" in fields
    return {k: v for k, v in budget.items()
            if k in fields and not (zero_dc and k in FIRST_ORDER)}


def simulate_entry(e: Entry):
    """The :class:`~triax.services.ingest.sim.SimResult` of one entry."""
    from triax.services.ingest.sim import ERROR_MODELS
    from triax.services.ingest.sim_motion import draw_disturbances, simulate_motion

    dist = draw_disturbances(e.seed, e.duration_s, REST_S, mag=e.mag, taps=e.taps)
    return simulate_motion(e.profile, e.rate_hz, e.duration_s, e.seed,
                           errors=ERROR_MODELS[e.errors], rest_s=REST_S, disturbances=dist)


def code_hash() -> str:
    """A hash of the simulator's source: the cache's key."""
    from triax.services.ingest import sim, sim_motion

    h = hashlib.sha256()
    for mod in (sim, sim_motion):
        h.update(inspect.getsource(mod).encode())
    h.update(inspect.getsource(entries).encode() + inspect.getsource(simulate_entry).encode())
    return h.hexdigest()[:12]


def cache_dir() -> Path:
    base = os.environ.get("TRIAX_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "triax")
    return Path(base) / "sim-suite" / code_hash()


#: arrays kept per recording: the trial's, and the truth the consistency checks need
_KEEP = ("gyr", "acc", "mag", "gyr_true", "acc_true", "quat_true_ned", "gyro_bias",
         "accel_bias", "magnet_on")


def _record(e: Entry, path: Path) -> dict:
    r = simulate_entry(e)
    arrays = {k: getattr(r, k) for k in _KEEP}
    arrays["moving"] = r.extra["moving"] & (r.t_s >= REST_S)
    arrays["mag_delay_s"] = np.array(r.extra["mag_delay_s"])
    arrays["description"] = np.array(f"{r.extra['motion']}; {r.extra['disturbances']}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    # not compressed: sensor noise compresses by 12 %, at 60 × the time (a third of a suite's
    # first simulation)
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return arrays


def load_entry(e: Entry, directory: Path | None = None) -> dict:
    """The recording's arrays, from the cache or simulated (and cached)."""
    path = (directory or cache_dir()) / f"{e.name}-s{e.seed}.npz"
    if path.is_file():
        try:
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError):
            pass  # a damaged cache file: simulate again
    return _record(e, path)


@dataclass
class SimTrial:
    """A suite recording: its :class:`Trial` and its truth."""

    entry: Entry
    trial: Trial
    truth: dict


def to_trial(e: Entry, a: dict) -> Trial:
    return Trial(
        name=e.name, rate_hz=e.rate_hz,
        gyr=np.ascontiguousarray(a["gyr"]), acc=np.ascontiguousarray(a["acc"]),
        mag=np.ascontiguousarray(a["mag"]),
        quat_ref_enu=ned_to_enu(a["quat_true_ned"]), movement=a["moving"].astype(bool),
        groups=e.groups(), source=f"sim suite: {a['description']}", family=e.profile)


def load_suite_with_truth(n: int, seed: int = 0, directory: Path | None = None,
                          log=None) -> list[SimTrial]:
    out = []
    for e in entries(n, seed):
        a = load_entry(e, directory)
        out.append(SimTrial(e, to_trial(e, a), a))
        if log is not None:
            log(f"sim suite: {len(out)}/{n} {e.name}")
    return out


def load_suite(n: int, seed: int = 0, directory: Path | None = None, log=None) -> list[Trial]:
    """The suite's trials (simulated once, then read from the cache)."""
    return [s.trial for s in load_suite_with_truth(n, seed, directory, log)]
