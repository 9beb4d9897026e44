/* float32 port of services/estimate/dcm_rows.py's cascade with the external-acceleration states
 * (make_cascade(True): the variant ekf_dcm_ext, main at 33cb2fc). Same functions, same names,
 * the state and parameters generated from the Python declarations (gen/filter_layout.h). */
#include "dcm_ext.h"

#include <math.h>
#include <string.h>

typedef dcm_ext_state_t S;
typedef dcm_ext_params_t Pm;
typedef dcm_ext_work_t Wk;

#define MS 9 /* the row stride of the 3×9 scratch M */

/* M[:, j] = (I − [ω×]dt)·P[0:3, j] + [c×]dt·P[3:6, j] for j < n: rows 0..2 of Φ·P */
static void phi_c_rows(const float *c, float wx, float wy, float wz, float dt, const float *P,
                       float M[3][MS], int n)
{
    for (int j = 0; j < n; j++) {
        float p0 = P[0 * n + j], p1 = P[1 * n + j], p2 = P[2 * n + j];
        float q0 = P[3 * n + j], q1 = P[4 * n + j], q2 = P[5 * n + j];
        float a0 = p0 - dt * (wy * p2 - wz * p1);
        float a1 = p1 - dt * (wz * p0 - wx * p2);
        float a2 = p2 - dt * (wx * p1 - wy * p0);
        M[0][j] = a0 + dt * (c[1] * q2 - c[2] * q1);
        M[1][j] = a1 + dt * (c[2] * q0 - c[0] * q2);
        M[2][j] = a2 + dt * (c[0] * q1 - c[1] * q0);
    }
}

/* Time update of a row filter with state [c, ω] or [c, ω, a_e] (n = 6 or 9) */
static void row_predict(float *x, float *P, int n, float M[3][MS], float q_alpha, float decay,
                        float q_ext, float dt)
{
#define PP(i, j) P[(i) * n + (j)]
    float wx = x[3], wy = x[4], wz = x[5];
    float c0 = x[0], c1 = x[1], c2 = x[2];
    phi_c_rows(x, wx, wy, wz, dt, P, M, n);
    for (int i = 0; i < 3; i++) {
        float p0 = M[i][0], p1 = M[i][1], p2 = M[i][2];
        float r0 = M[i][3], r1 = M[i][4], r2 = M[i][5];
        PP(i, 0) = p0 - dt * (wy * p2 - wz * p1) + dt * (c1 * r2 - c2 * r1);
        PP(i, 1) = p1 - dt * (wz * p0 - wx * p2) + dt * (c2 * r0 - c0 * r2);
        PP(i, 2) = p2 - dt * (wx * p1 - wy * p0) + dt * (c0 * r1 - c1 * r0);
    }
    for (int i = 0; i < 3; i++) {
        for (int j = 3; j < 6; j++) {
            PP(i, j) = M[i][j];
            PP(j, i) = M[i][j];
        }
        for (int j = 6; j < n; j++) {
            float v = decay * M[i][j];
            PP(i, j) = v;
            PP(j, i) = v;
        }
    }
    for (int i = 3; i < 6; i++) {
        for (int j = 6; j < n; j++) {
            float v = decay * PP(i, j);
            PP(i, j) = v;
            PP(j, i) = v;
        }
    }
    for (int i = 6; i < n; i++) {
        for (int j = 6; j < n; j++) {
            PP(i, j) *= decay * decay;
        }
    }
    float h2 = q_alpha * dt * dt * 0.5f;
    float h3 = q_alpha * dt * dt * dt / 3.0f;
    float cc = c0 * c0 + c1 * c1 + c2 * c2;
    PP(0, 0) += h3 * (cc - c0 * c0);
    PP(1, 1) += h3 * (cc - c1 * c1);
    PP(2, 2) += h3 * (cc - c2 * c2);
    PP(0, 1) -= h3 * c0 * c1;
    PP(0, 2) -= h3 * c0 * c2;
    PP(1, 2) -= h3 * c1 * c2;
    PP(0, 4) -= h2 * c2;
    PP(4, 0) -= h2 * c2;
    PP(0, 5) += h2 * c1;
    PP(5, 0) += h2 * c1;
    PP(1, 3) += h2 * c2;
    PP(3, 1) += h2 * c2;
    PP(1, 5) -= h2 * c0;
    PP(5, 1) -= h2 * c0;
    PP(2, 3) -= h2 * c1;
    PP(3, 2) -= h2 * c1;
    PP(2, 4) += h2 * c0;
    PP(4, 2) += h2 * c0;
    float qw = q_alpha * dt;
    PP(3, 3) += qw;
    PP(4, 4) += qw;
    PP(5, 5) += qw;
    for (int i = 6; i < n; i++) {
        PP(i, i) += q_ext;
    }
    PP(1, 0) = PP(0, 1);
    PP(2, 0) = PP(0, 2);
    PP(2, 1) = PP(1, 2);
    fw_rotate_row_by_rate(x, wx, wy, wz, dt);
    for (int i = 6; i < n; i++) {
        x[i] *= decay;
    }
#undef PP
}

static void init_row(float *x, float *P, int n, const float c[3], float var_c, float var_w,
                     float var_e)
{
    memset(x, 0, sizeof(float) * (size_t)n);
    memset(P, 0, sizeof(float) * (size_t)(n * n));
    x[0] = c[0];
    x[1] = c[1];
    x[2] = c[2];
    for (int i = 0; i < 3; i++) {
        P[i * n + i] = var_c;
        P[(3 + i) * n + 3 + i] = var_w;
    }
    for (int i = 6; i < n; i++) {
        P[i * n + i] = var_e;
    }
}

static void orthonormal_rows(const float c3[3], float c2[3], float c1[3])
{
    float d = c2[0] * c3[0] + c2[1] * c3[1] + c2[2] * c3[2];
    c2[0] -= d * c3[0];
    c2[1] -= d * c3[1];
    c2[2] -= d * c3[2];
    fw_normalize3(c2);
    fw_cross_into(c2, c3, c1);
}

static float mag_invariants(const float mag[3], const float c3[3], float *norm)
{
    float n = fw_norm3(mag);
    float s = (mag[0] * c3[0] + mag[1] * c3[1] + mag[2] * c3[2]) / n;
    *norm = n;
    return asinf(fw_clampf(s, -1.0f, 1.0f));
}

static void set_mag_reference(S *s, const Pm *p, const float mag[3], const float c3[3])
{
    float n;
    float dip = mag_invariants(mag, c3, &n);
    s->mag_ref_dip = dip;
    s->mag_ref_norm = n;
    s->has_mag_ref = true;
    s->mag_ref_sin_lo = sinf(fmaxf(dip - p->mag_dip_tol_rad, -0.5f * FW_PI));
    s->mag_ref_sin_hi = sinf(fminf(dip + p->mag_dip_tol_rad, 0.5f * FW_PI));
}

static bool mag_disturbed(const S *s, const Pm *p, const float mag[3], const float c3[3])
{
    float n = fw_norm3(mag);
    float d = (mag[0] * c3[0] + mag[1] * c3[1] + mag[2] * c3[2]) / n;
    return d < s->mag_ref_sin_lo || d > s->mag_ref_sin_hi ||
           fabsf(n / s->mag_ref_norm - 1.0f) > p->mag_norm_tol;
}

/* ---- the cascade KF1 (tilt) → KF2 (heading), ext = true ------------------------------------- */

static void cascade_init(void *vs, const void *vp, void *vw, const float q[4],
                         const float acc_mean[3], const float mag_mean[3], bool has_mag)
{
    S *s = vs;
    const Pm *p = vp;
    Wk *w = vw;
    float *c1 = w->c1, *c2 = w->c2, *c3 = w->z;
    fw_rows_from_quat(q, c1, c2, c3);
    init_row(s->x_tilt, &s->P_tilt[0][0], 9, c3, p->var_tilt0, p->r_gyr, p->var_ext);
    init_row(s->x_head, &s->P_head[0][0], 6, c2, has_mag ? p->var_head0 : 1.0f, p->r_gyr, 0.0f);
    s->has_mag_ref = false;
    s->acc_norm_dev_lp = 0.0f;
    s->dt_prev = 0.0f;
    s->r_scale = 1.0f;
    if (has_mag) {
        for (int i = 0; i < 3; i++) {
            c1[i] = -acc_mean[i];
        }
        if (fw_normalize3(c1) > 0.0f) {
            set_mag_reference(s, p, mag_mean, c1);
        }
    }
    memmove(s->d.q, q, sizeof(s->d.q));
}

static void fuse_rate(float *x, int n, const float *P, float *U, float *W, const float gyr[3],
                      float r_gyr)
{
    fw_gain_triple(x, n, P, U, W, 0, 3, -1, gyr[0], gyr[1], gyr[2], r_gyr);
}

static uint32_t tilt(S *s, const Pm *p, Wk *w, const float gyr[3], const float acc[3], float dt)
{
    float *x1 = s->x_tilt, *P1 = &s->P_tilt[0][0], *U = &w->U_tilt[0][0];
    float *W = &w->W_tilt[0][0], *z = w->z;
    uint32_t flags = 0;
    if (dt != s->dt_prev) {
        s->dt_prev = dt;
        s->ext_decay = expf(-dt / p->ext_acc_tau_s);
        s->adapt_alpha = fw_lowpass_alpha(dt, p->acc_adaptive_tau_s);
        /* white sensor noise: its per-sample variance scales as 1/dt (dcm_rows.py) */
        s->r_scale = p->noise_rate_hz > 0.0f ? 1.0f / (dt * p->noise_rate_hz) : 1.0f;
    }
    float rs = s->r_scale;
    float decay = s->ext_decay;
    float q_ext = p->var_ext * (1.0f - decay * decay);
    row_predict(x1, P1, 9, w->M, p->ang_acc_psd, decay, q_ext, dt);
    fuse_rate(x1, 9, P1, U, W, gyr, rs * p->r_gyr);
    int m = 3;
    float g = p->c.gravity_m_s2;
    z[0] = -acc[0] / g;
    z[1] = -acc[1] / g;
    z[2] = -acc[2] / g;
    float nz2 = z[0] * z[0] + z[1] * z[1] + z[2] * z[2];
    if (nz2 > 0.0f) {
        float e = sqrtf(nz2) - 1.0f;
        float e2 = e * e;
        float lp = s->acc_norm_dev_lp;
        lp += s->adapt_alpha * (e2 - lp);
        s->acc_norm_dev_lp = lp;
        float r_acc = rs * p->r_acc + p->acc_adaptive_gain * fmaxf(e2, lp);
        if (fabsf(nz2 - 1.0f) > p->acc_threshold) {
            r_acc = p->r_acc_dyn;
            flags |= FW_F_ACC_DISTURBED;
        }
        float innov_sq = 0.0f;
        for (int i = 0; i < 3; i++) {
            float innov = z[i] - x1[i] - x1[6 + i];
            innov_sq += innov * innov;
        }
        s->d.acc_innov_sq = innov_sq;
        fw_gain_triple(x1, 9, P1, U, W, 3, 0, 6, z[0], z[1], z[2], r_acc);
        m = 6;
    } else {
        flags |= FW_F_ACC_REJECTED;
    }
    fw_downdate(P1, 9, U, W, m);
    fw_normalize3(x1);
    return flags;
}

static uint32_t heading(S *s, const Pm *p, Wk *w, const float gyr[3], const float mag[3],
                        bool use_mag, float dt)
{
    float *x2 = s->x_head, *P2 = &s->P_head[0][0], *U = &w->U_head[0][0];
    float *W = &w->W_head[0][0], *z = w->z, *c1 = w->c1;
    row_predict(x2, P2, 6, w->M, p->ang_acc_psd, 1.0f, 0.0f, dt);
    fuse_rate(x2, 6, P2, U, W, gyr, s->r_scale * p->r_gyr); /* r_scale: set by tilt() */
    const float *c3 = s->x_tilt;
    if (!(use_mag && fw_north_row(mag, c3, c1) > 1e-9f)) {
        fw_downdate(P2, 6, U, W, 3);
        return FW_F_NO_MAG;
    }
    uint32_t flags = 0;
    if (!s->has_mag_ref) {
        set_mag_reference(s, p, mag, c3);
    }
    float r_mag = p->r_mag;
    if (mag_disturbed(s, p, mag, c3)) {
        r_mag = p->r_mag_dist;
        flags |= FW_F_MAG_DISTURBED;
    }
    fw_cross_into(c3, c1, z);
    float innov_sq = 0.0f;
    for (int i = 0; i < 3; i++) {
        innov_sq += (z[i] - x2[i]) * (z[i] - x2[i]);
    }
    s->d.mag_innov_sq = innov_sq;
    fw_gain_triple(x2, 6, P2, U, W, 3, 0, -1, z[0], z[1], z[2], r_mag);
    fw_downdate(P2, 6, U, W, 6);
    return flags;
}

static uint32_t cascade_update(void *vs, const void *vp, void *vw, const float gyr[3],
                               const float acc[3], const float mag[3], bool use_mag, float dt)
{
    S *s = vs;
    const Pm *p = vp;
    Wk *w = vw;
    uint32_t flags = tilt(s, p, w, gyr, acc, dt);
    flags |= heading(s, p, w, gyr, mag, use_mag, dt);
    orthonormal_rows(s->x_tilt, s->x_head, w->c1);
    fw_quat_from_rows(w->c1, s->x_head, s->x_tilt, s->d.q);
    return flags;
}

const fw_variant_ops_t DCM_EXT_OPS = {cascade_init, cascade_update};
