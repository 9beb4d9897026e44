#include "profile.h"

#include <math.h>
#include <string.h>

#include "gen/profile_defs.h"

#define DEG2RAD 0.0174532925199433f
#define TWO_PI_D 6.283185307179586

typedef struct {
    float a, da, dda; /* angle (rad, wrapped), rate, acceleration */
    double deg;       /* the unwrapped angle in degrees, for the encoder */
} axis_t;

uint64_t fw_profile_t_us(uint32_t rate_mhz, uint64_t k)
{
    uint64_t num = k * 1000000000ull, q = num / rate_mhz, r = num % rate_mhz;
    if (2 * r > rate_mhz || (2 * r == rate_mhz && (q & 1u))) {
        q++;
    }
    return q;
}

const char *fw_profile_name(int scenario)
{
    return (scenario >= 0 && scenario < FW_N_SCENARIOS) ? FW_SCENARIOS[scenario].name : "?";
}

/* 2π·frac(f·t) + phase, reduced in double so that hours of run keep µs resolution */
static float phase(double f, double t, float phase0)
{
    double c = f * t;
    return (float)((c - floor(c)) * TWO_PI_D) + phase0;
}

static axis_t motion(const fw_motion_t *m, double t)
{
    axis_t o = {0.0f, 0.0f, 0.0f, 0.0};
    float A = m->a * DEG2RAD, w = (float)TWO_PI_D * m->f_hz;
    switch (m->kind) {
    case FW_MOTION_CONST:
        o.deg = m->a;
        break;
    case FW_MOTION_RAMP:
        o.deg = (double)m->a * t;
        o.da = A;
        break;
    case FW_MOTION_SIN: {
        float s = sinf(phase(m->f_hz, t, m->phase)), c = cosf(phase(m->f_hz, t, m->phase));
        o.deg = (double)m->a * (double)s;
        o.da = A * w * c;
        o.dda = -A * w * w * s;
        break;
    }
    case FW_MOTION_AGGRESSIVE: {
        float W = (float)TWO_PI_D * m->f_mod;
        float sw = sinf(phase(m->f_hz, t, 0.0f)), cw = cosf(phase(m->f_hz, t, 0.0f));
        float sm = sinf(phase(m->f_mod, t, 0.0f)), cm = cosf(phase(m->f_mod, t, 0.0f));
        o.deg = (double)(m->a * 0.5f * (1.0f - cm) * sw);
        o.da = A * (0.5f * W * sm * sw + 0.5f * (1.0f - cm) * w * cw);
        o.dda = A * (0.5f * W * W * cm * sw + W * w * sm * cw - 0.5f * (1.0f - cm) * w * w * sw);
        break;
    }
    }
    o.a = (float)(fmod(o.deg, 360.0) * (TWO_PI_D / 360.0));
    return o;
}

static uint32_t xorshift(uint64_t *s)
{
    /* xorshift64*: the board's noise, reproducible per seed */
    uint64_t x = *s;
    x ^= x >> 12;
    x ^= x << 25;
    x ^= x >> 27;
    *s = x;
    return (uint32_t)((x * 0x2545F4914F6CDD1Dull) >> 32);
}

static float gauss(uint64_t *s)
{
    float u1 = ((float)(xorshift(s) >> 8) + 1.0f) * (1.0f / 16777217.0f);
    float u2 = (float)(xorshift(s) >> 8) * (1.0f / 16777216.0f);
    return sqrtf(-2.0f * logf(u1)) * cosf(6.2831853f * u2);
}

bool fw_profile_init(fw_profile_t *pr, int scenario, uint32_t rate_mhz, float duration_s,
                     uint32_t seed, bool errors)
{
    if (scenario < 0 || scenario >= FW_N_SCENARIOS || rate_mhz < 1000u ||
        rate_mhz > 10000000u) {
        return false;
    }
    memset(pr, 0, sizeof(*pr));
    pr->scenario = scenario;
    pr->rate_mhz = rate_mhz;
    pr->duration_s = duration_s;
    pr->errors = errors;
    pr->rng = 0x9E3779B97F4A7C15ull ^ ((uint64_t)seed << 1 | 1u);
    for (int i = 0; i < 3; i++) {
        pr->soft_iron[i][i] = 1.0f;
    }
    if (!errors) {
        return true;
    }
    float rate = (float)rate_mhz * 1e-3f, dt = 1.0f / rate, sq = sqrtf(rate / 2.0f);
    float mg = 1e-3f * FW_GRAVITY_M_S2;
    static const float hard[3] = FW_EM_HARD_IRON_GAUSS;
    float a[3][3];
    for (int i = 0; i < 3; i++) {
        pr->gyro_bias[i] = FW_EM_GYRO_BIAS_DPS * DEG2RAD * gauss(&pr->rng);
        pr->accel_bias[i] = FW_EM_ACCEL_BIAS_MG * mg * gauss(&pr->rng);
        pr->hard_iron[i] = hard[i];
        for (int j = 0; j < 3; j++) {
            a[i][j] = FW_EM_SOFT_IRON_SIGMA * gauss(&pr->rng);
        }
    }
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {
            pr->soft_iron[i][j] = (i == j ? 1.0f : 0.0f) + 0.5f * (a[i][j] + a[j][i]);
        }
    }
    pr->gyro_noise = FW_EM_GYRO_NOISE_DPS_RTHZ * DEG2RAD * sq;
    pr->accel_noise = FW_EM_ACCEL_NOISE_MG_RTHZ * mg * sq;
    pr->mag_noise = FW_EM_MAG_NOISE_MGAUSS * 1e-3f;
    pr->gyro_walk = FW_EM_GYRO_BIAS_RW_DPS_RTS * DEG2RAD * sqrtf(dt);
    pr->accel_walk = FW_EM_ACCEL_BIAS_RW_MG_RTS * mg * sqrtf(dt);
    return true;
}

static float clip_window(float v)
{
    return v < 0.0f ? 0.0f : (v > 1.0f ? 1.0f : v);
}

static float magnet(const fw_profile_t *pr, float t)
{
    static const float win[2] = FW_MAGNET_WINDOW;
    float a = win[0] * pr->duration_s, b = win[1] * pr->duration_s;
    float up = clip_window(t - a), down = clip_window(b - t);
    return up < down ? up : down;
}

static uint16_t signed_field(float value, float lsb, int bits)
{
    float lo = -(float)(1 << (bits - 1)), hi = (float)((1 << (bits - 1)) - 1);
    float n = rintf(value / lsb);
    n = n < lo ? lo : (n > hi ? hi : n);
    return (uint16_t)((int32_t)n & ((1 << bits) - 1));
}

static uint16_t unsigned_field(float value, float lsb, int bits)
{
    float n = rintf(value / lsb), hi = (float)((1 << bits) - 1);
    n = n < 0.0f ? 0.0f : (n > hi ? hi : n);
    return (uint16_t)n;
}

/* The true motion: body rate, specific force and field in the table body (= sensor) axes. */
static void truth(const fw_profile_t *pr, const axis_t ax[3], float t, fw_profile_sample_t *o)
{
    float sp = sinf(ax[0].a), cp = cosf(ax[0].a), st = sinf(ax[1].a), ct = cosf(ax[1].a);
    float sy = sinf(ax[2].a), cy = cosf(ax[2].a);
    float dp = ax[0].da, dt_ = ax[1].da, dy = ax[2].da;
    float ddp = ax[0].dda, ddt = ax[1].dda, ddy = ax[2].dda;
    /* ω_body of q = qz(ψ)⊗qy(θ)⊗qx(φ), and its derivative */
    float w[3] = {dp - st * dy, cp * dt_ + sp * ct * dy, -sp * dt_ + cp * ct * dy};
    float al[3] = {ddp - ct * dt_ * dy - st * ddy,
                   -sp * dp * dt_ + cp * ddt + cp * dp * ct * dy - sp * st * dt_ * dy +
                       sp * ct * ddy,
                   -cp * dp * dt_ - sp * ddt - sp * dp * ct * dy - cp * st * dt_ * dy +
                       cp * ct * ddy};
    /* R = Rz(ψ)·Ry(θ)·Rx(φ), body→NED (thesis-notes §2) */
    float R[3][3] = {{cy * ct, sp * st * cy - cp * sy, sp * sy + cp * cy * st},
                     {sy * ct, sp * st * sy + cp * cy, cp * st * sy - cy * sp},
                     {-st, ct * sp, cp * ct}};
    static const float r[3] = FW_LEVER_ARM_M;
    static const float earth[3] = FW_EARTH_FIELD_GAUSS, mag_n[3] = FW_MAGNET_GAUSS;
    const fw_scenario_t *scn = &FW_SCENARIOS[pr->scenario];
    float wr[3] = {w[1] * r[2] - w[2] * r[1], w[2] * r[0] - w[0] * r[2], w[0] * r[1] - w[1] * r[0]};
    float k = scn->magnet ? magnet(pr, t) : 0.0f;
    for (int i = 0; i < 3; i++) {
        int j = (i + 1) % 3, l = (i + 2) % 3;
        float ar = al[j] * r[l] - al[l] * r[j]; /* α × r */
        float wwr = w[j] * wr[l] - w[l] * wr[j]; /* ω × (ω × r) */
        o->gyr[i] = w[i];
        o->acc[i] = ar + wwr - FW_GRAVITY_M_S2 * R[2][i];
        o->mag[i] = R[0][i] * (earth[0] + k * mag_n[0]) + R[1][i] * (earth[1] + k * mag_n[1]) +
                    R[2][i] * (earth[2] + k * mag_n[2]);
    }
}

void fw_profile_sample(fw_profile_t *pr, uint32_t k, fw_profile_sample_t *o)
{
    const fw_scenario_t *scn = &FW_SCENARIOS[pr->scenario];
    uint64_t t_us = fw_profile_t_us(pr->rate_mhz, k);
    double t = (double)t_us * 1e-6;
    double rest = (double)scn->rest_s, tm = t > rest ? t - rest : 0.0;
    axis_t ax[3];
    for (int i = 0; i < 3; i++) {
        ax[i] = motion(&scn->axis[i], tm);
        if (tm <= 0.0) {
            ax[i].da = ax[i].dda = 0.0f;
        }
        o->angles_rad[i] = ax[i].a;
        long long c = FW_ENC_ZERO_COUNT + llrint(ax[i].deg * FW_ENC_COUNTS_PER_REV / 360.0);
        o->counts[i] = (uint16_t)((uint64_t)c & 0xFFFFu);
    }
    o->t_us = (uint32_t)t_us;
    truth(pr, ax, (float)t, o);
    float gyr[3], acc[3], mag[3];
    float temp = 25.0f + 3.0f * (1.0f - expf(-(float)t / 600.0f)), supply = 5.0f;
    for (int i = 0; i < 3; i++) {
        gyr[i] = o->gyr[i];
        acc[i] = o->acc[i];
        mag[i] = pr->hard_iron[i];
        for (int j = 0; j < 3; j++) {
            mag[i] += pr->soft_iron[i][j] * o->mag[j];
        }
    }
    if (pr->errors) {
        for (int i = 0; i < 3; i++) {
            pr->gyro_bias[i] += pr->gyro_walk * gauss(&pr->rng);
            pr->accel_bias[i] += pr->accel_walk * gauss(&pr->rng);
            gyr[i] += pr->gyro_bias[i] + pr->gyro_noise * gauss(&pr->rng);
            acc[i] += pr->accel_bias[i] + pr->accel_noise * gauss(&pr->rng);
            mag[i] += pr->mag_noise * gauss(&pr->rng);
        }
        temp += FW_EM_TEMP_NOISE_C * gauss(&pr->rng);
        supply += FW_EM_SUPPLY_NOISE_V * gauss(&pr->rng);
    }
    const float g_lsb = FW_ADIS_GYRO_DPS * DEG2RAD, a_lsb = FW_ADIS_ACCEL_MG * 1e-3f *
                                                            FW_GRAVITY_M_S2;
    const float m_lsb = FW_ADIS_MAG_MGAUSS * 1e-3f;
    o->words[0] = unsigned_field(supply, FW_ADIS_SUPPLY_MV * 1e-3f, 14);
    for (int i = 0; i < 3; i++) {
        o->words[1 + i] = signed_field(gyr[i], g_lsb, 14);
        o->words[4 + i] = signed_field(acc[i], a_lsb, 14);
        o->words[7 + i] = signed_field(mag[i], m_lsb, 14);
    }
    o->words[10] = signed_field(temp - 25.0f, FW_ADIS_TEMP_C, 12);
    o->words[11] = unsigned_field(0.0f, FW_ADIS_AUX_MV * 1e-3f, 12);
    for (int i = 0; i < FW_ADIS_BURST_WORDS; i++) {
        o->words[i] |= 0x8000u; /* ND: new data, as every burst the loop takes */
    }
}
