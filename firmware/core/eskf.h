/* The eskf variant (services/estimate/variants/eskf.py) in float32. */
#ifndef FW_ESKF_H
#define FW_ESKF_H

#include "kernels.h"

extern const fw_variant_ops_t ESKF_OPS;

#endif
