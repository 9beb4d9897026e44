#include "protocol.h"

#include <string.h>

uint16_t fw_crc16(const uint8_t *data, size_t n)
{
    uint16_t crc = 0xFFFFu;
    for (size_t i = 0; i < n; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (int b = 0; b < 8; b++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

static uint8_t *put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v >> 8);
    p[1] = (uint8_t)v;
    return p + 2;
}

static uint8_t *put32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v >> 24);
    p[1] = (uint8_t)(v >> 16);
    p[2] = (uint8_t)(v >> 8);
    p[3] = (uint8_t)v;
    return p + 4;
}

/* Header (sync, LEN, TYPE, SEQ) in out[0..5]; the payload follows at out + 6. */
static uint8_t *header(fw_writer_t *wr, uint8_t *out, uint8_t type, size_t payload)
{
    out[0] = 0xA5u;
    out[1] = 0x5Au;
    out[2] = (uint8_t)(3u + payload);
    out[3] = type;
    put16(out + 4, wr->next_seq[type]);
    wr->next_seq[type] = (uint16_t)(wr->next_seq[type] + 1u);
    return out + 6;
}

static size_t finish(uint8_t *out, uint8_t *end)
{
    size_t body = (size_t)(end - (out + 2));
    put16(end, fw_crc16(out + 2, body));
    return body + 4u;
}

size_t fw_frame_imu(fw_writer_t *wr, uint8_t *out, uint32_t t_us,
                    const uint16_t words[FW_ADIS_BURST_WORDS])
{
    uint8_t *p = put32(header(wr, out, FW_TYPE_IMU, 4 + 2 * FW_ADIS_BURST_WORDS), t_us);
    for (int i = 0; i < FW_ADIS_BURST_WORDS; i++) {
        p = put16(p, words[i]);
    }
    return finish(out, p);
}

size_t fw_frame_encoder(fw_writer_t *wr, uint8_t *out, uint32_t t_us, const uint16_t counts[3])
{
    uint8_t *p = put32(header(wr, out, FW_TYPE_ENCODER, 4 + 6), t_us);
    for (int i = 0; i < 3; i++) {
        p = put16(p, counts[i]);
    }
    return finish(out, p);
}

size_t fw_frame_board_attitude(fw_writer_t *wr, uint8_t *out, uint32_t t_us, uint16_t imu_seq,
                               uint16_t flags, uint8_t filter, const float quat[4])
{
    uint8_t *p = put32(header(wr, out, FW_TYPE_BOARD_ATTITUDE, 4 + 2 + 2 + 1 + 16), t_us);
    p = put16(p, imu_seq);
    p = put16(p, flags);
    *p++ = filter;
    for (int i = 0; i < 4; i++) {
        uint32_t bits;
        memcpy(&bits, &quat[i], sizeof(bits));
        p = put32(p, bits);
    }
    return finish(out, p);
}
