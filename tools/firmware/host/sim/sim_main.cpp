/*
 * Runs the node sketch (hmcs_node.ino) on the host against register-level models of an MPU6050 and an
 * HMC5883L (behind the MPU6050's I2C bypass, as on a GY-86/GY-87) or a QMC5883L, with simulated time.
 *
 *   sim <hmc|qmc|none> <frames> <start_us>   frames to stdout, register writes to stderr ("W aa rr vv")
 *
 * Chip data are simple functions of the sample index k (MPU6050) and measurement index m (magnetometer),
 * so a test can check every decoded value:
 *   MPU6050: ax = 100 + k % 50, ay = -200, az = 4096, temp = -1540 + k % 10, gx = k % 100 - 50, gy = 7, gz = -7
 *   HMC5883L (75 Hz): x = 200 + m % 20, y = -100 (out of range, so -4096, when m == 10), z = -400
 *   QMC5883L (100 Hz): x = 3000 + m % 30, y = -1500, z = 600
 * The chips are the register models in tools/firmware/chips (shared with the simavr harness, avr_sim).
 * Build: g++ -I. -I../../hmcs_node -I../../chips sim_main.cpp ../../hmcs_node/hmcs_frame.c ../../chips/hmcs_chips.c -o sim
 */
#include <stdlib.h>
#include <string.h>

#include <vector>

#include "Arduino.h"
#include "Wire.h"
#include "hmcs_chips.h"

uint64_t sim_now_us = 0;
SimSerial Serial;
SimSerial Serial1;
TwoWire Wire;

static std::vector<uint8_t> link_out;
static hmcs_bus bus; /* the chips: tools/firmware/chips/hmcs_chips.c, shared with avr_sim */

int SimSerial::availableForWrite() { return 64; }
size_t SimSerial::write(const uint8_t *data, size_t n)
{
    if (this == &Serial1) link_out.insert(link_out.end(), data, data + n);
    return n;
}

/* The chips' data as functions of the sample index (see the top of this file). */
static void mpu_counts(void *, uint32_t k, int16_t out[7])
{
    const int v[7] = {100 + (int)(k % 50), -200, 4096, -1540 + (int)(k % 10), (int)(k % 100) - 50, 7, -7};
    for (int i = 0; i < 7; i++) out[i] = (int16_t)v[i];
}

static void mag_counts(void *, uint32_t m, int32_t out[3])
{
    if (bus.mag == HMCS_MAG_QMC) {
        out[0] = 3000 + (int32_t)(m % 30); out[1] = -1500; out[2] = 600;
    } else {
        out[0] = 200 + (int32_t)(m % 20); out[1] = (m == 10) ? -5000 : -100; out[2] = -400; /* -5000: overflow */
    }
}

static void log_write(void *, uint8_t addr, uint8_t reg, uint8_t v) { fprintf(stderr, "W %02x %02x %02x\n", addr, reg, v); }

static void bus_time(int bytes) { sim_now_us += 25 + 23ull * (uint64_t)bytes; } /* about 400 kHz */

void TwoWire::beginTransmission(uint8_t addr) { addr_ = addr; tx_len_ = 0; }

size_t TwoWire::write(uint8_t value)
{
    if (tx_len_ < sizeof tx_) tx_[tx_len_++] = value;
    return 1;
}

uint8_t TwoWire::endTransmission(bool stop)
{
    bus_time(1 + tx_len_);
    hmcs_bus_advance(&bus, sim_now_us * 1000u);
    uint8_t result = 0;
    if (!hmcs_bus_start(&bus, addr_, 0)) {
        result = 2; /* address NACK */
    } else {
        for (uint8_t i = 0; i < tx_len_; i++) {
            if (!hmcs_bus_write(&bus, tx_[i])) { result = 3; break; }
        }
    }
    if (stop || result != 0) hmcs_bus_stop(&bus);
    return result;
}

uint8_t TwoWire::requestFrom(uint8_t addr, uint8_t n)
{
    bus_time(1 + n);
    hmcs_bus_advance(&bus, sim_now_us * 1000u);
    rx_len_ = rx_pos_ = 0;
    if (hmcs_bus_start(&bus, addr, 1)) {
        for (uint8_t i = 0; i < n && i < sizeof rx_; i++) rx_[rx_len_++] = hmcs_bus_read(&bus);
    }
    hmcs_bus_stop(&bus);
    return rx_len_;
}

int TwoWire::available() { return rx_len_ - rx_pos_; }
int TwoWire::read() { return rx_pos_ < rx_len_ ? rx_[rx_pos_++] : -1; }

#include "hmcs_node.ino"

int main(int argc, char **argv)
{
    if (argc != 4) {
        fprintf(stderr, "usage: sim <hmc|qmc|none> <frames> <start_us>\n");
        return 2;
    }
    hmcs_mag_kind mag = strcmp(argv[1], "hmc") == 0 ? HMCS_MAG_HMC : strcmp(argv[1], "qmc") == 0 ? HMCS_MAG_QMC
                                                                                                 : HMCS_MAG_NONE;
    size_t frames = (size_t)strtoul(argv[2], NULL, 10);
    sim_now_us = strtoull(argv[3], NULL, 10);
    hmcs_chip_io io = {NULL, mpu_counts, mag_counts, log_write};
    hmcs_bus_init(&bus, mag, HMCS_MPU_ADDR, 1, &io);
    hmcs_bus_advance(&bus, sim_now_us * 1000u);
    setup();
    uint64_t limit = sim_now_us + 1000000ull * 60;
    while (link_out.size() < frames * HMCS_IMU_FRAME_SIZE && sim_now_us < limit) {
        loop();
        sim_now_us += 20; /* the loop's own time */
    }
    fwrite(link_out.data(), 1, link_out.size(), stdout);
    return 0;
}
