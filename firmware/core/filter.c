#include "filter.h"

#include <string.h>

static const eskf_params_t ESKF_DEFAULT = ESKF_PARAMS_DEFAULT;
static const dcm_ext_params_t DCM_EXT_DEFAULT = DCM_EXT_PARAMS_DEFAULT;

bool fw_filter_reset(fw_filter_t *f, fw_filter_kind_t kind)
{
    memset(f, 0, sizeof(*f));
    f->kind = kind;
    switch (kind) {
    case FW_FILTER_ESKF:
        f->u.eskf.p = ESKF_DEFAULT;
        fw_driver_reset(&f->u.eskf.s.d);
        return true;
    case FW_FILTER_EKF_DCM_EXT:
        f->u.dcm.p = DCM_EXT_DEFAULT;
        fw_driver_reset(&f->u.dcm.s.d);
        return true;
    }
    return false;
}

static void copy_inputs(fw_driver_work_t *w, const float gyr[3], const float acc[3],
                        const float mag[3])
{
    memcpy(w->gyr_in, gyr, sizeof(w->gyr_in));
    memcpy(w->acc_in, acc, sizeof(w->acc_in));
    memcpy(w->mag_in, mag, sizeof(w->mag_in));
}

uint32_t fw_filter_update(fw_filter_t *f, const float gyr[3], const float acc[3],
                          const float mag[3], bool use_mag, float dt)
{
    static const float zero[3] = {0.0f, 0.0f, 0.0f};
    const float *m = use_mag ? mag : zero;
    uint32_t flags;
    switch (f->kind) {
    case FW_FILTER_ESKF:
        copy_inputs(&f->u.eskf.w.d, gyr, acc, m);
        flags = fw_driver_step(&ESKF_OPS, &f->u.eskf.s, &f->u.eskf.p, &f->u.eskf.w, use_mag, dt);
        f->u.eskf.s.d.flags = (int32_t)flags;
        return flags;
    case FW_FILTER_EKF_DCM_EXT:
        copy_inputs(&f->u.dcm.w.d, gyr, acc, m);
        flags = fw_driver_step(&DCM_EXT_OPS, &f->u.dcm.s, &f->u.dcm.p, &f->u.dcm.w, use_mag, dt);
        f->u.dcm.s.d.flags = (int32_t)flags;
        return flags;
    }
    return FW_F_HELD | FW_F_UNINITIALISED;
}

const float *fw_filter_quat(const fw_filter_t *f)
{
    return f->kind == FW_FILTER_ESKF ? f->u.eskf.s.d.q : f->u.dcm.s.d.q;
}

const char *fw_filter_name(fw_filter_kind_t kind)
{
    switch (kind) {
    case FW_FILTER_ESKF:
        return "eskf";
    case FW_FILTER_EKF_DCM_EXT:
        return "ekf_dcm_ext";
    }
    return "?";
}
