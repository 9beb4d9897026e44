/* ADIS16405 burst words → SI values, as services/ingest/adis16405.py decodes them with its
 * default scales (gen/profile_defs.h): the board's filter reads what ingest reads. */
#ifndef FW_ADIS16405_H
#define FW_ADIS16405_H

#include <stdint.h>

/* gyro rad/s, accelerometer m/s² (specific force), magnetometer gauss */
void fw_adis_decode(const uint16_t words[12], float gyr[3], float acc[3], float mag[3]);

#endif
