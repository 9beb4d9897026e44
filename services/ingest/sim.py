"""The virtual rig: a 3-axis turntable carrying an ADIS16405-like IMU at a lever arm.

Pure: :func:`simulate` returns arrays (truth, sensor outputs, burst words, encoder counts);
:func:`encode_sample` turns sample *k* into wire bytes. The thin writer to a pty or TCP socket
is :mod:`.sim_writer`.

Turntable: table angles ``[x, y, z]`` (inner/roll, middle/pitch, outer/yaw) compose as
``q_table = qz(z) ⊗ qy(y) ⊗ qx(x)`` (body→NED; see :mod:`.encoders`). The IMU sits at
``lever_arm_m`` (table-body frame) from the axes' intersection, with a small seeded mounting
misalignment ``q_mount`` (sensor→table body), so the sensor's attitude is
``q_true = q_table ⊗ q_mount``.

Truth from the motion: angular rate ``ω`` (sensor axes); specific force
``f = α×r + ω×(ω×r) − Rᵀg`` (centripetal and tangential terms; g = [0, 0, 9.80665] NED);
magnetic field ``Rᵀ(m_earth + disturbance)``. Error model: white noise (ADIS16405 noise
densities), bias random walk, per-seed initial biases, magnetometer hard and soft iron,
quantisation (in the burst words). Encoders: the table angles quantised to 10000 counts/rev.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from triax.services.ingest.adis16405 import DEFAULT_SCALES, AdisScales, encode_bursts
from triax.services.ingest.encoders import rad_to_counts, table_quat, wrap_counts
from triax.services.ingest.protocol import encode_encoder_frame, encode_imu_frame

from triax.conventions import (
    GRAVITY_M_S2,
    quat_conj,
    quat_from_rotvec,
    quat_multiply,
    quat_rotate,
    quat_to_euler,
)

#: The simulated site's magnetic declination (east of true north): the filters' heading is
#: magnetic, the turntable's (the reference's) true — the evaluator adds this back.
SITE_DECLINATION_DEG = 3.0
#: Earth field (gauss, NED): 0.44 G total, inclination 60°, declination 3° — mid-latitude
#: (about central Europe); the ADIS16405 range is ±2.5 G.
_INC, _DEC, _TOT = np.deg2rad(60.0), np.deg2rad(SITE_DECLINATION_DEG), 0.44
EARTH_FIELD_GAUSS = _TOT * np.array([np.cos(_INC) * np.cos(_DEC), np.cos(_INC) * np.sin(_DEC),
                                     np.sin(_INC)])
#: TN2-M magnet (earth frame, gauss) and the part of the run it is present.
MAGNET_GAUSS = np.array([0.12, -0.18, 0.06])
MAGNET_WINDOW = (0.3, 0.6)
DEFAULT_LEVER_ARM_M = np.array([0.08, -0.05, 0.03])


@dataclass(frozen=True)
class _Sin:
    """``amp·sin(2π f t + phase)``."""

    amp_deg: float
    f_hz: float
    phase: float = 0.0

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.deg2rad(self.amp_deg) * np.sin(2 * np.pi * self.f_hz * t + self.phase)

    @property
    def peak_rate_dps(self) -> float:
        return 2 * np.pi * self.f_hz * self.amp_deg

    def describe(self) -> str:
        return f"±{self.amp_deg:g}° at {self.f_hz:g} Hz (≤ {self.peak_rate_dps:.0f}°/s)"


@dataclass(frozen=True)
class _Aggressive(_Sin):
    """Aggressive: a fast oscillation whose amplitude swells and fades (accelerating)."""

    f_mod: float = 0.05

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return (np.deg2rad(self.amp_deg) * 0.5 * (1 - np.cos(2 * np.pi * self.f_mod * t))
                * np.sin(2 * np.pi * self.f_hz * t))

    def describe(self) -> str:
        return (f"±{self.amp_deg:g}° at {self.f_hz:g} Hz, swelling and fading every "
                f"{1 / self.f_mod:.0f} s (≤ {self.peak_rate_dps:.0f}°/s)")


@dataclass(frozen=True)
class _Const:
    deg: float

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.full_like(t, np.deg2rad(self.deg), dtype=float)

    peak_rate_dps = 0.0

    def describe(self) -> str:
        return f"held at {self.deg:g}°"


@dataclass(frozen=True)
class _Ramp:
    rate_dps: float

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.deg2rad(self.rate_dps) * t

    @property
    def peak_rate_dps(self) -> float:
        return abs(self.rate_dps)

    def describe(self) -> str:
        return f"turning at {self.rate_dps:g}°/s"


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    x: _Sin | _Const | _Ramp
    y: _Sin | _Const | _Ramp
    z: _Sin | _Const | _Ramp
    magnet: bool = False
    #: the thesis's RMS errors of its improved EKF-DCM on this test (table 4.2: roll, pitch,
    #: yaw in degrees)
    thesis_rms_deg: tuple[float, float, float] | None = None
    #: the table holds still this long before the motion starts, as a real rig does after
    #: power-up (and as the filters' initial gyro-bias calibration expects)
    rest_s: float = 2.0

    def angles(self, t: np.ndarray) -> np.ndarray:
        t = np.maximum(np.asarray(t, dtype=float) - self.rest_s, 0.0)
        return np.stack([self.x(t), self.y(t), self.z(t)], axis=-1)

    def axes(self) -> list[str]:
        """Each table axis's motion that is not 0°, e.g. ``x ±60° at 0.1 Hz (≤ 38°/s)``."""
        moving = [(n, a) for n, a in zip("xyz", (self.x, self.y, self.z), strict=True)
                  if not isinstance(a, _Const) or a.deg]
        return [f"{n} {a.describe()}" for n, a in moving] or ["all axes held at 0°"]


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("TN2-S", "static, slightly tilted", _Const(1.0), _Const(-0.5), _Const(20.0),
             thesis_rms_deg=(0.09, 0.05, 0.21)),
    Scenario("TN2-X", "rotation about x (roll)", _Sin(60, 0.1), _Const(0), _Const(0),
             thesis_rms_deg=(0.87, 0.85, 0.49)),
    Scenario("TN2-Y", "rotation about y (pitch)", _Const(0), _Sin(45, 0.1), _Const(0),
             thesis_rms_deg=(0.69, 0.66, 0.24)),
    Scenario("TN2-Z", "continuous rotation about z (yaw)", _Const(0), _Const(0), _Ramp(30),
             thesis_rms_deg=(0.24, 0.47, 0.45)),
    Scenario("TN2-XYZ", "free rotation about all three axes", _Sin(40, 0.07),
             _Sin(30, 0.05, 1.0), _Sin(90, 0.03, 0.5), thesis_rms_deg=(0.68, 0.60, 0.42)),
    Scenario("TN2-AX", "aggressive accelerating rotation about x", _Aggressive(80, 0.5),
             _Const(0), _Const(0), thesis_rms_deg=(2.01, 0.52, 0.38)),
    Scenario("TN2-AY", "aggressive accelerating rotation about y", _Const(0),
             _Aggressive(60, 0.5), _Const(0), thesis_rms_deg=(0.68, 1.35, 0.28)),
    Scenario("TN2-AZ", "aggressive accelerating rotation about z", _Const(0), _Const(0),
             _Aggressive(100, 0.4), thesis_rms_deg=(0.38, 0.52, 1.00)),
    Scenario("TN2-AXYZ", "aggressive rotation about all three axes", _Aggressive(50, 0.5),
             _Aggressive(40, 0.4, f_mod=0.04), _Aggressive(80, 0.3, f_mod=0.03),
             thesis_rms_deg=(1.08, 1.18, 0.48)),
    Scenario("TN2-M", "static; a magnet disturbs the field for 30–60 % of the run",
             _Const(0), _Const(0), _Const(0), magnet=True, thesis_rms_deg=(0.26, 0.30, 1.86)),
)}


def scenario_table() -> str:
    """``triax sim --list``: each scenario, its motion per axis, and the thesis's result."""
    lines = ["Table axes x (inner, roll), y (middle, pitch), z (outer, yaw); the motion starts "
             "after 2 s at rest.", "The thesis names these tests and gives its results; the "
             "amplitudes and rates are this simulator's.", ""]
    for s in SCENARIOS.values():
        rms = "" if s.thesis_rms_deg is None else \
            "thesis (improved EKF-DCM, table 4.2): roll/pitch/yaw RMS " + \
            " / ".join(f"{v:.2f}" for v in s.thesis_rms_deg) + "°"
        lines += [f"{s.name}: {s.description}", *(f"    {a}" for a in s.axes())]
        if s.magnet:
            lines.append(f"    magnet {np.round(MAGNET_GAUSS, 2).tolist()} G (earth frame)")
        if rms:
            lines.append(f"    {rms}")
    return "\n".join(lines)


@dataclass(frozen=True)
class ErrorModel:
    """The sensor's errors: ADIS16405-like by default (datasheet orders of magnitude). Each
    field is a distribution parameter (a σ, or a nominal value); :func:`simulate` draws the
    recording's actual errors from it with the seed. The fields after ``supply_noise_v`` are 0
    by default, which leaves the turntable's recordings as they were; the presets of
    :data:`ERROR_MODELS` (the sim suite's) use them."""

    gyro_noise_dps_rthz: float = 0.05
    gyro_bias_dps: float = 0.2  # initial bias σ
    gyro_bias_rw_dps_rts: float = 0.002  # bias random walk, °/s/√s
    accel_noise_mg_rthz: float = 0.5
    accel_bias_mg: float = 5.0
    accel_bias_rw_mg_rts: float = 0.05
    mag_noise_mgauss: float = 1.25  # per sample
    hard_iron_gauss: tuple[float, float, float] = (0.025, 0.025, 0.01)  # thesis's offsets
    soft_iron_sigma: float = 0.02  # σ of the symmetric perturbation of I
    misalignment_deg: float = 0.5  # σ per axis of the mounting rotation (part of the truth)
    temp_noise_c: float = 0.05
    supply_noise_v: float = 0.002
    # --- used by the sim suite's error models (0 = absent) ---
    gyro_scale_sigma: float = 0.0  #: σ of each axis's scale-factor error (fraction)
    gyro_axis_mrad: float = 0.0  #: σ of each off-diagonal term of the gyro's axis matrix
    gyro_bias_instability_dps: float = 0.0  #: stationary σ of a Gauss–Markov bias (°/s)…
    gyro_bias_tau_s: float = 100.0  #: …and its correlation time (s)
    gyro_temp_dps_c: float = 0.0  #: σ of each axis's bias temperature coefficient (°/s/°C)
    accel_scale_sigma: float = 0.0  #: as gyro_scale_sigma, accelerometer
    accel_axis_mrad: float = 0.0  #: as gyro_axis_mrad, accelerometer
    accel_temp_mg_c: float = 0.0  #: σ of the accelerometer's bias temperature coefficient
    hard_iron_sigma_gauss: float = 0.0  #: σ of a random hard-iron residual, each axis (G)
    mag_delay_s: float = 0.0  #: the magnetometer lags the gyro by up to this (uniform draw)
    temp_rise_c: float = 3.0  #: the board warms by this (°C)…
    temp_tau_s: float = 600.0  #: …with this time constant (s)

    @classmethod
    def none(cls) -> ErrorModel:
        return cls(0, 0, 0, 0, 0, 0, 0, (0, 0, 0), 0, 0, 0, 0)


#: The sim suite's error models (``triax evaluate --sim-suite``, docs/evaluation.md): each a
#: distribution the recording's errors are drawn from.
ERROR_MODELS: dict[str, ErrorModel] = {
    # a factory-calibrated, temperature-compensated tactical-grade MEMS IMU (ADIS16405-like)
    "industrial": ErrorModel(
        gyro_bias_dps=0.2, gyro_bias_rw_dps_rts=0.0005, gyro_scale_sigma=0.001,
        gyro_axis_mrad=0.5, gyro_bias_instability_dps=0.007, accel_scale_sigma=0.001,
        accel_axis_mrad=0.5, hard_iron_gauss=(0, 0, 0), hard_iron_sigma_gauss=0.004,
        soft_iron_sigma=0.01, misalignment_deg=0.5, mag_delay_s=0.005, temp_rise_c=3.0),
    # a consumer 9-axis chip (MPU-9250/BMI-like) after a one-off magnetometer calibration
    "consumer": ErrorModel(
        gyro_noise_dps_rthz=0.01, gyro_bias_dps=1.0, gyro_bias_rw_dps_rts=0.001,
        gyro_scale_sigma=0.01, gyro_axis_mrad=8.0, gyro_bias_instability_dps=0.02,
        gyro_bias_tau_s=60.0, accel_noise_mg_rthz=0.3, accel_bias_mg=30.0,
        accel_bias_rw_mg_rts=0.05, accel_scale_sigma=0.01, accel_axis_mrad=8.0,
        mag_noise_mgauss=4.0, hard_iron_gauss=(0, 0, 0), hard_iron_sigma_gauss=0.012,
        soft_iron_sigma=0.03, misalignment_deg=1.0, mag_delay_s=0.02, temp_rise_c=3.0),
    # the consumer chip warming up during the recording: bias and scale drift with temperature
    "warming": ErrorModel(
        gyro_noise_dps_rthz=0.01, gyro_bias_dps=1.0, gyro_bias_rw_dps_rts=0.001,
        gyro_scale_sigma=0.01, gyro_axis_mrad=8.0, gyro_bias_instability_dps=0.02,
        gyro_bias_tau_s=60.0, gyro_temp_dps_c=0.01, accel_noise_mg_rthz=0.3,
        accel_bias_mg=30.0, accel_bias_rw_mg_rts=0.05, accel_scale_sigma=0.01,
        accel_axis_mrad=8.0, accel_temp_mg_c=0.5, mag_noise_mgauss=4.0,
        hard_iron_gauss=(0, 0, 0), hard_iron_sigma_gauss=0.012, soft_iron_sigma=0.03,
        misalignment_deg=1.0, mag_delay_s=0.02, temp_rise_c=20.0, temp_tau_s=150.0),
    # good inertial sensors, a poorly calibrated and lagging magnetometer (near steel, in a
    # housing): large hard/soft-iron residuals, up to 40 ms of delay
    "distorted_mag": ErrorModel(
        gyro_bias_rw_dps_rts=0.0005, gyro_scale_sigma=0.002, gyro_axis_mrad=1.0,
        gyro_bias_instability_dps=0.007, accel_scale_sigma=0.002, accel_axis_mrad=1.0,
        mag_noise_mgauss=3.0, hard_iron_gauss=(0, 0, 0), hard_iron_sigma_gauss=0.015,
        soft_iron_sigma=0.05, misalignment_deg=0.5, mag_delay_s=0.04, temp_rise_c=3.0),
}


@dataclass
class SensorErrors:
    """The errors one recording drew (for its truth record)."""

    gyro_bias: np.ndarray  # (N, 3) rad/s
    accel_bias: np.ndarray  # (N, 3) m/s²
    hard_iron: np.ndarray  # (3,)
    soft_iron: np.ndarray  # (3, 3)
    gyro_matrix: np.ndarray  # (3, 3): I + scale + axis terms
    accel_matrix: np.ndarray  # (3, 3)
    temp_c: np.ndarray  # (N,)
    supply_v: np.ndarray  # (N,)


def _axis_matrix(rng, scale_sigma: float, axis_mrad: float) -> np.ndarray:
    """``I + diag(scale) + off-diagonal axis errors`` (non-orthogonality and misalignment)."""
    m = np.eye(3)
    if scale_sigma:
        m += np.diag(rng.normal(size=3) * scale_sigma)
    if axis_mrad:
        off = rng.normal(size=(3, 3)) * axis_mrad * 1e-3
        np.fill_diagonal(off, 0.0)
        m += off
    return m


def _gauss_markov(rng, n: int, dt: float, sigma: float, tau: float) -> np.ndarray:
    """(n, 3) first-order Gauss–Markov process of stationary σ, started stationary."""
    a = np.exp(-dt / tau)
    w = rng.normal(size=(n, 3)) * sigma * np.sqrt(1.0 - a * a)
    w[0] = rng.normal(size=3) * sigma
    from scipy.signal import lfilter

    return lfilter([1.0], [1.0, -a], w, axis=0)


def apply_errors(em: ErrorModel, seed: int, t: np.ndarray, rate_hz: float, gyr_true, acc_true,
                 mag_true, rng=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, SensorErrors]:
    """The sensor outputs ``(gyr, acc, mag, errors)`` of the error-free values at times ``t``.

    ``rng`` draws the ADIS-like terms (noise, biases, random walks, soft iron) in a fixed order;
    the suite's terms (scale, axis, Gauss–Markov bias, temperature, random hard iron) come from
    a second stream of ``seed`` and only when non-zero, so the turntable's recordings are
    unchanged by them."""
    rng = np.random.default_rng(seed) if rng is None else rng
    rx = np.random.default_rng([seed, 0x5EED])
    n = len(t)
    dt = 1.0 / rate_hz
    sq = np.sqrt(rate_hz / 2.0)  # white-noise bandwidth = Nyquist
    gyro_bias = (np.deg2rad(em.gyro_bias_dps) * rng.normal(size=3)
                 + np.cumsum(rng.normal(size=(n, 3)), axis=0)
                 * np.deg2rad(em.gyro_bias_rw_dps_rts) * np.sqrt(dt))
    mg = 1e-3 * GRAVITY_M_S2
    accel_bias = (em.accel_bias_mg * mg * rng.normal(size=3)
                  + np.cumsum(rng.normal(size=(n, 3)), axis=0)
                  * em.accel_bias_rw_mg_rts * mg * np.sqrt(dt))
    temp_clean = 25.0 + em.temp_rise_c * (1 - np.exp(-t / em.temp_tau_s))
    if em.gyro_bias_instability_dps:
        gyro_bias = gyro_bias + _gauss_markov(rx, n, dt, np.deg2rad(
            em.gyro_bias_instability_dps), em.gyro_bias_tau_s)
    if em.gyro_temp_dps_c:
        tc = rx.normal(size=3) * np.deg2rad(em.gyro_temp_dps_c)
        gyro_bias = gyro_bias + (temp_clean - temp_clean[0])[:, None] * tc
    if em.accel_temp_mg_c:
        tc = rx.normal(size=3) * em.accel_temp_mg_c * mg
        accel_bias = accel_bias + (temp_clean - temp_clean[0])[:, None] * tc
    gm = _axis_matrix(rx, em.gyro_scale_sigma, em.gyro_axis_mrad)
    am = _axis_matrix(rx, em.accel_scale_sigma, em.accel_axis_mrad)
    gyr_t = gyr_true if np.array_equal(gm, np.eye(3)) else gyr_true @ gm.T
    acc_t = acc_true if np.array_equal(am, np.eye(3)) else acc_true @ am.T
    gyr = gyr_t + gyro_bias + rng.normal(size=(n, 3)) * np.deg2rad(em.gyro_noise_dps_rthz) * sq
    acc = acc_t + accel_bias + rng.normal(size=(n, 3)) * em.accel_noise_mg_rthz * mg * sq
    a = rng.normal(size=(3, 3)) * em.soft_iron_sigma
    soft = np.eye(3) + 0.5 * (a + a.T)
    hard = np.asarray(em.hard_iron_gauss, dtype=float)
    if em.hard_iron_sigma_gauss:
        hard = hard + rx.normal(size=3) * em.hard_iron_sigma_gauss
    mag = mag_true @ soft.T + hard + rng.normal(size=(n, 3)) * em.mag_noise_mgauss * 1e-3
    temp = temp_clean + rng.normal(size=n) * em.temp_noise_c
    supply = 5.0 + rng.normal(size=n) * em.supply_noise_v
    return gyr, acc, mag, SensorErrors(gyro_bias, accel_bias, hard, soft, gm, am, temp, supply)


def draw_mag_delay(em: ErrorModel, seed: int) -> float:
    """The recording's magnetometer delay: uniform in [0, em.mag_delay_s]."""
    if not em.mag_delay_s:
        return 0.0
    return float(np.random.default_rng([seed, 0xDE1A]).uniform(0.0, em.mag_delay_s))


@dataclass
class SimResult:
    scenario: str
    rate_hz: float
    seed: int
    t_s: np.ndarray  # (N,)
    t_us: np.ndarray  # (N,) device clock, integer µs
    angles_rad: np.ndarray  # (N, 3) table angles [x, y, z]
    quat_table: np.ndarray  # (N, 4) table body→NED
    quat_true_ned: np.ndarray  # (N, 4) sensor body→NED = q_table ⊗ q_mount
    euler_true_rad: np.ndarray  # (N, 3)
    gyr_true: np.ndarray  # (N, 3) rad/s, sensor axes
    acc_true: np.ndarray  # (N, 3) m/s², specific force, sensor axes
    mag_true: np.ndarray  # (N, 3) gauss, sensor axes (earth field + disturbance)
    gyr: np.ndarray  # sensor outputs before quantisation
    acc: np.ndarray
    mag: np.ndarray
    temp_c: np.ndarray
    supply_v: np.ndarray
    words: np.ndarray  # (N, 12) burst words
    encoder_counts: np.ndarray  # (N, 3) unwrapped counts
    encoder_counts_raw: np.ndarray  # (N, 3) 16-bit counters as sent
    q_mount: np.ndarray  # (4,)
    lever_arm_m: np.ndarray  # (3,)
    gyro_bias: np.ndarray  # (N, 3)
    accel_bias: np.ndarray  # (N, 3)
    hard_iron: np.ndarray  # (3,)
    soft_iron: np.ndarray  # (3, 3)
    magnet_on: np.ndarray  # (N,) bool
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t_s)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: v for k, v in self.__dict__.items() if isinstance(v, np.ndarray)}
        out["rate_hz"] = np.array(self.rate_hz)
        out["seed"] = np.array(self.seed)
        out["scenario"] = np.array(self.scenario)
        return out

    def save(self, path) -> None:
        np.savez_compressed(path, **self.arrays())


def _body_rate(scn: Scenario, t: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """Body angular rate of the table from the quaternion path: ω = rotvec(q(t−h)*⊗q(t+h))/2h."""
    q0 = table_quat(scn.angles(t - h))
    q1 = table_quat(scn.angles(t + h))
    dq = quat_multiply(quat_conj(q0), q1)
    dq = np.where(dq[..., :1] < 0, -dq, dq)
    v = dq[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = 2 * np.arctan2(s, dq[..., :1])
    k = np.where(s > 1e-15, ang / np.where(s > 1e-15, s, 1.0), 2.0)
    return k * v / (2 * h)


def _magnet_profile(t: np.ndarray, duration_s: float, ramp_s: float = 1.0) -> np.ndarray:
    a, b = MAGNET_WINDOW[0] * duration_s, MAGNET_WINDOW[1] * duration_s
    up = np.clip((t - a) / ramp_s, 0, 1)
    down = np.clip((b - t) / ramp_s, 0, 1)
    return np.minimum(up, down)


def simulate(scenario: str = "TN2-S", rate_hz: float = 100.0, duration_s: float = 10.0,
             seed: int = 0, *, errors: ErrorModel | None = None,
             scales: AdisScales = DEFAULT_SCALES,
             lever_arm_m=DEFAULT_LEVER_ARM_M, mag_delay_s: float = 0.0) -> SimResult:
    """Run the rig model. Reproducible for a given (scenario, rate, duration, seed).

    ``mag_delay_s``: the magnetometer reads the field of ``mag_delay_s`` earlier (a sensor
    whose magnetometer lags its gyro, as BROAD's does by ~14 ms)."""
    try:
        scn = SCENARIOS[scenario]
    except KeyError:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}") from None
    if rate_hz <= 0 or duration_s <= 0:
        raise ValueError("rate and duration must be positive")
    em = errors or ErrorModel()
    rng = np.random.default_rng(seed)
    n = max(1, int(round(duration_s * rate_hz)))
    dt = 1.0 / rate_hz
    t_us = np.rint(np.arange(n) * 1e6 / rate_hz).astype(np.int64)
    t = t_us * 1e-6
    r = np.asarray(lever_arm_m, dtype=float)

    # --- motion truth (table body frame) ---
    angles = scn.angles(t)
    q_table = table_quat(angles)
    w_b = _body_rate(scn, t)
    ha = 1e-4
    alpha_b = (_body_rate(scn, t + ha) - _body_rate(scn, t - ha)) / (2 * ha)
    g_body = quat_rotate(quat_conj(q_table), np.array([0.0, 0.0, GRAVITY_M_S2]))
    f_b = np.cross(alpha_b, r) + np.cross(w_b, np.cross(w_b, r)) - g_body
    magnet_on = (np.zeros(n, dtype=bool) if not scn.magnet
                 else _magnet_profile(t, n * dt) > 0)
    field_n = EARTH_FIELD_GAUSS + (_magnet_profile(t, n * dt)[:, None] * MAGNET_GAUSS
                                   if scn.magnet else 0.0)
    q_mag = q_table if mag_delay_s == 0 else table_quat(scn.angles(t - mag_delay_s))
    m_b = quat_rotate(quat_conj(q_mag), field_n)

    # --- mounting misalignment: sensor → table body ---
    q_mount = quat_from_rotvec(rng.normal(0.0, np.deg2rad(em.misalignment_deg), 3))
    q_mc = quat_conj(q_mount)
    gyr_true = quat_rotate(q_mc, w_b)
    acc_true = quat_rotate(q_mc, f_b)
    mag_true = quat_rotate(q_mc, m_b)
    q_true = quat_multiply(q_table, q_mount)
    q_true = np.where(q_true[..., :1] < 0, -q_true, q_true)

    # --- error model ---
    gyr, acc, mag, err = apply_errors(em, seed, t, rate_hz, gyr_true, acc_true, mag_true, rng=rng)
    temp, supply = err.temp_c, err.supply_v
    gyro_bias, accel_bias, hard, soft = err.gyro_bias, err.accel_bias, err.hard_iron, \
        err.soft_iron
    words = encode_bursts(gyr, acc, mag, temp, supply, 0.0, scales=scales)

    counts = rad_to_counts(angles)
    return SimResult(
        scenario=scenario, rate_hz=float(rate_hz), seed=int(seed), t_s=t, t_us=t_us,
        angles_rad=angles, quat_table=q_table, quat_true_ned=q_true,
        euler_true_rad=quat_to_euler(q_true), gyr_true=gyr_true, acc_true=acc_true,
        mag_true=mag_true, gyr=gyr, acc=acc, mag=mag, temp_c=temp, supply_v=supply,
        words=words, encoder_counts=counts, encoder_counts_raw=wrap_counts(counts),
        q_mount=q_mount, lever_arm_m=r, gyro_bias=gyro_bias, accel_bias=accel_bias,
        hard_iron=hard, soft_iron=soft, magnet_on=magnet_on,
        extra={"mag_delay_s": float(mag_delay_s)} if mag_delay_s else {},
    )


def encode_sample(result: SimResult, k: int) -> bytes:
    """Wire bytes of sample k: an IMU frame then an encoder frame, both with seq k (mod 2¹⁶)."""
    t_us = int(result.t_us[k])
    return (encode_imu_frame(k, t_us, result.words[k].tolist())
            + encode_encoder_frame(k, t_us, result.encoder_counts_raw[k].tolist()))
