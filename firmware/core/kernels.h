/* The shared building blocks of the ported filters: a float32 port of
 * services/estimate/kernels.py (vector and quaternion algebra, TRIAD, the batched scalar Kalman
 * update, the magnetometer-delay ring, and the per-sample driver with its initial rest).
 * Function names are the Python ones with an fw_ prefix, so that a change there maps to one
 * here. Nothing allocates. */
#ifndef FW_KERNELS_H
#define FW_KERNELS_H

#include <stdbool.h>
#include <stdint.h>

#include "gen/filter_layout.h"

#define FW_PI 3.14159265358979f

float fw_norm3(const float v[3]);
void fw_normalize_quat(float q[4]);
float fw_normalize3(float v[3]);
void fw_cos_sin(float th, float *c, float *s);
void fw_rotate_row_by_rate(float c[3], float wx, float wy, float wz, float dt);
void fw_quat_from_rows(const float c1[3], const float c2[3], const float c3[3], float q[4]);
void fw_rows_from_quat(const float q[4], float c1[3], float c2[3], float c3[3]);
void fw_cross_into(const float a[3], const float b[3], float out[3]);
float fw_north_row(const float mag[3], const float c3[3], float c1[3]);
void fw_triad(const float acc[3], const float mag[3], bool use_mag, float q[4], float rows[3][3]);
float fw_clampf(float x, float lo, float hi);
/* the gain of a first-order low-pass of time constant tau over one step dt (1: none) */
float fw_lowpass_alpha(float dt, float tau);

/* The batched scalar measurement update (kernels.py): x (n), P (n×n), U and W (rows of n). */
void fw_gain_triple(float *x, int n, const float *P, float *U, float *W, int k0, int i, int j,
                    float z0, float z1, float z2, float r);
void fw_downdate(float *P, int n, const float *U, const float *W, int m);

/* The magnetometer-delay ring */
void fw_delay_push(float hist_gyr[][3], float *hist_dt, int32_t *head, int32_t *count,
                   const float gyr[3], float dt);
void fw_delay_compensate(const float hist_gyr[][3], const float *hist_dt, int32_t head,
                         int32_t count, float delay, const float mag[3], float out[3]);

/* A variant's two functions (as in base.Variant): ``s``, ``p``, ``w`` are its state, parameter
 * and scratch structs, each starting with the driver's (fw_driver_state_t d, ...). */
typedef struct {
    void (*init)(void *s, const void *p, void *w, const float q[4], const float acc_mean[3],
                 const float mag_mean[3], bool has_mag);
    uint32_t (*update)(void *s, const void *p, void *w, const float gyr[3], const float acc[3],
                       const float mag[3], bool use_mag, float dt);
} fw_variant_ops_t;

/* One sample from w->d.gyr_in, acc_in, mag_in (kernels.make_driver's ``step``): bad input held,
 * the initial rest, time jumps, the magnetometer delay; then the variant. Returns the flags. */
uint32_t fw_driver_step(const fw_variant_ops_t *ops, void *s, const void *p, void *w,
                        bool use_mag, float dt);
/* Forget everything (AttitudeFilter.reset without quat0). */
void fw_driver_reset(fw_driver_state_t *d);

#endif
