/* The core's entry points for the host tests (tests/test_firmware_host.py, through ctypes):
 * thin wrappers that take doubles and arrays, so a whole trial runs in one call. */
#include <stddef.h>
#include <stdint.h>

#include "../core/filter.h"
#include "../core/profile.h"
#include "../core/protocol.h"

size_t fwh_frame_imu(uint16_t seq, uint32_t t_us, const uint16_t *words, uint8_t *out);
size_t fwh_frame_encoder(uint16_t seq, uint32_t t_us, const uint16_t *counts, uint8_t *out);
size_t fwh_frame_board_attitude(uint16_t seq, uint32_t t_us, uint16_t imu_seq, uint16_t flags,
                                uint8_t filter, const float *quat, uint8_t *out);
uint16_t fwh_crc16(const uint8_t *data, size_t n);
int fwh_run(int kind, int n, const double *gyr, const double *acc, const double *mag,
            int use_mag, const double *dts, double *q_out, int32_t *flags_out);
int fwh_profile(int scenario, int n, double rate_hz, uint32_t seed, int errors, double *truth,
                uint16_t *words, uint16_t *counts, uint32_t *t_us);

size_t fwh_frame_imu(uint16_t seq, uint32_t t_us, const uint16_t *words, uint8_t *out)
{
    fw_writer_t wr = {{0}};
    wr.next_seq[FW_TYPE_IMU] = seq;
    return fw_frame_imu(&wr, out, t_us, words);
}

size_t fwh_frame_encoder(uint16_t seq, uint32_t t_us, const uint16_t *counts, uint8_t *out)
{
    fw_writer_t wr = {{0}};
    wr.next_seq[FW_TYPE_ENCODER] = seq;
    return fw_frame_encoder(&wr, out, t_us, counts);
}

size_t fwh_frame_board_attitude(uint16_t seq, uint32_t t_us, uint16_t imu_seq, uint16_t flags,
                                uint8_t filter, const float *quat, uint8_t *out)
{
    fw_writer_t wr = {{0}};
    wr.next_seq[FW_TYPE_BOARD_ATTITUDE] = seq;
    return fw_frame_board_attitude(&wr, out, t_us, imu_seq, flags, filter, quat);
}

uint16_t fwh_crc16(const uint8_t *data, size_t n)
{
    return fw_crc16(data, n);
}

static fw_filter_t filter; /* no heap here either: one instance, reset per call */

/* The filter over n samples (rows of 3 doubles; mag ignored unless use_mag), NED; returns 0, or
 * -1 for an unknown kind. */
int fwh_run(int kind, int n, const double *gyr, const double *acc, const double *mag,
            int use_mag, const double *dts, double *q_out, int32_t *flags_out)
{
    if (!fw_filter_reset(&filter, (fw_filter_kind_t)kind)) {
        return -1;
    }
    for (int k = 0; k < n; k++) {
        float g[3], a[3], m[3] = {0.0f, 0.0f, 0.0f};
        for (int i = 0; i < 3; i++) {
            g[i] = (float)gyr[3 * k + i];
            a[i] = (float)acc[3 * k + i];
            if (use_mag) {
                m[i] = (float)mag[3 * k + i];
            }
        }
        flags_out[k] = (int32_t)fw_filter_update(&filter, g, a, m, use_mag != 0, (float)dts[k]);
        const float *q = fw_filter_quat(&filter);
        for (int i = 0; i < 4; i++) {
            q_out[4 * k + i] = q[i];
        }
    }
    return 0;
}

/* Samples 0 … n−1 of a scenario: truth rows (angles, gyr, acc, mag: 12 doubles), the burst
 * words (12), the counters (3), t_us; returns 0, or -1 for a bad scenario or rate. */
int fwh_profile(int scenario, int n, double rate_hz, uint32_t seed, int errors, double *truth,
                uint16_t *words, uint16_t *counts, uint32_t *t_us)
{
    fw_profile_t pr;
    uint32_t rate_mhz = (uint32_t)(rate_hz * 1000.0 + 0.5);
    if (!fw_profile_init(&pr, scenario, rate_mhz, (float)((double)n / rate_hz), seed,
                         errors != 0)) {
        return -1;
    }
    for (int k = 0; k < n; k++) {
        fw_profile_sample_t s;
        fw_profile_sample(&pr, (uint32_t)k, &s);
        for (int i = 0; i < 3; i++) {
            truth[12 * k + i] = s.angles_rad[i];
            truth[12 * k + 3 + i] = s.gyr[i];
            truth[12 * k + 6 + i] = s.acc[i];
            truth[12 * k + 9 + i] = s.mag[i];
            counts[3 * k + i] = s.counts[i];
        }
        for (int i = 0; i < FW_ADIS_BURST_WORDS; i++) {
            words[12 * k + i] = s.words[i];
        }
        t_us[k] = s.t_us;
    }
    return 0;
}
