/* The board's attitude filter: one instance of a ported variant, as AttitudeFilter in
 * services/estimate/base.py (NED, the variant's default parameters). No heap: the caller owns
 * the struct. */
#ifndef FW_FILTER_H
#define FW_FILTER_H

#include <stdbool.h>
#include <stdint.h>

#include "dcm_ext.h"
#include "eskf.h"

typedef enum { FW_FILTER_ESKF = 1, FW_FILTER_EKF_DCM_EXT = 2 } fw_filter_kind_t;

typedef struct {
    fw_filter_kind_t kind;
    union {
        struct {
            eskf_state_t s;
            eskf_params_t p;
            eskf_work_t w;
        } eskf;
        struct {
            dcm_ext_state_t s;
            dcm_ext_params_t p;
            dcm_ext_work_t w;
        } dcm;
    } u;
} fw_filter_t;

/* Start again from the next valid sample with the variant's default parameters; false for an
 * unknown kind. */
bool fw_filter_reset(fw_filter_t *f, fw_filter_kind_t kind);
/* One sample: gyro rad/s, accelerometer m/s² (specific force), magnetometer (any unit) or
 * use_mag false, dt s. Returns the Flag bits (services/estimate/base.py Flag). */
uint32_t fw_filter_update(fw_filter_t *f, const float gyr[3], const float acc[3],
                          const float mag[3], bool use_mag, float dt);
/* The estimate: body→NED quaternion [w, x, y, z]. */
const float *fw_filter_quat(const fw_filter_t *f);
/* The variant's name as the Python side spells it ("eskf", "ekf_dcm_ext"). */
const char *fw_filter_name(fw_filter_kind_t kind);

#endif
