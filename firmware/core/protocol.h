/* The board → PC framed protocol (docs/wire-protocol.md): sync A5 5A, LEN, TYPE, SEQ (per type),
 * payload, CRC-16/CCITT-FALSE; all fields big-endian. */
#ifndef FW_PROTOCOL_H
#define FW_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#define FW_TYPE_IMU 0x01u
#define FW_TYPE_ENCODER 0x02u
#define FW_TYPE_BOARD_ATTITUDE 0x03u
#define FW_N_TYPES 4

#define FW_FRAME_OVERHEAD 7u /* sync 2, LEN 1, TYPE 1, SEQ 2 … CRC 2, less TYPE+SEQ in LEN */
#define FW_IMU_FRAME_BYTES 36u
#define FW_ENCODER_FRAME_BYTES 18u
#define FW_BOARD_ATTITUDE_FRAME_BYTES 33u
#define FW_ADIS_BURST_WORDS 12

/* The per-type sequence numbers: the SEQ the next frame of each type gets. */
typedef struct {
    uint16_t next_seq[FW_N_TYPES];
} fw_writer_t;

uint16_t fw_crc16(const uint8_t *data, size_t n);

/* Each writes one whole frame into out (which holds at least the frame's size) and returns its
 * size in bytes; the frame takes its type's next SEQ. */
size_t fw_frame_imu(fw_writer_t *wr, uint8_t *out, uint32_t t_us,
                    const uint16_t words[FW_ADIS_BURST_WORDS]);
size_t fw_frame_encoder(fw_writer_t *wr, uint8_t *out, uint32_t t_us, const uint16_t counts[3]);
/* The board's own estimate of the IMU sample sent with SEQ imu_seq at t_us: the filter
 * (fw_filter_kind_t), its Flag bits, the body→NED quaternion [w, x, y, z] as IEEE-754 float32. */
size_t fw_frame_board_attitude(fw_writer_t *wr, uint8_t *out, uint32_t t_us, uint16_t imu_seq,
                               uint16_t flags, uint8_t filter, const float quat[4]);

#endif
