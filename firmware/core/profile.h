/* The on-board turntable profile for SENSOR=emulated: the TN2 scenarios of
 * services/ingest/sim.py (generated into gen/profile_defs.h), turned into the ADIS16405 burst
 * words and the encoder counters the real board would read. The motion, the lever arm, the
 * field and the magnet are the simulator's; the errors are its model's defaults (white noise,
 * bias and bias random walk, hard and soft iron) drawn from the board's own generator, without
 * the mounting misalignment. */
#ifndef FW_PROFILE_H
#define FW_PROFILE_H

#include <stdbool.h>
#include <stdint.h>

#include "protocol.h"

typedef struct {
    uint32_t t_us;
    uint16_t words[FW_ADIS_BURST_WORDS];
    uint16_t counts[3];       /* the 16-bit counters */
    float angles_rad[3];      /* table angles x, y, z (wrapped to ±180° for a turning axis) */
    float gyr[3], acc[3], mag[3]; /* the true sensor values: rad/s, m/s², gauss */
} fw_profile_sample_t;

typedef struct {
    int scenario;
    uint32_t rate_mhz;   /* the sample rate, mHz (819.2 Hz = 819200) */
    float duration_s;    /* the run the magnet window is a part of (TN2-M) */
    bool errors;
    uint64_t rng;
    float gyro_bias[3], accel_bias[3], hard_iron[3], soft_iron[3][3];
    float gyro_noise, accel_noise, mag_noise, gyro_walk, accel_walk;
} fw_profile_t;

/* false for an unknown scenario or a rate outside 1 Hz … 10 kHz */
bool fw_profile_init(fw_profile_t *pr, int scenario, uint32_t rate_mhz, float duration_s,
                     uint32_t seed, bool errors);
/* Sample k (its time is k / rate, rounded to the µs as the simulator does). */
void fw_profile_sample(fw_profile_t *pr, uint32_t k, fw_profile_sample_t *out);
/* k / rate in µs, rounded half to even (numpy.rint) */
uint64_t fw_profile_t_us(uint32_t rate_mhz, uint64_t k);
const char *fw_profile_name(int scenario);

#endif
