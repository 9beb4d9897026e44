/* float32 port of services/estimate/kernels.py (see kernels.h). */
#include "kernels.h"

#include <math.h>
#include <string.h>

float fw_clampf(float x, float lo, float hi)
{
    return x < lo ? lo : (x > hi ? hi : x);
}

float fw_lowpass_alpha(float dt, float tau)
{
    return tau <= 0.0f ? 1.0f : 1.0f - expf(-dt / tau);
}

float fw_norm3(const float v[3])
{
    return sqrtf(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
}

void fw_normalize_quat(float q[4])
{
    float n = sqrtf(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (n > 0.0f && isfinite(n)) {
        q[0] /= n;
        q[1] /= n;
        q[2] /= n;
        q[3] /= n;
    } else {
        q[0] = 1.0f;
        q[1] = q[2] = q[3] = 0.0f;
    }
}

float fw_normalize3(float v[3])
{
    float n = fw_norm3(v);
    if (n > 0.0f) {
        v[0] /= n;
        v[1] /= n;
        v[2] /= n;
    }
    return n;
}

void fw_cos_sin(float th, float *c, float *s)
{
    if (fabsf(th) < 0.1f) {
        float t2 = th * th;
        *c = 1.0f - t2 * (0.5f - t2 * (1.0f / 24.0f - t2 * (1.0f / 720.0f - t2 / 40320.0f)));
        *s = th * (1.0f - t2 * (1.0f / 6.0f - t2 * (1.0f / 120.0f - t2 / 5040.0f)));
        return;
    }
    *c = cosf(th);
    *s = sinf(th);
}

void fw_rotate_row_by_rate(float c[3], float wx, float wy, float wz, float dt)
{
    float n = sqrtf(wx * wx + wy * wy + wz * wz);
    if (n < 1e-12f) {
        return;
    }
    float kx = -wx / n, ky = -wy / n, kz = -wz / n;
    float ct, st;
    fw_cos_sin(n * dt, &ct, &st);
    float kc = kx * c[0] + ky * c[1] + kz * c[2];
    float x = c[0] * ct + (ky * c[2] - kz * c[1]) * st + kx * kc * (1.0f - ct);
    float y = c[1] * ct + (kz * c[0] - kx * c[2]) * st + ky * kc * (1.0f - ct);
    float z = c[2] * ct + (kx * c[1] - ky * c[0]) * st + kz * kc * (1.0f - ct);
    c[0] = x;
    c[1] = y;
    c[2] = z;
}

static void set_quat(float q[4], float w, float x, float y, float z)
{
    q[0] = w;
    q[1] = x;
    q[2] = y;
    q[3] = z;
}

void fw_quat_from_rows(const float c1[3], const float c2[3], const float c3[3], float q[4])
{
    float r00 = c1[0], r01 = c1[1], r02 = c1[2];
    float r10 = c2[0], r11 = c2[1], r12 = c2[2];
    float r20 = c3[0], r21 = c3[1], r22 = c3[2];
    float tr = r00 + r11 + r22;
    float s;
    if (tr > 0.0f) {
        s = 2.0f * sqrtf(1.0f + tr);
        set_quat(q, 0.25f * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s);
    } else if (r00 > r11 && r00 > r22) {
        s = 2.0f * sqrtf(fmaxf(1.0f + r00 - r11 - r22, 1e-30f));
        set_quat(q, (r21 - r12) / s, 0.25f * s, (r01 + r10) / s, (r02 + r20) / s);
    } else if (r11 > r22) {
        s = 2.0f * sqrtf(fmaxf(1.0f + r11 - r00 - r22, 1e-30f));
        set_quat(q, (r02 - r20) / s, (r01 + r10) / s, 0.25f * s, (r12 + r21) / s);
    } else {
        s = 2.0f * sqrtf(fmaxf(1.0f + r22 - r00 - r11, 1e-30f));
        set_quat(q, (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25f * s);
    }
    if (q[0] < 0.0f) {
        set_quat(q, -q[0], -q[1], -q[2], -q[3]);
    }
    fw_normalize_quat(q);
}

void fw_rows_from_quat(const float q[4], float c1[3], float c2[3], float c3[3])
{
    float w = q[0], x = q[1], y = q[2], z = q[3];
    c1[0] = 1 - 2 * (y * y + z * z);
    c1[1] = 2 * (x * y - w * z);
    c1[2] = 2 * (x * z + w * y);
    c2[0] = 2 * (x * y + w * z);
    c2[1] = 1 - 2 * (x * x + z * z);
    c2[2] = 2 * (y * z - w * x);
    c3[0] = 2 * (x * z - w * y);
    c3[1] = 2 * (y * z + w * x);
    c3[2] = 1 - 2 * (x * x + y * y);
}

void fw_cross_into(const float a[3], const float b[3], float out[3])
{
    float x = a[1] * b[2] - a[2] * b[1];
    float y = a[2] * b[0] - a[0] * b[2];
    float z = a[0] * b[1] - a[1] * b[0];
    out[0] = x;
    out[1] = y;
    out[2] = z;
}

float fw_north_row(const float mag[3], const float c3[3], float c1[3])
{
    float d = mag[0] * c3[0] + mag[1] * c3[1] + mag[2] * c3[2];
    c1[0] = mag[0] - d * c3[0];
    c1[1] = mag[1] - d * c3[1];
    c1[2] = mag[2] - d * c3[2];
    return fw_normalize3(c1);
}

void fw_triad(const float acc[3], const float mag[3], bool use_mag, float q[4], float rows[3][3])
{
    float *c1 = rows[0], *c2 = rows[1], *c3 = rows[2];
    c3[0] = -acc[0];
    c3[1] = -acc[1];
    c3[2] = -acc[2];
    if (fw_normalize3(c3) == 0.0f) {
        set_quat(q, 1.0f, 0.0f, 0.0f, 0.0f);
        return;
    }
    float h = 0.0f;
    if (use_mag) {
        h = fw_north_row(mag, c3, c1);
    }
    if (h < 1e-9f) {
        c2[0] = 1.0f;
        c2[1] = 0.0f;
        c2[2] = 0.0f;
        if (fabsf(c3[0]) > 0.95f) {
            c2[0] = 0.0f;
            c2[1] = 1.0f;
        }
        fw_north_row(c2, c3, c1);
    }
    fw_cross_into(c3, c1, c2);
    fw_quat_from_rows(c1, c2, c3, q);
}

/* ---- the batched scalar Kalman update ------------------------------------------------------ */

static float inverse_or_zero(float s)
{
    return (s > 0.0f && isfinite(s)) ? 1.0f / s : 0.0f;
}

void fw_gain_triple(float *x, int n, const float *P, float *U, float *W, int k0, int i, int j,
                    float z0, float z1, float z2, float r)
{
    int jj = j >= 0 ? j : i;
    float wj = j >= 0 ? 1.0f : 0.0f;
    float *U0 = U + k0 * n, *U1 = U + (k0 + 1) * n, *U2 = U + (k0 + 2) * n;
    float *W0 = W + k0 * n, *W1 = W + (k0 + 1) * n, *W2 = W + (k0 + 2) * n;
    if (k0 > 0) {
        const float *Wa = W, *Wb = W + n, *Wc = W + 2 * n;
        float d00 = Wa[i] + wj * Wa[jj], d01 = Wb[i] + wj * Wb[jj], d02 = Wc[i] + wj * Wc[jj];
        float d10 = Wa[i + 1] + wj * Wa[jj + 1], d11 = Wb[i + 1] + wj * Wb[jj + 1];
        float d12 = Wc[i + 1] + wj * Wc[jj + 1];
        float d20 = Wa[i + 2] + wj * Wa[jj + 2], d21 = Wb[i + 2] + wj * Wb[jj + 2];
        float d22 = Wc[i + 2] + wj * Wc[jj + 2];
        for (int a = 0; a < n; a++) {
            float p0 = U[a], p1 = U[n + a], p2 = U[2 * n + a];
            U0[a] = P[i * n + a] + wj * P[jj * n + a] - p0 * d00 - p1 * d01 - p2 * d02;
            U1[a] = P[(i + 1) * n + a] + wj * P[(jj + 1) * n + a] - p0 * d10 - p1 * d11 -
                    p2 * d12;
            U2[a] = P[(i + 2) * n + a] + wj * P[(jj + 2) * n + a] - p0 * d20 - p1 * d21 -
                    p2 * d22;
        }
    } else {
        for (int a = 0; a < n; a++) {
            U0[a] = P[i * n + a] + wj * P[jj * n + a];
            U1[a] = P[(i + 1) * n + a] + wj * P[(jj + 1) * n + a];
            U2[a] = P[(i + 2) * n + a] + wj * P[(jj + 2) * n + a];
        }
    }
    float b00 = U0[i] + wj * U0[jj];
    float b01 = U0[i + 1] + wj * U0[jj + 1];
    float b02 = U0[i + 2] + wj * U0[jj + 2];
    float b11 = U1[i + 1] + wj * U1[jj + 1];
    float b12 = U1[i + 2] + wj * U1[jj + 2];
    float b22 = U2[i + 2] + wj * U2[jj + 2];
    float v0 = z0 - (x[i] + wj * x[jj]);
    float v1 = z1 - (x[i + 1] + wj * x[jj + 1]);
    float v2 = z2 - (x[i + 2] + wj * x[jj + 2]);
    float i0 = inverse_or_zero(b00 + r);
    float a1 = b01 * i0, a2 = b02 * i0, g0 = v0 * i0;
    float i1 = inverse_or_zero(b11 - b01 * a1 + r);
    float e12 = b12 - b02 * a1;
    float c2 = e12 * i1, g1 = (v1 - b01 * g0) * i1;
    float i2 = inverse_or_zero(b22 - b02 * a2 - e12 * c2 + r);
    float g2 = (v2 - b02 * g0 - e12 * g1) * i2;
    for (int a = 0; a < n; a++) {
        float u0 = U0[a];
        float u1 = U1[a] - u0 * a1;
        float u2 = U2[a] - u0 * a2 - u1 * c2;
        U1[a] = u1;
        U2[a] = u2;
        W0[a] = u0 * i0;
        W1[a] = u1 * i1;
        W2[a] = u2 * i2;
        x[a] += u0 * g0 + u1 * g1 + u2 * g2;
    }
}

void fw_downdate(float *P, int n, const float *U, const float *W, int m)
{
    /* P ← P − Σ_k u_k w_kᵀ on the upper triangle, mirrored (kernels.downdate: the unrolled
     * forms there are the same sums in the same order) */
    for (int a = 0; a < n; a++) {
        float u[9];
        for (int k = 0; k < m; k++) {
            u[k] = U[k * n + a];
        }
        for (int b = a; b < n; b++) {
            float v = P[a * n + b];
            for (int k = 0; k < m; k++) {
                v -= u[k] * W[k * n + b];
            }
            P[a * n + b] = v;
            P[b * n + a] = v;
        }
    }
}

/* ---- the magnetometer delay ------------------------------------------------------------------ */

void fw_delay_push(float hist_gyr[][3], float *hist_dt, int32_t *head, int32_t *count,
                   const float gyr[3], float dt)
{
    int32_t h = (*head + 1) % FW_DELAY_SAMPLES;
    hist_gyr[h][0] = gyr[0];
    hist_gyr[h][1] = gyr[1];
    hist_gyr[h][2] = gyr[2];
    hist_dt[h] = dt;
    *head = h;
    if (*count < FW_DELAY_SAMPLES) {
        *count += 1;
    }
}

static int32_t ring(int32_t i)
{
    return ((i % FW_DELAY_SAMPLES) + FW_DELAY_SAMPLES) % FW_DELAY_SAMPLES;
}

void fw_delay_compensate(const float hist_gyr[][3], const float *hist_dt, int32_t head,
                         int32_t count, float delay, const float mag[3], float out[3])
{
    out[0] = mag[0];
    out[1] = mag[1];
    out[2] = mag[2];
    float covered = 0.0f;
    int32_t k = 0;
    while (k < count && covered + hist_dt[ring(head - k)] < delay) {
        covered += hist_dt[ring(head - k)];
        k++;
    }
    if (k < count) {
        int32_t i = ring(head - k);
        fw_rotate_row_by_rate(out, hist_gyr[i][0], hist_gyr[i][1], hist_gyr[i][2],
                              delay - covered);
    }
    for (int32_t back = k - 1; back >= 0; back--) {
        int32_t i = ring(head - back);
        fw_rotate_row_by_rate(out, hist_gyr[i][0], hist_gyr[i][1], hist_gyr[i][2], hist_dt[i]);
    }
}

/* ---- the per-sample driver ------------------------------------------------------------------- */

void fw_driver_reset(fw_driver_state_t *d)
{
    memset(d, 0, sizeof(*d));
    d->q[0] = 1.0f;
}

static void rest_reset(fw_driver_state_t *s, const float gyr[3], const float acc[3])
{
    s->rest_n = 0.0f;
    s->rest_t = 0.0f;
    s->rest_mag_n = 0.0f;
    s->rest_block_t = 0.0f;
    s->rest_bias_t = 0.0f;
    memset(s->rest_mark, 0, sizeof(s->rest_mark));
    for (int i = 0; i < 3; i++) {
        s->rest_gyr_sum[i] = 0.0f;
        s->rest_acc_sum[i] = 0.0f;
        s->rest_mag_sum[i] = 0.0f;
        s->bias[i] = 0.0f;
        s->rest_gyr_lp[i] = gyr[i];
        s->rest_acc_lp[i] = acc[i];
    }
}

static void rest_add(fw_driver_state_t *s, const fw_common_params_t *p, const float gyr[3],
                     const float acc[3], const float mag[3], bool mag_ok, float dt)
{
    s->rest_n += 1.0f;
    s->rest_t += dt;
    for (int i = 0; i < 3; i++) {
        s->rest_gyr_sum[i] += gyr[i];
        s->rest_acc_sum[i] += acc[i];
    }
    if (mag_ok) {
        s->rest_mag_n += 1.0f;
        for (int i = 0; i < 3; i++) {
            s->rest_mag_sum[i] += mag[i];
        }
    }
    s->rest_block_t += dt;
    if (s->rest_block_t >= 2.0f * p->rest_filter_tau_s - 0.5f * dt) {
        s->rest_block_t = 0.0f;
        for (int j = 0; j < 5; j++) {
            s->rest_mark[1][j] = s->rest_mark[0][j];
        }
        s->rest_mark[0][0] = s->rest_n;
        s->rest_mark[0][1] = s->rest_t;
        for (int i = 0; i < 3; i++) {
            s->rest_mark[0][2 + i] = s->rest_gyr_sum[i];
        }
    }
}

/* The low-passed gyro and accel within the tolerances (services/estimate/driver.py, _at_rest). */
static bool at_rest(fw_driver_state_t *s, const fw_common_params_t *p, const float gyr[3],
                    const float acc[3], float dt)
{
    float a = fw_lowpass_alpha(dt, p->rest_filter_tau_s);
    float *g = s->rest_gyr_lp, *f = s->rest_acc_lp;
    float n = s->rest_n, g2 = 0.0f, dg = 0.0f, da = 0.0f;
    for (int i = 0; i < 3; i++) {
        g[i] += a * (gyr[i] - g[i]);
        f[i] += a * (acc[i] - f[i]);
        g2 += g[i] * g[i];
        float e = g[i] - s->rest_gyr_sum[i] / n;
        dg += e * e;
        e = f[i] - s->rest_acc_sum[i] / n;
        da += e * e;
    }
    if (s->rest_t < 2.0f * p->rest_filter_tau_s - 0.5f * dt) {
        return g2 <= p->rest_gyr_max_rad_s * p->rest_gyr_max_rad_s;
    }
    return g2 <= p->rest_gyr_max_rad_s * p->rest_gyr_max_rad_s &&
           dg <= p->rest_gyr_tol_rad_s * p->rest_gyr_tol_rad_s &&
           da <= p->rest_acc_tol_m_s2 * p->rest_acc_tol_m_s2;
}

static bool rest_means(const fw_driver_state_t *s, fw_driver_work_t *w)
{
    float n = s->rest_n;
    float nm = fmaxf(s->rest_mag_n, 1.0f);
    for (int i = 0; i < 3; i++) {
        w->acc_mean[i] = s->rest_acc_sum[i] / n;
        w->mag_mean[i] = s->rest_mag_sum[i] / nm;
    }
    return s->rest_mag_n > 0.0f;
}

static bool rest_attitude(fw_driver_state_t *s, fw_driver_work_t *w)
{
    bool has_mag = rest_means(s, w);
    if (s->has_q0) {
        memcpy(s->q, s->q0, sizeof(s->q));
    } else {
        fw_triad(w->acc_mean, w->mag_mean, has_mag, s->q, w->rows);
    }
    return has_mag;
}

static bool rest_finish(fw_driver_state_t *s, const fw_common_params_t *p, fw_driver_work_t *w,
                        bool use_bias)
{
    if (use_bias && s->rest_mark[1][1] >= p->rest_min_s) {
        for (int i = 0; i < 3; i++) {
            s->bias[i] = s->rest_mark[1][2 + i] / s->rest_mark[1][0];
        }
        s->rest_bias_t = s->rest_mark[1][1];
    }
    bool has_mag = rest_attitude(s, w);
    memcpy(w->q_init, s->q, sizeof(s->q));
    s->phase = FW_PHASE_RUNNING;
    return has_mag;
}

/* Phases 0 and 1: returns -1 when the sample goes on to the filter, else the flags. */
static int32_t start(const fw_variant_ops_t *ops, void *vs, const void *vp, void *vw,
                     const float gyr[3], const float acc[3], const float mag[3], bool mag_ok,
                     float dt)
{
    fw_driver_state_t *s = vs;
    const fw_common_params_t *p = vp;
    fw_driver_work_t *w = vw;
    int32_t nomag = mag_ok ? 0 : FW_F_NO_MAG;
    if (s->phase == FW_PHASE_UNINITIALISED) {
        if (acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2] == 0.0f) {
            return FW_F_HELD | FW_F_UNINITIALISED;
        }
        rest_reset(s, gyr, acc);
        rest_add(s, p, gyr, acc, mag, mag_ok, dt);
        float g2 = gyr[0] * gyr[0] + gyr[1] * gyr[1] + gyr[2] * gyr[2];
        if (p->gyro_bias_from_rest && g2 <= p->rest_gyr_max_rad_s * p->rest_gyr_max_rad_s) {
            s->phase = FW_PHASE_CALIBRATING;
            rest_attitude(s, w);
            return FW_F_CALIBRATING | nomag;
        }
        bool has_mag = rest_finish(s, p, w, false);
        ops->init(vs, vp, vw, w->q_init, w->acc_mean, w->mag_mean, has_mag);
        return nomag;
    }
    if (at_rest(s, p, gyr, acc, dt) && s->rest_t < p->rest_max_s) {
        rest_add(s, p, gyr, acc, mag, mag_ok, dt);
        rest_attitude(s, w);
        return FW_F_CALIBRATING | nomag;
    }
    bool has_mag = rest_finish(s, p, w, true);
    ops->init(vs, vp, vw, w->q_init, w->acc_mean, w->mag_mean, has_mag);
    return -1;
}

static uint32_t restart(const fw_variant_ops_t *ops, void *vs, const void *vp, void *vw,
                        const float acc[3], const float mag[3], bool mag_ok)
{
    fw_driver_state_t *s = vs;
    fw_driver_work_t *w = vw;
    fw_triad(acc, mag, mag_ok, w->q_init, w->rows);
    memcpy(s->q, w->q_init, sizeof(s->q));
    s->time_jumps += 1;
    ops->init(vs, vp, vw, w->q_init, acc, mag, mag_ok);
    return FW_F_TIME_JUMP | (mag_ok ? 0u : (uint32_t)FW_F_NO_MAG);
}

uint32_t fw_driver_step(const fw_variant_ops_t *ops, void *vs, const void *vp, void *vw,
                        bool use_mag, float dt)
{
    fw_driver_state_t *s = vs;
    const fw_common_params_t *p = vp;
    fw_driver_work_t *w = vw;
    const float *gyr = w->gyr_in, *acc = w->acc_in, *mag = w->mag_in;
    /* Python tests the sum of the six values; in float32 a square may overflow as well
     * (|v| > 1.8e19, far beyond any sensor), so the sum of squares is tested: such a sample is
     * held here where float64 would integrate it */
    float t = gyr[0] * gyr[0] + gyr[1] * gyr[1] + gyr[2] * gyr[2] + acc[0] * acc[0] +
              acc[1] * acc[1] + acc[2] * acc[2];
    if (!(isfinite(t) && isfinite(dt) && dt > 0.0f)) {
        return FW_F_HELD | (s->phase == FW_PHASE_UNINITIALISED ? FW_F_UNINITIALISED : 0);
    }
    float m2 = mag[0] * mag[0] + mag[1] * mag[1] + mag[2] * mag[2];
    bool mag_ok = use_mag && isfinite(m2) && m2 > 0.0f;
    float *gc = w->gyr_c, *m = w->mag_c;
    for (int i = 0; i < 3; i++) {
        gc[i] = gyr[i] - s->bias[i];
    }
    if (p->mag_delay_s > 0.0f) {
        fw_delay_push(s->delay_gyr, s->delay_dt, &s->delay_head, &s->delay_count, gc, dt);
    }
    if (mag_ok && p->mag_delay_s > 0.0f) {
        fw_delay_compensate((const float(*)[3])s->delay_gyr, s->delay_dt, s->delay_head,
                            s->delay_count, p->mag_delay_s, mag, m);
    } else {
        m[0] = mag[0];
        m[1] = mag[1];
        m[2] = mag[2];
    }
    bool jump = dt > p->max_dt_s;
    if (s->phase != FW_PHASE_RUNNING) {
        bool jumped = jump && s->phase == FW_PHASE_CALIBRATING;
        int32_t f = start(ops, vs, vp, vw, gyr, acc, m, mag_ok, jumped ? 0.0f : dt);
        if (f >= 0) {
            return (uint32_t)f | (jumped ? FW_F_TIME_JUMP : 0u);
        }
        if (jumped) {
            return restart(ops, vs, vp, vw, acc, m, mag_ok);
        }
        for (int i = 0; i < 3; i++) {
            gc[i] = gyr[i] - s->bias[i];
        }
    } else if (jump) {
        return restart(ops, vs, vp, vw, acc, m, mag_ok);
    }
    return ops->update(vs, vp, vw, gc, acc, m, mag_ok, dt);
}
