/* float32 port of services/estimate/variants/eskf.py (main at 33cb2fc): the same functions in
 * the same order, under the same names; the state, scratch and parameter structs are generated
 * from that module's declarations (gen/filter_layout.h). */
#include "eskf.h"

#include <math.h>
#include <string.h>

#define N 6

typedef eskf_state_t S;
typedef eskf_params_t Pm;
typedef eskf_work_t Wk;

static void rotation(const float q[4], float R[3][3])
{
    float w = q[0], x = q[1], y = q[2], z = q[3];
    R[0][0] = 1 - 2 * (y * y + z * z);
    R[0][1] = 2 * (x * y - w * z);
    R[0][2] = 2 * (x * z + w * y);
    R[1][0] = 2 * (x * y + w * z);
    R[1][1] = 1 - 2 * (x * x + z * z);
    R[1][2] = 2 * (y * z - w * x);
    R[2][0] = 2 * (x * z - w * y);
    R[2][1] = 2 * (y * z + w * x);
    R[2][2] = 1 - 2 * (x * x + y * y);
}

static void rot(const float R[3][3], float v0, float v1, float v2, float out[3])
{
    out[0] = R[0][0] * v0 + R[0][1] * v1 + R[0][2] * v2;
    out[1] = R[1][0] * v0 + R[1][1] * v1 + R[1][2] * v2;
    out[2] = R[2][0] * v0 + R[2][1] * v1 + R[2][2] * v2;
}

static void coefficients(S *s, const Pm *p, float dt)
{
    if (s->coef_dt == dt) {
        return;
    }
    s->coef_dt = dt;
    s->alpha_acc = fw_lowpass_alpha(dt, 0.5f * p->acc_tau_s);
    s->alpha_mag = fw_lowpass_alpha(dt, p->mag_current_tau_s);
    s->alpha_ref = fw_lowpass_alpha(dt, p->mag_ref_tau_s);
    s->alpha_rest = fw_lowpass_alpha(dt, p->rest_detect_tau_s);
    s->alpha_rest_fast = fw_lowpass_alpha(dt, p->rest_detect_fast_tau_s);
    s->alpha_tadapt = fw_lowpass_alpha(dt, p->tilt_adapt_tau_s);
    s->alpha_dl[0] = fw_lowpass_alpha(dt, p->mag_delay_hp_s);
    s->alpha_dl[1] = fw_lowpass_alpha(dt, p->mag_delay_adapt_s);
}

static float atan_(float y, float x)
{
    if (x > 0.0f && fabsf(y) < 0.05f * x) {
        float r = y / x;
        float r2 = r * r;
        return r * (1.0f - r2 * (1.0f / 3.0f - r2 * (0.2f - r2 / 7.0f)));
    }
    return atan2f(y, x);
}

static void integrate(float q[4], float wx, float wy, float wz, float dt)
{
    float w2 = wx * wx + wy * wy + wz * wz;
    float a2 = w2 * dt * dt;
    float c, sn;
    if (a2 < 0.01f) {
        c = 1.0f - a2 * (1.0f / 8.0f - a2 / 384.0f);
        sn = 0.5f * dt * (1.0f - a2 * (1.0f / 24.0f - a2 / 1920.0f));
    } else {
        float n = sqrtf(w2);
        c = cosf(0.5f * n * dt);
        sn = sinf(0.5f * n * dt) / n;
    }
    float dw = c, dx = wx * sn, dy = wy * sn, dz = wz * sn;
    float w = q[0], x = q[1], y = q[2], z = q[3];
    float nw = w * dw - x * dx - y * dy - z * dz;
    float nx = w * dx + x * dw + y * dz - z * dy;
    float ny = w * dy - x * dz + y * dw + z * dx;
    float nz = w * dz + x * dy - y * dx + z * dw;
    float inv = 1.0f / sqrtf(nw * nw + nx * nx + ny * ny + nz * nz);
    q[0] = nw * inv;
    q[1] = nx * inv;
    q[2] = ny * inv;
    q[3] = nz * inv;
}

static void column(float P[N][N], int i, float out[N])
{
    for (int a = 0; a < N; a++) {
        out[a] = P[a][i];
    }
}

/* ---- prediction ---------------------------------------------------------------------------- */

static void predict(S *s, const Pm *p, Wk *w, const float gyr[3], float dt)
{
    const float *b = s->bias_est;
    float wx = gyr[0] - b[0], wy = gyr[1] - b[1], wz = gyr[2] - b[2];
    integrate(s->d.q, wx, wy, wz, dt);
    float(*R)[3] = w->rot, (*P)[N] = s->P, (*B)[3] = w->bmat, (*T)[3] = w->tmat;
    rotation(s->d.q, R);
    for (int i = 0; i < 3; i++) {
        float a0 = R[i][0] * dt, a1 = R[i][1] * dt, a2 = R[i][2] * dt;
        for (int j = 0; j < 3; j++) {
            B[i][j] = P[i][3 + j] - (a0 * P[3][3 + j] + a1 * P[4][3 + j] + a2 * P[5][3 + j]);
            T[i][j] = a0 * P[3][j] + a1 * P[4][j] + a2 * P[5][j];
        }
    }
    for (int i = 0; i < 3; i++) {
        for (int j = i; j < 3; j++) {
            float ba = dt * (B[i][0] * R[j][0] + B[i][1] * R[j][1] + B[i][2] * R[j][2]);
            float v = P[i][j] - T[i][j] - ba;
            P[i][j] = v;
            P[j][i] = v;
        }
    }
    float qb = p->q_bias;
    float qtt = (p->q_gyr + p->q_rate * (wx * wx + wy * wy + wz * wz)) * dt;
    qtt += qb * dt * dt * dt / 3.0f;
    float qtb = 0.5f * qb * dt * dt;
    for (int i = 0; i < 3; i++) {
        P[i][i] += qtt;
        for (int j = 0; j < 3; j++) {
            float v = B[i][j] - qtb * R[i][j];
            P[i][3 + j] = v;
            P[3 + j][i] = v;
        }
        P[3 + i][3 + i] += qb * dt;
    }
}

/* ---- corrections --------------------------------------------------------------------------- */

static void fuse_unit(float P[N][N], float dx[N], int i, float innov, float r)
{
    float sv = P[i][i] + r;
    if (!(sv > 0.0f)) {
        return;
    }
    float u[N];
    column(P, i, u);
    float inv = 1.0f / sv;
    float e = innov - dx[i];
    for (int a = 0; a < N; a++) {
        float ka = u[a] * inv;
        dx[a] += ka * e;
        for (int b = a; b < N; b++) {
            float v = P[a][b] - ka * u[b];
            P[a][b] = v;
            P[b][a] = v;
        }
    }
}

static void turn(float v[3], float tx, float ty, float tz)
{
    float v0 = v[0], v1 = v[1], v2 = v[2];
    v[0] = v0 + ty * v2 - tz * v1;
    v[1] = v1 + tz * v0 - tx * v2;
    v[2] = v2 + tx * v1 - ty * v0;
}

static void inject(S *s, const Pm *p, float dx[N])
{
    float tx = dx[0], ty = dx[1], tz = dx[2];
    float *q = s->d.q;
    float w = q[0], x = q[1], y = q[2], z = q[3];
    float hx = 0.5f * tx, hy = 0.5f * ty, hz = 0.5f * tz;
    float nw = w - hx * x - hy * y - hz * z;
    float nx = x + hx * w + hy * z - hz * y;
    float ny = y - hx * z + hy * w + hz * x;
    float nz = z + hx * y - hy * x + hz * w;
    float inv = 1.0f / sqrtf(nw * nw + nx * nx + ny * ny + nz * nz);
    q[0] = nw * inv;
    q[1] = nx * inv;
    q[2] = ny * inv;
    q[3] = nz * inv;
    float clip = p->gyro_bias_clip_rad_s;
    for (int i = 0; i < 3; i++) {
        s->bias_est[i] = fw_clampf(s->bias_est[i] + dx[3 + i], -clip, clip);
    }
    turn(s->acc_lp1, tx, ty, tz);
    turn(s->acc_lp2, tx, ty, tz);
    float(*P)[N] = s->P;
    for (int j = 0; j < N; j++) {
        float p0 = P[0][j], p1 = P[1][j], p2 = P[2][j];
        P[0][j] = p0 + hy * p2 - hz * p1;
        P[1][j] = p1 + hz * p0 - hx * p2;
        P[2][j] = p2 + hx * p1 - hy * p0;
    }
    for (int i = 0; i < N; i++) {
        float p0 = P[i][0], p1 = P[i][1], p2 = P[i][2];
        P[i][0] = p0 + hy * p2 - hz * p1;
        P[i][1] = p1 + hz * p0 - hx * p2;
        P[i][2] = p2 + hx * p1 - hy * p0;
    }
    for (int i = 0; i < N; i++) {
        dx[i] = 0.0f;
    }
}

static void low_pass2(float l1[3], float l2[3], float al, float ax, float ay, float az)
{
    if (l2[0] == 0.0f && l2[1] == 0.0f && l2[2] == 0.0f) {
        l1[0] = l2[0] = ax;
        l1[1] = l2[1] = ay;
        l1[2] = l2[2] = az;
    }
    l1[0] += al * (ax - l1[0]);
    l1[1] += al * (ay - l1[1]);
    l1[2] += al * (az - l1[2]);
    l2[0] += al * (l1[0] - l2[0]);
    l2[1] += al * (l1[1] - l2[1]);
    l2[2] += al * (l1[2] - l2[2]);
}

static void fuse_tilt(float P[N][N], float dx[N], float z0, float z1, float r)
{
    float u[N], v[N];
    column(P, 0, u);
    column(P, 1, v);
    float s00 = u[0] + r, s01 = u[1], s11 = v[1] + r;
    float det = s00 * s11 - s01 * s01;
    if (!(det > 0.0f && s00 > 0.0f)) {
        return;
    }
    float i00 = s11 / det, i01 = -s01 / det, i11 = s00 / det;
    float e0 = z0 - dx[0], e1 = z1 - dx[1];
    for (int a = 0; a < N; a++) {
        float ka0 = u[a] * i00 + v[a] * i01;
        float ka1 = u[a] * i01 + v[a] * i11;
        dx[a] += ka0 * e0 + ka1 * e1;
        for (int b = a; b < N; b++) {
            float wv = P[a][b] - ka0 * u[b] - ka1 * v[b];
            P[a][b] = wv;
            P[b][a] = wv;
        }
    }
}

static bool update_tilt(S *s, const Pm *p, Wk *w, const float acc[3], float dt)
{
    float a[3];
    rot(w->rot, acc[0], acc[1], acc[2], a);
    float a2 = a[0] * a[0] + a[1] * a[1] + a[2] * a[2];
    if (a2 == 0.0f || fabsf(sqrtf(a2) - p->c.gravity_m_s2) > p->acc_shock_m_s2) {
        return false;
    }
    low_pass2(s->acc_lp1, s->acc_lp2, s->alpha_acc, a[0], a[1], a[2]);
    const float *l = s->acc_lp2;
    float inv = 1.0f / sqrtf(l[0] * l[0] + l[1] * l[1] + l[2] * l[2]);
    float vx = l[0] * inv, vy = l[1] * inv, vz = l[2] * inv;
    float sn = sqrtf(vx * vx + vy * vy);
    float c = sn > 1e-12f ? atan_(sn, -vz) / sn : 1.0f;
    float z0 = -vy * c, z1 = vx * c;
    float e2 = z0 * z0 + z1 * z1;
    s->d.acc_innov_sq = e2;
    float r = p->r_tilt;
    if (p->tilt_adapt_gain > 0.0f) {
        /* Mehra: the innovation's variance less the prediction's share is the measurement's */
        float ex = e2 - s->P[0][0] - s->P[1][1];
        float lp = s->tilt_innov_lp;
        lp += s->alpha_tadapt * ((ex > 0.0f ? ex : 0.0f) - lp);
        s->tilt_innov_lp = lp;
        r += p->tilt_adapt_gain * p->acc_tau_s * lp;
    }
    fuse_tilt(s->P, w->dx, z0, z1, r / dt);
    return true;
}

/* (innovation, tan dip); tan dip NaN for a vertical field */
static float heading_innovation(const float dx[N], float mx, float my, float mz, float *t)
{
    float h2 = mx * mx + my * my;
    if (h2 < 1e-30f) {
        *t = NAN;
        return 0.0f;
    }
    *t = mz / sqrtf(h2);
    float innov = -atan_(my, mx);
    if (innov > FW_PI) {
        innov -= 2.0f * FW_PI;
    } else if (innov < -FW_PI) {
        innov += 2.0f * FW_PI;
    }
    return innov - (dx[2] - *t * dx[0]);
}

static void update_heading(S *s, const Pm *p, Wk *w, float mx, float my, float mz, float r)
{
    float(*P)[N] = s->P;
    float *dx = w->dx;
    float t;
    float innov = heading_innovation(dx, mx, my, mz, &t);
    if (!isfinite(t)) {
        return;
    }
    s->d.mag_innov_sq = innov * innov;
    float u[N];
    for (int a = 0; a < N; a++) {
        u[a] = P[a][2] - t * P[a][0];
    }
    float sv = u[2] - t * u[0] + r;
    if (!(sv > 0.0f)) {
        return;
    }
    float inv = 1.0f / sv;
    float k2 = u[2] * inv;
    if (!p->mag_updates_gyro) {
        static const int others[5] = {0, 1, 3, 4, 5};
        dx[2] += k2 * innov;
        for (int m = 0; m < 5; m++) {
            int a = others[m];
            float v = P[a][2] - u[a] * k2;
            P[a][2] = v;
            P[2][a] = v;
        }
        P[2][2] += sv * k2 * k2 - 2.0f * k2 * u[2];
        return;
    }
    float k[N] = {0.0f, 0.0f, k2, u[3] * inv, u[4] * inv, u[5] * inv};
    for (int a = 0; a < N; a++) {
        dx[a] += k[a] * innov;
    }
    for (int a = 0; a < N; a++) {
        for (int b = a; b < N; b++) {
            float v = P[a][b] - k[a] * u[b] - u[a] * k[b] + sv * k[a] * k[b];
            P[a][b] = v;
            P[b][a] = v;
        }
    }
}

static float mag_disturbance(S *s, const Pm *p, float norm, float dip, float rate, float dt)
{
    float am = s->alpha_mag, ar = s->alpha_ref;
    float *cur = s->mag_cur, *ref = s->mag_ref, *cand = s->mag_cand, *tim = s->mag_times;
    float n, d;
    if (cur[2] == 0.0f) {
        n = norm;
        d = dip;
        cur[2] = 1.0f;
    } else {
        n = cur[0] + am * (norm - cur[0]);
        d = cur[1] + am * (dip - cur[1]);
    }
    cur[0] = n;
    cur[1] = d;
    float ntol = p->mag_norm_tol, dtol = p->dip_tol;
    float rn = ref[0], rd = ref[1];
    float cn = cand[0], cd = cand[1], ct = cand[2];
    float tu = tim[0], tr = tim[1], dis = tim[2];
    if (ref[2] == 0.0f) {
        rn = cn = n;
        rd = cd = d;
        ref[2] = 1.0f;
    }
    if (fabsf(n - rn) < ntol * rn && fabsf(d - rd) < dtol) {
        tu += dt;
        if (tu >= p->mag_min_undisturbed_s) {
            dis = 0.0f;
            rn += ar * (n - rn);
            rd += ar * (d - rd);
        }
    } else {
        tu = 0.0f;
        dis = 1.0f;
    }
    if (fabsf(n - cn) < ntol * cn && fabsf(d - cd) < dtol) {
        if (rate >= p->mag_new_min_rate_rad_s) {
            ct += dt;
        }
        cn += ar * (n - cn);
        cd += ar * (d - cd);
        if (dis != 0.0f && ct >= p->mag_new_field_s) {
            rn = cn;
            rd = cd;
            dis = 0.0f;
            tu = p->mag_min_undisturbed_s;
        }
    } else {
        cn = n;
        cd = d;
        ct = 0.0f;
    }
    float out = 1.0f;
    if (dis != 0.0f) {
        if (tr <= p->mag_max_reject_s) {
            tr += dt;
            out = 0.0f;
        } else {
            out = p->reject_f2;
        }
    } else {
        tr = fmaxf(tr - p->reject_f2 * dt, 0.0f);
    }
    ref[0] = rn;
    ref[1] = rd;
    cand[0] = cn;
    cand[1] = cd;
    cand[2] = ct;
    tim[0] = tu;
    tim[1] = tr;
    tim[2] = dis;
    return out;
}

static bool rest_update(S *s, const Pm *p, Wk *w, const float gyr[3], const float acc[3],
                        float dt)
{
    float *g = s->rest_gyr, *a = s->rest_acc, *fg = s->rest_fast[0], *fa = s->rest_fast[1];
    if (a[0] == 0.0f && a[1] == 0.0f && a[2] == 0.0f) {
        for (int i = 0; i < 3; i++) {
            g[i] = fg[i] = gyr[i];
            a[i] = fa[i] = acc[i];
        }
    }
    float ar = s->alpha_rest, af = s->alpha_rest_fast, dg = 0.0f, da = 0.0f;
    for (int i = 0; i < 3; i++) {
        g[i] += ar * (gyr[i] - g[i]);
        a[i] += ar * (acc[i] - a[i]);
        fg[i] += af * (gyr[i] - fg[i]);
        fa[i] += af * (acc[i] - fa[i]);
        dg += (fg[i] - g[i]) * (fg[i] - g[i]);
        da += (fa[i] - a[i]) * (fa[i] - a[i]);
    }
    float clip = p->gyro_bias_clip_rad_s;
    if (dg >= p->rest_g2 || da >= p->rest_a2 || fabsf(g[0]) > clip || fabsf(g[1]) > clip ||
        fabsf(g[2]) > clip) {
        s->rest_time = 0.0f;
        return false;
    }
    s->rest_time += dt;
    if (s->rest_time < p->rest_detect_min_s) {
        return false;
    }
    float r = p->q_gyr * p->rest_bf2 / dt;
    for (int i = 0; i < 3; i++) {
        fuse_unit(s->P, w->dx, 3 + i, gyr[i] - s->bias_est[i], r);
    }
    return true;
}

static bool mag_quiet(const S *s, const Pm *p)
{
    const float *cur = s->mag_cur, *ref = s->mag_ref;
    return fabsf(cur[0] - ref[0]) < 0.5f * p->mag_norm_tol * ref[0] &&
           fabsf(cur[1] - ref[1]) < 0.5f * p->dip_tol;
}

static void estimate_delay(S *s, const Pm *p, const float R[3][3], const float mag[3], float ex,
                           float ey, float ez)
{
    float norm = sqrtf(mag[0] * mag[0] + mag[1] * mag[1] + mag[2] * mag[2]);
    float m[3];
    rot(R, mag[0] / norm, mag[1] / norm, mag[2] / norm, m);
    float mx = m[0], my = m[1], mz = m[2];
    float gx = my * ez - mz * ey, gy = mz * ex - mx * ez, gz = mx * ey - my * ex;
    float a = s->alpha_dl[0], f = s->alpha_dl[1];
    float *lm = s->dl_m, *lg = s->dl_g, *sums = s->dl_sums;
    if (lm[0] == 0.0f && lm[1] == 0.0f && lm[2] == 0.0f) {
        lm[0] = mx;
        lm[1] = my;
        lm[2] = mz;
    }
    lm[0] += a * (mx - lm[0]);
    lm[1] += a * (my - lm[1]);
    lm[2] += a * (mz - lm[2]);
    lg[0] += a * (gx - lg[0]);
    lg[1] += a * (gy - lg[1]);
    lg[2] += a * (gz - lg[2]);
    float e0 = mx - lm[0], e1 = my - lm[1], e2 = mz - lm[2];
    float h0 = gx - lg[0], h1 = gy - lg[1], h2 = gz - lg[2];
    sums[0] += f * (-(e0 * h0 + e1 * h1 + e2 * h2) - sums[0]);
    sums[1] += f * ((h0 * h0 + h1 * h1 + h2 * h2) - sums[1]);
    float d = sums[0] / (sums[1] + p->delay_w * f);
    float lim = p->mag_delay_max_s;
    s->mag_delay_est_s = fminf(lim, fmaxf(-lim, d));
}

static uint32_t magnetometer(S *s, const Pm *p, Wk *w, const float gyr[3], const float mag[3],
                             float dt)
{
    const float *b = s->bias_est;
    float wx = gyr[0] - b[0], wy = gyr[1] - b[1], wz = gyr[2] - b[2];
    float m0 = mag[0], m1 = mag[1], m2 = mag[2];
    float d = s->mag_delay_est_s;
    if (d != 0.0f) {
        float c0 = m1 * wz - m2 * wy, c1 = m2 * wx - m0 * wz, c2 = m0 * wy - m1 * wx;
        float e0 = c1 * wz - c2 * wy, e1 = c2 * wx - c0 * wz, e2 = c0 * wy - c1 * wx;
        float h = 0.5f * d * d;
        m0 = m0 + d * c0 + h * e0;
        m1 = m1 + d * c1 + h * e1;
        m2 = m2 + d * c2 + h * e2;
    }
    float(*R)[3] = w->rot;
    float me[3];
    rot(R, m0, m1, m2, me);
    float norm = sqrtf(me[0] * me[0] + me[1] * me[1] + me[2] * me[2]);
    float dip = asinf(fw_clampf(me[2] / norm, -1.0f, 1.0f));
    float rate = sqrtf(wx * wx + wy * wy + wz * wz);
    float f2 = mag_disturbance(s, p, norm, dip, rate, dt);
    if (f2 == 0.0f) {
        return FW_F_MAG_DISTURBED;
    }
    if (p->mag_delay_adapt_s > 0.0f && mag_quiet(s, p)) {
        float e[3];
        rot(R, wx, wy, wz, e);
        estimate_delay(s, p, (const float(*)[3])R, mag, e[0], e[1], e[2]);
    }
    update_heading(s, p, w, me[0], me[1], me[2], f2 * p->r_head / dt);
    return f2 == 1.0f ? 0u : (uint32_t)FW_F_MAG_DISTURBED;
}

/* ---- the two functions the driver calls ------------------------------------------------------ */

static void eskf_init(void *vs, const void *vp, void *vw, const float q[4],
                      const float acc_mean[3], const float mag_mean[3], bool has_mag)
{
    S *s = vs;
    const Pm *p = vp;
    Wk *w = vw;
    memset(s->P, 0, sizeof(s->P));
    memset(w->dx, 0, sizeof(w->dx));
    float *vecs[] = {s->acc_lp1, s->acc_lp2, s->mag_ref, s->mag_cur, s->mag_cand,
                     s->mag_times, s->rest_gyr, s->rest_acc, s->dl_m, s->dl_g};
    for (unsigned k = 0; k < sizeof(vecs) / sizeof(vecs[0]); k++) {
        vecs[k][0] = vecs[k][1] = vecs[k][2] = 0.0f;
    }
    s->dl_sums[0] = s->dl_sums[1] = 0.0f;
    memset(s->rest_fast, 0, sizeof(s->rest_fast));
    s->rest_time = 0.0f;
    s->tilt_innov_lp = 0.0f;
    s->mag_delay_est_s = 0.0f;
    s->coef_dt = 0.0f;
    memmove(s->d.q, q, sizeof(s->d.q)); /* bias_est is kept */
    s->P[0][0] = p->var_tilt0;
    s->P[1][1] = p->var_tilt0;
    s->P[2][2] = has_mag ? p->var_head0 : FW_PI * FW_PI;
    float var_b = p->var_bias0;
    if (s->d.rest_bias_t > 0.0f) {
        var_b = fminf(var_b, fmaxf(p->q_gyr / s->d.rest_bias_t, p->var_bias_rest));
    }
    for (int i = 3; i < N; i++) {
        s->P[i][i] = var_b;
    }
    if (has_mag) {
        float n = fw_norm3(mag_mean), na = fw_norm3(acc_mean);
        if (n > 0.0f && na > 0.0f) {
            float sd = -(mag_mean[0] * acc_mean[0] + mag_mean[1] * acc_mean[1] +
                         mag_mean[2] * acc_mean[2]) / (n * na);
            float dip = asinf(fw_clampf(sd, -1.0f, 1.0f));
            s->mag_ref[0] = n;
            s->mag_ref[1] = dip;
            s->mag_ref[2] = 1.0f;
            s->mag_cand[0] = n;
            s->mag_cand[1] = dip;
        }
    }
}

static uint32_t eskf_update(void *vs, const void *vp, void *vw, const float gyr[3],
                            const float acc[3], const float mag[3], bool use_mag, float dt)
{
    S *s = vs;
    const Pm *p = vp;
    Wk *w = vw;
    coefficients(s, p, dt);
    uint32_t flags = 0;
    predict(s, p, w, gyr, dt);
    rest_update(s, p, w, gyr, acc, dt);
    if (!update_tilt(s, p, w, acc, dt)) {
        flags |= FW_F_ACC_REJECTED;
    }
    if (use_mag) {
        flags |= magnetometer(s, p, w, gyr, mag, dt);
    } else {
        flags |= FW_F_NO_MAG;
    }
    inject(s, p, w->dx);
    return flags;
}

const fw_variant_ops_t ESKF_OPS = {eskf_init, eskf_update};
