/*
 * HMCS node wire format v1: the frame encoder shared by the node firmware and the host tests.
 * Layout (docs/protocol.md): sync A5 5A, ver<<4|type, length, node id, seq u16 LE, t_dev_us u32 LE,
 * MPU6050 registers 0x3B..0x48 verbatim, HMC5883L registers 0x03..0x08 verbatim (X, Z, Y big-endian),
 * flags, full-scale byte, CRC-16/CCITT-FALSE over bytes 2..32 (u16 LE). 35 bytes.
 */
#ifndef HMCS_FRAME_H
#define HMCS_FRAME_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define HMCS_SYNC0 0xA5u
#define HMCS_SYNC1 0x5Au
#define HMCS_VERSION 1u
#define HMCS_TYPE_IMU 1u
#define HMCS_IMU_PAYLOAD_SIZE 22u
#define HMCS_IMU_FRAME_SIZE 35u

#define HMCS_FLAG_MAG_FRESH 0x01u    /* a new magnetometer reading (HMC5883L status RDY) */
#define HMCS_FLAG_MAG_OVERFLOW 0x02u /* -4096 on an axis (HMC) or status OVL (QMC) */
#define HMCS_FLAG_FIFO_OVERFLOW 0x04u /* the MPU6050 FIFO overflowed since the last frame */
#define HMCS_FLAG_MAG_QMC 0x08u      /* the magnetometer is a QMC5883L */

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF (pass it as crc), no reflection, xorout 0.
 * Check value: "123456789" -> 0x29B1. */
uint16_t hmcs_crc16_ccitt_false(const uint8_t *data, size_t len, uint16_t crc);

/* The full-scale byte: [1:0] AFS_SEL, [3:2] FS_SEL, [6:4] HMC5883L GN (or QMC5883L RNG). */
uint8_t hmcs_pack_fs(uint8_t afs_sel, uint8_t fs_sel, uint8_t mag_gain);

/* QMC5883L data registers 0x00..0x05 (X, Y, Z little-endian) to the frame's X, Z, Y big-endian slots. */
void hmcs_qmc_to_slots(const uint8_t qmc_regs[6], uint8_t slots[6]);

/* Write one IMU frame into out (HMCS_IMU_FRAME_SIZE bytes); returns the frame size.
 * mpu_regs: the 14-byte burst read from ACCEL_XOUT_H (0x3B); mag_regs: 6 bytes from the HMC5883L's
 * DXRA (0x03), or hmcs_qmc_to_slots() output for a QMC5883L. */
size_t hmcs_encode_imu_frame(uint8_t out[HMCS_IMU_FRAME_SIZE], uint8_t node_id, uint16_t seq, uint32_t t_dev_us,
                             const uint8_t mpu_regs[14], const uint8_t mag_regs[6], uint8_t flags, uint8_t fs);

#ifdef __cplusplus
}
#endif

#endif /* HMCS_FRAME_H */
