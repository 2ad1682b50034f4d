/* HMCS node wire format v1 encoder (see hmcs_frame.h and docs/protocol.md). */
#include "hmcs_frame.h"

#include <string.h>

uint16_t hmcs_crc16_ccitt_false(const uint8_t *data, size_t len, uint16_t crc)
{
    for (size_t i = 0; i < len; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (int bit = 0; bit < 8; bit++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

uint8_t hmcs_pack_fs(uint8_t afs_sel, uint8_t fs_sel, uint8_t mag_gain)
{
    return (uint8_t)((afs_sel & 0x03u) | ((fs_sel & 0x03u) << 2) | ((mag_gain & 0x07u) << 4));
}

void hmcs_qmc_to_slots(const uint8_t qmc_regs[6], uint8_t slots[6])
{
    /* QMC: X_L X_H Y_L Y_H Z_L Z_H  ->  frame: X_H X_L Z_H Z_L Y_H Y_L */
    slots[0] = qmc_regs[1];
    slots[1] = qmc_regs[0];
    slots[2] = qmc_regs[5];
    slots[3] = qmc_regs[4];
    slots[4] = qmc_regs[3];
    slots[5] = qmc_regs[2];
}

size_t hmcs_encode_imu_frame(uint8_t out[HMCS_IMU_FRAME_SIZE], uint8_t node_id, uint16_t seq, uint32_t t_dev_us,
                             const uint8_t mpu_regs[14], const uint8_t mag_regs[6], uint8_t flags, uint8_t fs)
{
    out[0] = HMCS_SYNC0;
    out[1] = HMCS_SYNC1;
    out[2] = (uint8_t)((HMCS_VERSION << 4) | HMCS_TYPE_IMU);
    out[3] = HMCS_IMU_PAYLOAD_SIZE;
    out[4] = node_id;
    out[5] = (uint8_t)(seq & 0xFFu);
    out[6] = (uint8_t)(seq >> 8);
    out[7] = (uint8_t)(t_dev_us & 0xFFu);
    out[8] = (uint8_t)((t_dev_us >> 8) & 0xFFu);
    out[9] = (uint8_t)((t_dev_us >> 16) & 0xFFu);
    out[10] = (uint8_t)(t_dev_us >> 24);
    memcpy(out + 11, mpu_regs, 14);
    memcpy(out + 25, mag_regs, 6);
    out[31] = flags;
    out[32] = fs;
    uint16_t crc = hmcs_crc16_ccitt_false(out + 2, 31, 0xFFFFu);
    out[33] = (uint8_t)(crc & 0xFFu);
    out[34] = (uint8_t)(crc >> 8);
    return HMCS_IMU_FRAME_SIZE;
}
