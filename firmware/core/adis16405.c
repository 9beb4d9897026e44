#include "adis16405.h"

#include "gen/profile_defs.h"

static float field14(uint16_t w)
{
    int32_t v = (int32_t)(w & 0x3FFFu);
    return (float)(v - ((v & 0x2000) << 1));
}

void fw_adis_decode(const uint16_t words[12], float gyr[3], float acc[3], float mag[3])
{
    const float g = FW_ADIS_GYRO_DPS * 0.0174532925199433f;
    const float a = FW_ADIS_ACCEL_MG * 1e-3f * FW_GRAVITY_M_S2;
    const float m = FW_ADIS_MAG_MGAUSS * 1e-3f;
    for (int i = 0; i < 3; i++) {
        gyr[i] = field14(words[1 + i]) * g;
        acc[i] = field14(words[4 + i]) * a;
        mag[i] = field14(words[7 + i]) * m;
    }
}
