/* Register-level MPU6050, HMC5883L and QMC5883L models on one I2C bus (see hmcs_chips.h). */
#include "hmcs_chips.h"

#include <string.h>

/* MPU6050 registers (MPU-6000/6050 register map rev 4.2) */
#define MPU_SMPLRT_DIV 0x19
#define MPU_CONFIG 0x1A
#define MPU_INT_PIN_CFG 0x37
#define MPU_INT_ENABLE 0x38
#define MPU_INT_STATUS 0x3A
#define MPU_DATA 0x3B
#define MPU_SIGNAL_PATH_RESET 0x68
#define MPU_USER_CTRL 0x6A
#define MPU_PWR_MGMT_1 0x6B
#define MPU_FIFO_COUNTH 0x72
#define MPU_WHO_AM_I 0x75
#define MPU_SLEEP 0x40
#define MPU_DEVICE_RESET 0x80
#define MPU_RESET_NS 20000000ull /* DEVICE_RESET reads back 1 this long (as drivers/fakes) */
#define MPU_INT_PULSE_NS 50000ull /* INT pulse without LATCH_INT_EN (RM, INT_PIN_CFG) */

/* HMC5883L */
#define HMC_CRA 0
#define HMC_CRB 1
#define HMC_MODE 2
#define HMC_DATA 3
#define HMC_STATUS 9
#define HMC_ID_A 10
#define HMC_SINGLE_NS 6000000ull

/* QMC5883L */
#define QMC_DATA 0
#define QMC_STATUS 6
#define QMC_CTRL1 9
#define QMC_CTRL2 10
#define QMC_ID_0C 12
#define QMC_CHIP_ID 13

/* ---- MPU6050 ---- */

static uint64_t mpu_period_ns(const hmcs_mpu *m)
{
    if (m->period_override_ns) return m->period_override_ns;
    int dlpf = m->regs[MPU_CONFIG] & 0x07;
    uint64_t base_hz = (dlpf >= 1 && dlpf <= 6) ? 1000u : 8000u; /* gyro output rate */
    return 1000000000ull * (1u + m->regs[MPU_SMPLRT_DIV]) / base_hz;
}

static void mpu_power_on(hmcs_mpu *m)
{
    memset(m->regs, 0, sizeof m->regs);
    m->regs[MPU_PWR_MGMT_1] = MPU_SLEEP;
    m->regs[MPU_WHO_AM_I] = m->who_am_i;
    m->next_ns = HMCS_NO_SAMPLE;
    m->last_ns = HMCS_NO_SAMPLE;
}

static void mpu_restart(hmcs_bus *b)
{
    hmcs_mpu *m = &b->mpu;
    m->next_ns = (m->regs[MPU_PWR_MGMT_1] & MPU_SLEEP) ? HMCS_NO_SAMPLE : b->now_ns + mpu_period_ns(m);
}

static void put_be16(uint8_t *p, int32_t v)
{
    p[0] = (uint8_t)(((uint32_t)v >> 8) & 0xFFu);
    p[1] = (uint8_t)((uint32_t)v & 0xFFu);
}

static void mpu_sample(hmcs_bus *b, uint64_t t)
{
    hmcs_mpu *m = &b->mpu;
    int16_t v[7] = {0, 0, 0, 0, 0, 0, 0};
    if (b->io.mpu_counts) b->io.mpu_counts(b->io.ctx, m->k, v);
    m->k++;
    for (int i = 0; i < 7; i++) put_be16(m->regs + MPU_DATA + 2 * i, v[i]);
    if (m->regs[MPU_INT_ENABLE] & 0x01) m->regs[MPU_INT_STATUS] |= 0x01; /* DATA_RDY_INT */
    m->last_ns = t;
}

static void mpu_advance(hmcs_bus *b)
{
    hmcs_mpu *m = &b->mpu;
    if (m->next_ns == HMCS_NO_SAMPLE) return;
    uint64_t period = mpu_period_ns(m);
    while (m->next_ns <= b->now_ns) {
        mpu_sample(b, m->next_ns);
        m->next_ns += period;
    }
}

static int mpu_read_only(uint8_t reg)
{
    return reg == MPU_WHO_AM_I || reg == MPU_INT_STATUS || reg == MPU_FIFO_COUNTH || reg == MPU_FIFO_COUNTH + 1 ||
           (reg >= MPU_DATA && reg < MPU_DATA + 14);
}

static void mpu_write(hmcs_bus *b, uint8_t reg, uint8_t v)
{
    hmcs_mpu *m = &b->mpu;
    if (b->now_ns < m->reset_until_ns || reg >= sizeof m->regs || mpu_read_only(reg)) return;
    if (reg == MPU_PWR_MGMT_1) {
        if (v & MPU_DEVICE_RESET) {
            mpu_power_on(m);
            m->reset_until_ns = b->now_ns + MPU_RESET_NS;
            return;
        }
        m->regs[reg] = v;
        mpu_restart(b);
        return;
    }
    if (reg == MPU_SIGNAL_PATH_RESET) { m->regs[reg] = 0; return; }
    if (reg == MPU_USER_CTRL) { m->regs[reg] = (uint8_t)(v & 0xF0u); return; } /* reset bits clear themselves */
    m->regs[reg] = v;
    if ((reg == MPU_CONFIG || reg == MPU_SMPLRT_DIV) && m->next_ns != HMCS_NO_SAMPLE) mpu_restart(b);
}

static uint8_t mpu_read(hmcs_bus *b, uint8_t reg)
{
    hmcs_mpu *m = &b->mpu;
    if (reg >= sizeof m->regs) return 0;
    if (reg == MPU_PWR_MGMT_1 && b->now_ns < m->reset_until_ns) return (uint8_t)(m->regs[reg] | MPU_DEVICE_RESET);
    return m->regs[reg];
}

static void mpu_after_read(hmcs_bus *b, uint8_t reg)
{
    /* INT_STATUS clears when read (or on any read with INT_RD_CLEAR); a sample after this byte sets it
     * again, even within the same transaction */
    if (reg == MPU_INT_STATUS || (b->mpu.regs[MPU_INT_PIN_CFG] & 0x10)) b->mpu.regs[MPU_INT_STATUS] = 0;
}

static int bypass_on(const hmcs_bus *b)
{
    return (b->mpu.regs[MPU_INT_PIN_CFG] & 0x02) && !(b->mpu.regs[MPU_USER_CTRL] & 0x20);
}

/* ---- HMC5883L ---- */

static const uint64_t hmc_period_ns[8] = {1333333333ull, 666666667ull, 333333333ull, 133333333ull,
                                          66666667ull, 33333333ull, 13333333ull, 0}; /* DO 0.75 .. 75 Hz */

static void hmc_measure(hmcs_bus *b)
{
    hmcs_hmc *h = &b->hmc;
    int32_t c[3] = {0, 0, 0};
    if (b->io.mag_counts) b->io.mag_counts(b->io.ctx, h->m, c);
    h->m++;
    for (int i = 0; i < 3; i++) {
        if (c[i] < -2048 || c[i] > 2047) c[i] = -4096;
    }
    uint8_t raw[6];
    put_be16(raw + 0, c[0]); /* X, Z, Y */
    put_be16(raw + 2, c[2]);
    put_be16(raw + 4, c[1]);
    if (h->locked) {
        memcpy(h->pending, raw, 6);
        h->have_pending = 1;
        return;
    }
    memcpy(h->regs + HMC_DATA, raw, 6);
    h->regs[HMC_STATUS] |= 0x01; /* RDY */
}

static void hmc_advance(hmcs_bus *b)
{
    hmcs_hmc *h = &b->hmc;
    if (h->next_ns == HMCS_NO_SAMPLE) return;
    if (h->single) {
        if (h->next_ns <= b->now_ns) {
            hmc_measure(b);
            h->single = 0;
            h->next_ns = HMCS_NO_SAMPLE;
            h->regs[HMC_MODE] = (uint8_t)((h->regs[HMC_MODE] & ~0x03u) | 0x03u); /* idle */
        }
        return;
    }
    uint64_t period = hmc_period_ns[(h->regs[HMC_CRA] >> 2) & 0x07];
    if (period == 0) return;
    while (h->next_ns <= b->now_ns) {
        hmc_measure(b);
        h->next_ns += period;
    }
}

static void hmc_write(hmcs_bus *b, uint8_t reg, uint8_t v)
{
    hmcs_hmc *h = &b->hmc;
    if (reg > HMC_MODE) return; /* data, status and identity are read-only */
    h->regs[reg] = v;
    if (reg != HMC_MODE) return;
    int md = v & 0x03;
    h->single = md == 1;
    if (md == 0) {
        uint64_t period = hmc_period_ns[(h->regs[HMC_CRA] >> 2) & 0x07];
        h->next_ns = b->now_ns + 2 * (period ? period : hmc_period_ns[4]);
    } else if (md == 1) {
        h->next_ns = b->now_ns + HMC_SINGLE_NS;
    } else {
        h->next_ns = HMCS_NO_SAMPLE;
    }
}

static uint8_t hmc_read(hmcs_bus *b, uint8_t reg)
{
    hmcs_hmc *h = &b->hmc;
    if (reg >= sizeof h->regs) return 0;
    if (reg == HMC_STATUS) return (uint8_t)((h->regs[HMC_STATUS] & 0x01u) | (h->locked ? 0x02u : 0u));
    return h->regs[reg];
}

static uint8_t hmc_next(uint8_t reg)
{
    if (reg == HMC_DATA + 5) return HMC_DATA;
    if (reg == HMC_ID_A + 2) return HMC_CRA;
    return (uint8_t)(reg + 1);
}

/* A data register read: RDY clears and the outputs lock at once (a measurement that arrives during the
 * read waits, so the six bytes stay one measurement); whether the lock lifts is decided when the read
 * transaction ends (hmc_end_read), over every data register read since the last unlock. */
static void hmc_after_read(hmcs_bus *b, uint8_t reg)
{
    hmcs_hmc *h = &b->hmc;
    if (reg < HMC_DATA || reg >= HMC_DATA + 6) return;
    h->regs[HMC_STATUS] &= (uint8_t)~0x01u;
    h->data_read |= (uint8_t)(1u << (reg - HMC_DATA));
    h->locked = 1;
    h->touched = 1;
}

static void hmc_end_read(hmcs_bus *b)
{
    hmcs_hmc *h = &b->hmc;
    if (!h->touched) return;
    h->touched = 0;
    if (h->data_read != 0x3F) return; /* some of the six not read yet: stays locked */
    h->data_read = 0;
    h->locked = 0;
    if (h->have_pending) { /* a measurement held meanwhile shows now */
        memcpy(h->regs + HMC_DATA, h->pending, 6);
        h->regs[HMC_STATUS] |= 0x01;
        h->have_pending = 0;
    }
}

/* ---- QMC5883L ---- */

static const uint64_t qmc_period_ns[4] = {100000000ull, 20000000ull, 10000000ull, 5000000ull}; /* 10..200 Hz */

static void qmc_power_on(hmcs_qmc *q)
{
    memset(q->regs, 0, sizeof q->regs);
    q->regs[QMC_ID_0C] = 0x01;
    q->regs[QMC_CHIP_ID] = 0xFF;
    q->dummy_done = 0;
    q->touched = 0;
    q->next_ns = HMCS_NO_SAMPLE;
}

static void qmc_measure(hmcs_bus *b)
{
    hmcs_qmc *q = &b->qmc;
    int32_t c[3] = {0, 0, 0};
    if (b->io.mag_counts) b->io.mag_counts(b->io.ctx, q->m, c);
    q->m++;
    uint8_t status = (uint8_t)(q->regs[QMC_STATUS] & ~0x02u);
    for (int i = 0; i < 3; i++) {
        if (c[i] < -32768 || c[i] > 32767) {
            c[i] = c[i] < 0 ? -32768 : 32767;
            status |= 0x02; /* OVL */
        }
        q->regs[QMC_DATA + 2 * i] = (uint8_t)((uint32_t)c[i] & 0xFFu);
        q->regs[QMC_DATA + 2 * i + 1] = (uint8_t)(((uint32_t)c[i] >> 8) & 0xFFu);
    }
    if (status & 0x01) status |= 0x04; /* DOR: unread data replaced */
    q->regs[QMC_STATUS] = (uint8_t)(status | 0x01u);
}

static void qmc_advance(hmcs_bus *b)
{
    hmcs_qmc *q = &b->qmc;
    if (q->next_ns == HMCS_NO_SAMPLE) return;
    uint64_t period = qmc_period_ns[(q->regs[QMC_CTRL1] >> 2) & 0x03];
    while (q->next_ns <= b->now_ns) {
        qmc_measure(b);
        q->next_ns += period;
    }
}

static void qmc_write(hmcs_bus *b, uint8_t reg, uint8_t v)
{
    hmcs_qmc *q = &b->qmc;
    if (reg <= QMC_STATUS + 2 || reg >= QMC_ID_0C) return; /* data, status, temperature, identity */
    if (reg == QMC_CTRL2 && (v & 0x80)) { qmc_power_on(q); return; } /* SOFT_RST */
    q->regs[reg] = v;
    if (reg == QMC_CTRL1) {
        q->next_ns = (v & 0x03) == 0x01 ? b->now_ns + qmc_period_ns[(v >> 2) & 0x03] : HMCS_NO_SAMPLE;
    }
}

static uint8_t qmc_read(hmcs_bus *b, uint8_t reg)
{
    hmcs_qmc *q = &b->qmc;
    if (reg >= sizeof q->regs) return 0;
    if ((reg == QMC_ID_0C || reg == QMC_CHIP_ID) && !q->dummy_done) return 0;
    return q->regs[reg];
}

static uint8_t qmc_next(const hmcs_bus *b, uint8_t reg)
{
    if (reg == QMC_STATUS && (b->qmc.regs[QMC_CTRL2] & 0x40)) return QMC_DATA; /* ROL_PNT */
    return (uint8_t)(reg + 1);
}

/* A data register read clears DRDY and DOR when the read transaction ends (so a STATUS byte later in
 * the same burst still shows them, as on the Python fake), unless a new measurement came meanwhile. */
static void qmc_after_read(hmcs_bus *b, uint8_t reg)
{
    hmcs_qmc *q = &b->qmc;
    if (reg == QMC_DATA) q->dummy_done = 1;
    if (reg < QMC_DATA + 6 && !q->touched) {
        q->touched = 1;
        q->m_at_read = q->m;
    }
}

static void qmc_end_read(hmcs_bus *b)
{
    hmcs_qmc *q = &b->qmc;
    if (!q->touched) return;
    q->touched = 0;
    if (q->m == q->m_at_read) q->regs[QMC_STATUS] &= (uint8_t)~0x05u; /* DRDY, DOR */
}

/* ---- the bus ---- */

void hmcs_bus_init(hmcs_bus *b, hmcs_mag_kind mag, uint8_t who_am_i, int mpu_present, const hmcs_chip_io *io)
{
    memset(b, 0, sizeof *b);
    if (io) b->io = *io;
    b->mag = mag;
    b->mpu_present = mpu_present;
    b->mpu.who_am_i = who_am_i;
    mpu_power_on(&b->mpu);
    static const uint8_t hmc_reset[13] = {0x10, 0x20, 0x01, 0, 0, 0, 0, 0, 0, 0, 'H', '4', '3'};
    memcpy(b->hmc.regs, hmc_reset, sizeof hmc_reset);
    b->hmc.next_ns = HMCS_NO_SAMPLE;
    qmc_power_on(&b->qmc);
}

void hmcs_bus_advance(hmcs_bus *b, uint64_t now_ns)
{
    if (now_ns > b->now_ns) b->now_ns = now_ns;
    mpu_advance(b);
    hmc_advance(b);
    qmc_advance(b);
}

static int present(const hmcs_bus *b, uint8_t addr)
{
    if (addr == HMCS_MPU_ADDR) return b->mpu_present;
    if (!b->mpu_present || !bypass_on(b)) return 0; /* the magnetometer sits on the MPU6050's aux bus */
    return (addr == HMCS_HMC_ADDR && b->mag == HMCS_MAG_HMC) || (addr == HMCS_QMC_ADDR && b->mag == HMCS_MAG_QMC);
}

int hmcs_bus_start(hmcs_bus *b, uint8_t addr7, int read)
{
    if (b->sel == HMCS_HMC_ADDR) hmc_end_read(b); /* a repeated START ends the read phase */
    if (b->sel == HMCS_QMC_ADDR) qmc_end_read(b);
    b->starts++; /* a START while a transfer is open is a repeated START: the pointer carries over */
    b->sel = 0;
    if (!present(b, addr7)) {
        b->naks++;
        return 0;
    }
    b->sel = addr7;
    b->reading = read;
    b->pointer_set = 0;
    return 1;
}

int hmcs_bus_write(hmcs_bus *b, uint8_t value)
{
    if (!b->sel || b->reading) return 0;
    uint8_t a = b->sel;
    if (!b->pointer_set) {
        b->pointer[a] = value;
        b->pointer_set = 1;
        return 1;
    }
    uint8_t reg = b->pointer[a];
    if (b->io.on_write) b->io.on_write(b->io.ctx, a, reg, value);
    if (a == HMCS_MPU_ADDR) {
        mpu_write(b, reg, value);
        b->pointer[a] = (uint8_t)(reg + 1);
    } else if (a == HMCS_HMC_ADDR) {
        hmc_write(b, reg, value);
        b->pointer[a] = hmc_next(reg);
    } else {
        qmc_write(b, reg, value);
        b->pointer[a] = qmc_next(b, reg);
    }
    return 1;
}

uint8_t hmcs_bus_read(hmcs_bus *b)
{
    if (!b->sel || !b->reading) return 0xFF; /* nobody drives SDA */
    uint8_t a = b->sel, reg = b->pointer[a], v;
    if (a == HMCS_MPU_ADDR) {
        v = mpu_read(b, reg);
        mpu_after_read(b, reg);
        b->pointer[a] = (uint8_t)(reg + 1);
    } else if (a == HMCS_HMC_ADDR) {
        v = hmc_read(b, reg);
        hmc_after_read(b, reg);
        b->pointer[a] = hmc_next(reg);
    } else {
        v = qmc_read(b, reg);
        qmc_after_read(b, reg);
        b->pointer[a] = qmc_next(b, reg);
    }
    b->reads++;
    return v;
}

void hmcs_bus_stop(hmcs_bus *b)
{
    if (b->sel == HMCS_HMC_ADDR) hmc_end_read(b);
    if (b->sel == HMCS_QMC_ADDR) qmc_end_read(b);
    b->sel = 0;
}

uint64_t hmcs_mpu_next_sample_ns(const hmcs_bus *b)
{
    return b->mpu_present ? b->mpu.next_ns : HMCS_NO_SAMPLE;
}

int hmcs_mpu_int_level(const hmcs_bus *b)
{
    const hmcs_mpu *m = &b->mpu;
    uint8_t cfg = m->regs[MPU_INT_PIN_CFG];
    int active;
    if (cfg & 0x20) { /* LATCH_INT_EN: held until cleared */
        active = (m->regs[MPU_INT_STATUS] & m->regs[MPU_INT_ENABLE]) != 0;
    } else {
        active = (m->regs[MPU_INT_ENABLE] & 0x01) && m->last_ns != HMCS_NO_SAMPLE &&
                 b->now_ns - m->last_ns < MPU_INT_PULSE_NS;
    }
    return (cfg & 0x80) ? !active : active; /* INT_LEVEL: active low */
}
