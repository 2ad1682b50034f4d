/*
 * Host-side driver of the firmware's frame encoder, for tests and for making captures.
 *
 *   frame_cli < input.txt > frames.bin
 *   frame_cli --crc-check            prints the CRC of "123456789" in hex (29b1)
 *
 * Each input line holds 15 decimal integers:
 *   node seq t_dev_us ax ay az temp gx gy gz mx my mz flags fs
 * (counts as the chips report them; magnetometer in X, Y, Z order). The program lays the counts out
 * as the chips' registers (MPU6050 big-endian; HMC5883L X, Z, Y big-endian, or, when flags has the
 * QMC bit, QMC5883L X, Y, Z little-endian passed through hmcs_qmc_to_slots) and writes one frame per line.
 * Build: gcc -std=c99 -O2 -Wall -Wextra -I../hmcs_node frame_cli.c ../hmcs_node/hmcs_frame.c -o frame_cli
 */
#include <stdio.h>
#include <string.h>

#include "hmcs_frame.h"

static void put_be16(uint8_t *p, long v)
{
    uint16_t u = (uint16_t)(v & 0xFFFF);
    p[0] = (uint8_t)(u >> 8);
    p[1] = (uint8_t)(u & 0xFFu);
}

static void put_le16(uint8_t *p, long v)
{
    uint16_t u = (uint16_t)(v & 0xFFFF);
    p[0] = (uint8_t)(u & 0xFFu);
    p[1] = (uint8_t)(u >> 8);
}

int main(int argc, char **argv)
{
    if (argc > 1 && strcmp(argv[1], "--crc-check") == 0) {
        const char *check = "123456789";
        printf("%04x\n", hmcs_crc16_ccitt_false((const uint8_t *)check, strlen(check), 0xFFFFu));
        return 0;
    }
    long v[15];
    int line = 0;
    for (;;) {
        int n = 0;
        for (; n < 15; n++) {
            if (scanf("%ld", &v[n]) != 1) break;
        }
        if (n == 0) break;
        line++;
        if (n != 15) {
            fprintf(stderr, "frame_cli: line %d: expected 15 integers, got %d\n", line, n);
            return 2;
        }
        uint8_t mpu[14], mag[6], frame[HMCS_IMU_FRAME_SIZE];
        for (int i = 0; i < 7; i++) put_be16(mpu + 2 * i, v[3 + i]);
        uint8_t flags = (uint8_t)v[13];
        if (flags & HMCS_FLAG_MAG_QMC) {
            uint8_t qmc[6];
            put_le16(qmc + 0, v[10]);
            put_le16(qmc + 2, v[11]);
            put_le16(qmc + 4, v[12]);
            hmcs_qmc_to_slots(qmc, mag);
        } else {
            put_be16(mag + 0, v[10]); /* X */
            put_be16(mag + 2, v[12]); /* Z */
            put_be16(mag + 4, v[11]); /* Y */
        }
        size_t len = hmcs_encode_imu_frame(frame, (uint8_t)v[0], (uint16_t)v[1], (uint32_t)v[2], mpu, mag, flags,
                                           (uint8_t)v[14]);
        if (fwrite(frame, 1, len, stdout) != len) return 1;
    }
    return 0;
}
