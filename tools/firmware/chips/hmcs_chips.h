/*
 * Register-level models of the MPU6050, HMC5883L and QMC5883L on one I2C bus, in C, for running the
 * node sketch: on the host (host/sim, against stand-ins for Arduino.h and Wire.h) and on a simulated
 * AVR (avr_sim, simavr's TWI). One model, two buses, so both runs see the same chips.
 *
 * They answer the registers the Python fakes in drivers/fakes answer, for what the sketch uses:
 *   MPU6050 (0x68): power-on sleep (PWR_MGMT_1 0x40), DEVICE_RESET reading back 1 for 20 ms and
 *     ignoring writes meanwhile, WHO_AM_I (configurable, for clones), sample rate from CONFIG.DLPF_CFG
 *     and SMPLRT_DIV, DATA_RDY in INT_STATUS when enabled in INT_ENABLE (cleared by reading it), the INT
 *     pin (a 50 us pulse per sample, or latched until INT_STATUS is read with LATCH_INT_EN), read-only
 *     data registers, self-clearing reset bits, I2C bypass (the magnetometer answers only while
 *     INT_PIN_CFG.I2C_BYPASS_EN = 1 and USER_CTRL.I2C_MST_EN = 0). The FIFO is not modelled.
 *   HMC5883L (0x1E): power-on CRA 0x10 CRB 0x20 MODE 0x01, identity "H43", continuous mode at the DO
 *     rate (first result after 2 / f), single mode (one result after 6 ms, then idle), X Z Y big-endian
 *     data, -4096 for a count outside -2048..2047, RDY cleared by a data read, LOCK until all six data
 *     registers are read (a result arriving meanwhile is held), the pointer wrapping 0x08 -> 0x03 and
 *     0x0C -> 0x00.
 *   QMC5883L (0x0D): CTRL1 mode / ODR, X Y Z little-endian data saturating at int16 with OVL, DOR when
 *     a result replaces unread data, DRDY and DOR cleared by a data read, identity 0x0C = 0x01,
 *     0x0D = 0xFF reading 0 until register 0x00 has been read once, SET/RESET period register.
 *
 * Register side effects of a read (INT_STATUS clear, HMC RDY clear and lock) apply as each byte is
 * read, so a sample that arrives later in the same transaction is neither lost nor torn; whether the
 * HMC's lock lifts (all six data registers read) and the QMC's DRDY/DOR clear are decided at the end of
 * the transaction, as the Python fakes decide them after each read call (during which their time
 * stands still). tests/test_firmware_chip_models.py runs one script on both and compares the bytes.
 * Time is in nanoseconds of the caller's clock (the AVR's cycle counter in avr_sim); chip clocks are
 * exact multiples of it. Data come from callbacks, so a run can feed any raw counts.
 */
#ifndef HMCS_CHIPS_H
#define HMCS_CHIPS_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define HMCS_MPU_ADDR 0x68u
#define HMCS_HMC_ADDR 0x1Eu
#define HMCS_QMC_ADDR 0x0Du
#define HMCS_NO_SAMPLE UINT64_MAX

typedef enum { HMCS_MAG_NONE = 0, HMCS_MAG_HMC = 1, HMCS_MAG_QMC = 2 } hmcs_mag_kind;

typedef struct {
    void *ctx;
    /* raw counts of MPU6050 sample k (0, 1, ... counted from the bus's creation, across resets):
     * ax ay az temp gx gy gz, as the data registers 0x3B..0x48 hold them */
    void (*mpu_counts)(void *ctx, uint32_t k, int16_t out[7]);
    /* raw counts of magnetometer measurement m, chip axes x y z; values outside the chip's range
     * become its overflow code (-4096 on the HMC5883L, saturation + OVL on the QMC5883L) */
    void (*mag_counts)(void *ctx, uint32_t m, int32_t out[3]);
    /* every register write the bus applies (optional) */
    void (*on_write)(void *ctx, uint8_t addr, uint8_t reg, uint8_t value);
} hmcs_chip_io;

typedef struct {
    uint8_t regs[128];
    uint8_t who_am_i;
    uint64_t reset_until_ns;
    uint64_t next_ns;      /* next sample instant, HMCS_NO_SAMPLE while asleep */
    uint64_t last_ns;      /* the latest sample instant (INT pin pulse start) */
    uint32_t k;            /* samples taken since hmcs_bus_init */
    uint64_t period_override_ns; /* 0: the period CONFIG and SMPLRT_DIV set; else this (rate sweeps) */
} hmcs_mpu;

typedef struct {
    uint8_t regs[13];
    uint64_t next_ns;
    int single;            /* a single measurement is pending */
    int locked;
    uint8_t data_read;     /* bit i: data register 3 + i read since the last unlock */
    int touched;           /* a data register was read in the transaction in progress */
    int have_pending;
    uint8_t pending[6];
    uint32_t m;
} hmcs_hmc;

typedef struct {
    uint8_t regs[14];
    uint64_t next_ns;
    int dummy_done;
    uint32_t m;
    int touched;           /* a data register was read in the transaction in progress */
    uint32_t m_at_read;    /* measurements taken when it was */
} hmcs_qmc;

typedef struct {
    hmcs_chip_io io;
    hmcs_mag_kind mag;
    int mpu_present;
    hmcs_mpu mpu;
    hmcs_hmc hmc;
    hmcs_qmc qmc;
    uint64_t now_ns;
    /* the transaction in progress */
    uint8_t sel;           /* addressed device (7-bit), 0 when none */
    int reading;
    int pointer_set;       /* in a write, the first byte sets the register pointer */
    uint8_t pointer[128];  /* register pointer per address */
    /* counters for the harness */
    uint32_t starts, naks, reads;
} hmcs_bus;

/* mag: which magnetometer sits behind the MPU6050's bypass; who_am_i: the MPU6050's WHO_AM_I (0x68 for
 * a genuine part); mpu_present: 0 makes 0x68 NAK as well (no sensor board). */
void hmcs_bus_init(hmcs_bus *b, hmcs_mag_kind mag, uint8_t who_am_i, int mpu_present, const hmcs_chip_io *io);

/* Bring every chip to time now_ns (ns, never decreasing): samples and measurements due meanwhile. */
void hmcs_bus_advance(hmcs_bus *b, uint64_t now_ns);

/* A START (or repeated START) with a 7-bit address: 1 when a device ACKs, 0 for a NAK. */
int hmcs_bus_start(hmcs_bus *b, uint8_t addr7, int read);
/* One byte written by the master: 1 for ACK. */
int hmcs_bus_write(hmcs_bus *b, uint8_t value);
/* One byte read by the master (the register at the pointer; the pointer moves on). */
uint8_t hmcs_bus_read(hmcs_bus *b);
/* A STOP: ends the transaction. */
void hmcs_bus_stop(hmcs_bus *b);

/* The next MPU6050 sample instant after now (ns), HMCS_NO_SAMPLE while it is asleep. */
uint64_t hmcs_mpu_next_sample_ns(const hmcs_bus *b);
/* The level of the MPU6050 INT pin at the bus's current time (active high, push-pull). */
int hmcs_mpu_int_level(const hmcs_bus *b);

#ifdef __cplusplus
}
#endif

#endif /* HMCS_CHIPS_H */
