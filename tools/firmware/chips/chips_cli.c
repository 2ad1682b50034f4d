/*
 * Drives the chip models (hmcs_chips.c) from a script, so a test can run the same script against the
 * Python fakes (drivers/fakes) and compare every byte.
 *
 *   chips_cli <hmc|qmc|none> <who_am_i> < script
 *
 * Script lines: "t NS" (bring the chips to time NS, nanoseconds), "w ADDR REG V..." (one write
 * transaction: the register, then data bytes), "r ADDR REG N" (one transaction setting the register,
 * then a repeated START reading N bytes). Numbers in C notation (0x.. for hex). Each w prints "ok" or
 * "nak", each r the bytes in hex or "nak". Data: MPU6050 sample k, value i (ax ay az temp gx gy gz) is
 * (k * 7919 + i * 104729) % 65536 - 32768; magnetometer measurement m, axis i is
 * (m * 7919 + i * 104729) % 5000 - 2500 for the HMC5883L (a fifth out of range) and
 * % 80000 - 40000 for the QMC5883L (a sixth beyond int16).
 * Build: gcc -std=c99 -I. chips_cli.c hmcs_chips.c -o chips_cli
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "hmcs_chips.h"

static hmcs_bus bus;

static void mpu_counts(void *ctx, uint32_t k, int16_t out[7])
{
    (void)ctx;
    for (int i = 0; i < 7; i++) out[i] = (int16_t)((int32_t)(((uint64_t)k * 7919u + (uint64_t)i * 104729u) % 65536u) - 32768);
}

static void mag_counts(void *ctx, uint32_t m, int32_t out[3])
{
    (void)ctx;
    uint32_t span = bus.mag == HMCS_MAG_QMC ? 80000u : 5000u;
    for (int i = 0; i < 3; i++)
        out[i] = (int32_t)(((uint64_t)m * 7919u + (uint64_t)i * 104729u) % span) - (int32_t)(span / 2);
}

int main(int argc, char **argv)
{
    if (argc != 3) {
        fprintf(stderr, "usage: chips_cli <hmc|qmc|none> <who_am_i> < script\n");
        return 2;
    }
    hmcs_mag_kind mag = !strcmp(argv[1], "hmc") ? HMCS_MAG_HMC : !strcmp(argv[1], "qmc") ? HMCS_MAG_QMC : HMCS_MAG_NONE;
    hmcs_chip_io io = {NULL, mpu_counts, mag_counts, NULL};
    hmcs_bus_init(&bus, mag, (uint8_t)strtoul(argv[2], NULL, 0), 1, &io);
    char line[1024];
    int lineno = 0;
    while (fgets(line, sizeof line, stdin)) {
        lineno++;
        char *tok = strtok(line, " \t\r\n");
        if (!tok) continue;
        unsigned long v[40];
        int n = 0;
        char *arg;
        while (n < 40 && (arg = strtok(NULL, " \t\r\n"))) v[n++] = strtoul(arg, NULL, 0);
        if (!strcmp(tok, "t") && n == 1) {
            hmcs_bus_advance(&bus, (uint64_t)v[0]);
        } else if (!strcmp(tok, "w") && n >= 2) {
            int ok = hmcs_bus_start(&bus, (uint8_t)v[0], 0);
            for (int i = 1; ok && i < n; i++) ok = hmcs_bus_write(&bus, (uint8_t)v[i]);
            hmcs_bus_stop(&bus);
            puts(ok ? "ok" : "nak");
        } else if (!strcmp(tok, "r") && n == 3) {
            int ok = hmcs_bus_start(&bus, (uint8_t)v[0], 0) && hmcs_bus_write(&bus, (uint8_t)v[1]) &&
                     hmcs_bus_start(&bus, (uint8_t)v[0], 1);
            if (!ok) {
                hmcs_bus_stop(&bus);
                puts("nak");
                continue;
            }
            for (unsigned long i = 0; i < v[2]; i++) printf(i ? " %02x" : "%02x", hmcs_bus_read(&bus));
            hmcs_bus_stop(&bus);
            putchar('\n');
        } else {
            fprintf(stderr, "chips_cli: line %d: expected 't NS', 'w ADDR REG V...' or 'r ADDR REG N'\n", lineno);
            return 2;
        }
    }
    return 0;
}
