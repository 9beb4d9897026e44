/* The ekf_dcm_ext variant (services/estimate/variants/ekf_dcm_ext.py, dcm_rows.py) in float32. */
#ifndef FW_DCM_EXT_H
#define FW_DCM_EXT_H

#include "kernels.h"

extern const fw_variant_ops_t DCM_EXT_OPS;

#endif
