/* Types of the on-board turntable profile (the TN2 scenarios of services/ingest/sim.py). */
#ifndef FW_PROFILE_TYPES_H
#define FW_PROFILE_TYPES_H

#include <stdbool.h>

typedef enum {
    FW_MOTION_CONST = 0,      /* a: angle (deg) */
    FW_MOTION_RAMP = 1,       /* a: rate (deg/s) */
    FW_MOTION_SIN = 2,        /* a·sin(2π f t + phase), a in deg */
    FW_MOTION_AGGRESSIVE = 3  /* a·½(1 − cos 2π f_mod t)·sin(2π f t) */
} fw_motion_kind_t;

typedef struct {
    fw_motion_kind_t kind;
    float a;
    float f_hz;
    float phase;
    float f_mod;
} fw_motion_t;

typedef struct {
    const char *name;
    fw_motion_t axis[3]; /* table x (inner, roll), y (middle, pitch), z (outer, yaw) */
    bool magnet;
    float rest_s;
} fw_scenario_t;

#endif
