/*
 * Runs the node sketch (hmcs_node.ino) on the host against register-level models of an MPU6050 and an
 * HMC5883L (behind the MPU6050's I2C bypass, as on a GY-86/GY-87) or a QMC5883L, with simulated time.
 *
 *   sim <hmc|qmc|none> <frames> <start_us>   frames to stdout, register writes to stderr ("W aa rr vv")
 *
 * Chip data are simple functions of the sample index k (MPU6050) and measurement index m (magnetometer),
 * so a test can check every decoded value:
 *   MPU6050: ax = 100 + k % 50, ay = -200, az = 4096, temp = -1540 + k % 10, gx = k % 100 - 50, gy = 7, gz = -7
 *   HMC5883L (75 Hz): x = 200 + m % 20, y = -100 (-4096 when m == 10), z = -400
 *   QMC5883L (100 Hz): x = 3000 + m % 30, y = -1500, z = 600
 * Build: g++ -I. -I../../hmcs_node sim_main.cpp ../../hmcs_node/hmcs_frame.c -o sim
 */
#include <stdlib.h>
#include <string.h>

#include <vector>

#include "Arduino.h"
#include "Wire.h"

uint64_t sim_now_us = 0;
SimSerial Serial;
SimSerial Serial1;
TwoWire Wire;

static std::vector<uint8_t> link_out;
static int variant = 0; /* 0 hmc, 1 qmc, 2 none */

int SimSerial::availableForWrite() { return 64; }
size_t SimSerial::write(const uint8_t *data, size_t n)
{
    if (this == &Serial1) link_out.insert(link_out.end(), data, data + n);
    return n;
}

/* ---- MPU6050 ---- */
static uint8_t mpu[128];
static uint64_t mpu_next_us = 0;
static uint32_t mpu_k = 0;

static void mpu_reset()
{
    memset(mpu, 0, sizeof mpu);
    mpu[0x6B] = 0x40; /* asleep */
    mpu[0x75] = 0x68;
}

static void put_be(uint8_t *p, int v) { p[0] = (uint8_t)((v >> 8) & 0xFF); p[1] = (uint8_t)(v & 0xFF); }
static void put_le(uint8_t *p, int v) { p[0] = (uint8_t)(v & 0xFF); p[1] = (uint8_t)((v >> 8) & 0xFF); }

static void mpu_update()
{
    if (mpu[0x6B] & 0x40) { mpu_next_us = 0; return; } /* asleep: no samples */
    int dlpf = mpu[0x1A] & 0x07;
    uint64_t base_hz = (dlpf >= 1 && dlpf <= 6) ? 1000 : 8000;
    uint64_t period = 1000000ull * (1 + mpu[0x19]) / base_hz;
    if (mpu_next_us == 0) mpu_next_us = sim_now_us + period;
    while (sim_now_us >= mpu_next_us) {
        uint32_t k = mpu_k++;
        int v[7] = {100 + (int)(k % 50), -200, 4096, -1540 + (int)(k % 10), (int)(k % 100) - 50, 7, -7};
        for (int i = 0; i < 7; i++) put_be(mpu + 0x3B + 2 * i, v[i]);
        mpu[0x3A] |= 0x01; /* DATA_RDY_INT */
        mpu_next_us += period;
    }
}

/* ---- HMC5883L ---- */
static uint8_t hmc[13];
static uint64_t hmc_next_us = 0;
static uint32_t hmc_m = 0;

static void hmc_reset()
{
    memset(hmc, 0, sizeof hmc);
    hmc[0] = 0x10; hmc[1] = 0x20; hmc[2] = 0x01;
    hmc[10] = 'H'; hmc[11] = '4'; hmc[12] = '3';
}

static void hmc_update()
{
    static const uint32_t rate_mhz[8] = {750, 1500, 3000, 7500, 15000, 30000, 75000, 0}; /* milli-Hz */
    if ((hmc[2] & 0x03) != 0) { hmc_next_us = 0; return; } /* not continuous */
    uint32_t r = rate_mhz[(hmc[0] >> 2) & 0x07];
    if (r == 0) return;
    uint64_t period = 1000000000ull / r;
    if (hmc_next_us == 0) hmc_next_us = sim_now_us + 2 * period; /* first data after 2 / f */
    while (sim_now_us >= hmc_next_us) {
        uint32_t m = hmc_m++;
        int x = 200 + (int)(m % 20), y = (m == 10) ? -4096 : -100, z = -400;
        put_be(hmc + 3, x); put_be(hmc + 5, z); put_be(hmc + 7, y); /* X, Z, Y */
        hmc[9] |= 0x01; /* RDY */
        hmc_next_us += period;
    }
}

/* ---- QMC5883L ---- */
static uint8_t qmc[14];
static uint64_t qmc_next_us = 0;
static uint32_t qmc_m = 0;

static void qmc_update()
{
    static const uint32_t odr_hz[4] = {10, 50, 100, 200};
    if ((qmc[9] & 0x03) != 0x01) { qmc_next_us = 0; return; }
    uint64_t period = 1000000ull / odr_hz[(qmc[9] >> 2) & 0x03];
    if (qmc_next_us == 0) qmc_next_us = sim_now_us + period;
    while (sim_now_us >= qmc_next_us) {
        uint32_t m = qmc_m++;
        put_le(qmc + 0, 3000 + (int)(m % 30)); put_le(qmc + 2, -1500); put_le(qmc + 4, 600);
        qmc[6] |= 0x01; /* DRDY */
        qmc_next_us += period;
    }
}

static bool bypass_on() { return (mpu[0x37] & 0x02) && !(mpu[0x6A] & 0x20); }

static bool present(uint8_t addr)
{
    if (addr == 0x68) return true;
    if (addr == 0x1E) return variant == 0 && bypass_on();
    if (addr == 0x0D) return variant == 1 && bypass_on();
    return false;
}

static uint8_t *regs_of(uint8_t addr, int *size)
{
    if (addr == 0x68) { *size = (int)sizeof mpu; return mpu; }
    if (addr == 0x1E) { *size = (int)sizeof hmc; return hmc; }
    *size = (int)sizeof qmc;
    return qmc;
}

static uint8_t pointer[128];

static void bus_time(int bytes) { sim_now_us += 25 + 23ull * (uint64_t)bytes; } /* about 400 kHz */

static void update_all() { mpu_update(); hmc_update(); qmc_update(); }

static void reg_write(uint8_t addr, uint8_t reg, uint8_t v)
{
    fprintf(stderr, "W %02x %02x %02x\n", addr, reg, v);
    if (addr == 0x68 && reg == 0x6B && (v & 0x80)) { mpu_reset(); return; }
    int size;
    uint8_t *r = regs_of(addr, &size);
    if (reg < size) r[reg] = v;
}

static uint8_t reg_read(uint8_t addr, uint8_t reg)
{
    int size;
    uint8_t *r = regs_of(addr, &size);
    uint8_t v = reg < size ? r[reg] : 0;
    if (addr == 0x68 && reg == 0x3A) mpu[0x3A] = 0;        /* INT_STATUS clears on read */
    if (addr == 0x1E && reg == 0x08) hmc[9] &= (uint8_t)~0x01; /* RDY clears once all six are read */
    if (addr == 0x0D && reg == 0x05) qmc[6] &= (uint8_t)~0x03;
    return v;
}

void TwoWire::beginTransmission(uint8_t addr) { addr_ = addr; tx_len_ = 0; }

size_t TwoWire::write(uint8_t value)
{
    if (tx_len_ < sizeof tx_) tx_[tx_len_++] = value;
    return 1;
}

uint8_t TwoWire::endTransmission(bool)
{
    bus_time(1 + tx_len_);
    update_all();
    if (!present(addr_)) return 2; /* address NACK */
    if (tx_len_ == 0) return 0;
    uint8_t reg = tx_[0];
    for (uint8_t i = 1; i < tx_len_; i++) reg_write(addr_, (uint8_t)(reg + i - 1), tx_[i]);
    pointer[addr_] = reg;
    return 0;
}

uint8_t TwoWire::requestFrom(uint8_t addr, uint8_t n)
{
    bus_time(1 + n);
    update_all();
    rx_len_ = rx_pos_ = 0;
    if (!present(addr)) return 0;
    for (uint8_t i = 0; i < n && i < sizeof rx_; i++) rx_[rx_len_++] = reg_read(addr, pointer[addr]++);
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
    variant = strcmp(argv[1], "hmc") == 0 ? 0 : strcmp(argv[1], "qmc") == 0 ? 1 : 2;
    size_t frames = (size_t)strtoul(argv[2], NULL, 10);
    sim_now_us = strtoull(argv[3], NULL, 10);
    mpu_reset();
    hmc_reset();
    memset(qmc, 0, sizeof qmc);
    qmc[0x0C] = 0x01;
    qmc[0x0D] = 0xFF;
    setup();
    uint64_t limit = sim_now_us + 1000000ull * 60;
    while (link_out.size() < frames * HMCS_IMU_FRAME_SIZE && sim_now_us < limit) {
        loop();
        sim_now_us += 20; /* the loop's own time */
    }
    fwrite(link_out.data(), 1, link_out.size(), stdout);
    return 0;
}
