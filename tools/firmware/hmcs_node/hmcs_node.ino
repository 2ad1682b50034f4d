/*
 * HMCS reference node: MPU6050 + HMC5883L (or QMC5883L) at 100 Hz, HMCS node frames v1 over a serial link.
 *
 * Boards:
 *   - ESP32 (original, with Bluetooth Classic): frames go out over SPP with BluetoothSerial; pair the
 *     host with "hmcs-node-<id>" and bind it (sudo rfcomm bind 0 <MAC> 1 -> /dev/rfcomm0).
 *   - Any board with a spare hardware UART (Serial1: Leonardo, Mega, Pro Micro, STM32, RP2040) and an
 *     HC-05 on it; messages go to Serial (the USB console). Set the HC-05 to 115200 baud first (AT
 *     mode: AT+UART=115200,0,0): a frame stream needs 35 kbit/s. Define HMCS_LINK to use another port.
 *   - An AVR with one UART (Uno, Nano, Pro Mini: ATmega328P): the frames go on Serial, which it shares
 *     with the USB console, so the sketch prints no messages (they would corrupt the frame stream) and
 *     the HC-05 must be disconnected while uploading.
 * Wiring: MPU6050 SDA/SCL on the board's I2C pins (GY-521, GY-86, GY-87). On GY-86/GY-87 the HMC5883L
 * sits behind the MPU6050's auxiliary bus; this sketch enables the MPU6050's I2C bypass to reach it.
 * Optionally wire the MPU6050 INT pin and define HMCS_INT_PIN for interrupt-stamped samples; otherwise
 * the sketch polls the data-ready bit in INT_STATUS. Define HMCS_BUSY_PIN to have a pin high while a
 * sample is read and its frame queued (for a logic analyser, or the simulator's cycle count).
 *
 * WHO_AM_I other than 0x68: the sketch says so on the console and carries on, because many boards sold
 * as MPU6050 carry a register-compatible chip (MPU-6500 0x70, MPU-9250 0x71, clones 0x72, 0x98) whose
 * registers used here are the same; a chip that does not answer at all is retried every second.
 *
 * Register values follow the MPU-6000/6050 register map rev 4.2 and the HMC5883L/QMC5883L datasheets
 * (collected in docs/protocol.md and the project's sensor notes). Wire format: hmcs_frame.h.
 */
#include <Arduino.h>
#include <Wire.h>

#include "hmcs_frame.h"

/* ---- configuration ---- */
#ifndef HMCS_NODE_ID
#define HMCS_NODE_ID 1
#endif
#define GYRO_FS_SEL 3  /* 0..3: +-250/500/1000/2000 deg/s */
#define ACCEL_AFS_SEL 2 /* 0..3: +-2/4/8/16 g */
#define HMC_GAIN 1     /* GN 0..7; 1 = 1090 LSB/G, +-1.3 G */
#define QMC_RNG 1      /* 0 = +-2 G, 1 = +-8 G */
#define I2C_HZ 400000

#if defined(ARDUINO_ARCH_ESP32) && !defined(HMCS_LINK)
#include "BluetoothSerial.h"
static BluetoothSerial SerialBT;
#define HMCS_LINK SerialBT
#define HMCS_LINK_IS_BT 1
#endif
#if !defined(HMCS_LINK) && defined(ARDUINO_ARCH_AVR) && !defined(HAVE_HWSERIAL1)
#define HMCS_LINK Serial /* one UART (ATmega328P): frames only, no console */
#define HMCS_CONSOLE 0
#endif
#ifndef HMCS_LINK
#define HMCS_LINK Serial1
#endif
#ifndef HMCS_LINK_IS_BT
#define HMCS_LINK_IS_BT 0
#endif
#ifndef HMCS_CONSOLE
#define HMCS_CONSOLE 1 /* messages on Serial, which the link does not use */
#endif
#ifndef HMCS_LINK_BAUD
#define HMCS_LINK_BAUD 115200 /* the HC-05 set with AT+UART=115200,0,0 */
#endif

/* ---- registers ---- */
#define MPU_ADDR 0x68
#define MPU_SMPLRT_DIV 0x19
#define MPU_CONFIG 0x1A
#define MPU_GYRO_CONFIG 0x1B
#define MPU_ACCEL_CONFIG 0x1C
#define MPU_INT_PIN_CFG 0x37
#define MPU_INT_ENABLE 0x38
#define MPU_INT_STATUS 0x3A
#define MPU_ACCEL_XOUT_H 0x3B
#define MPU_SIGNAL_PATH_RESET 0x68
#define MPU_USER_CTRL 0x6A
#define MPU_PWR_MGMT_1 0x6B
#define MPU_WHO_AM_I 0x75

#define HMC_ADDR 0x1E
#define HMC_CRA 0x00
#define HMC_CRB 0x01
#define HMC_MODE 0x02
#define HMC_DATA 0x03
#define HMC_STATUS 0x09
#define HMC_ID_A 0x0A

#define QMC_ADDR 0x0D
#define QMC_DATA 0x00
#define QMC_STATUS 0x06
#define QMC_CTRL1 0x09
#define QMC_SET_RESET 0x0B
#define QMC_CHIP_ID 0x0D

enum MagKind { MAG_NONE, MAG_HMC, MAG_QMC };

static MagKind mag_kind = MAG_NONE;
static uint8_t mag_slots[6];   /* last magnetometer reading, frame order X, Z, Y big-endian */
static uint16_t seq = 0;
static uint32_t last_sample_us = 0;
static bool have_last = false;

#ifdef HMCS_INT_PIN
static volatile uint32_t isr_stamp_us = 0;
static volatile bool isr_ready = false;
static void on_data_ready() { isr_stamp_us = micros(); isr_ready = true; }
#endif

/* A message on the console (Serial); the link carries binary frames only. Flash strings (F()) keep
 * the messages out of RAM, which is 2 KB on an ATmega328P. */
static void debug(const __FlashStringHelper *msg)
{
#if HMCS_CONSOLE
    Serial.println(msg);
#else
    (void)msg;
#endif
}

static void debug_hex(const __FlashStringHelper *msg, uint8_t value, const __FlashStringHelper *tail)
{
#if HMCS_CONSOLE
    static const char digits[] = "0123456789abcdef";
    char hex[5] = {'0', 'x', digits[value >> 4], digits[value & 0x0F], 0};
    Serial.print(msg);
    Serial.print(hex);
    Serial.println(tail);
#else
    (void)msg;
    (void)value;
    (void)tail;
#endif
}

static bool write_reg(uint8_t addr, uint8_t reg, uint8_t value)
{
    Wire.beginTransmission(addr);
    Wire.write(reg);
    Wire.write(value);
    return Wire.endTransmission() == 0;
}

static bool read_regs(uint8_t addr, uint8_t reg, uint8_t *buf, uint8_t n)
{
    Wire.beginTransmission(addr);
    Wire.write(reg);
    if (Wire.endTransmission(false) != 0) return false;
    if (Wire.requestFrom(addr, n) != n) return false;
    for (uint8_t i = 0; i < n; i++) buf[i] = (uint8_t)Wire.read();
    return true;
}

static int read_reg(uint8_t addr, uint8_t reg)
{
    uint8_t v;
    return read_regs(addr, reg, &v, 1) ? v : -1;
}

static bool mpu_init()
{
    write_reg(MPU_ADDR, MPU_PWR_MGMT_1, 0x80); /* DEVICE_RESET */
    for (int i = 0; i < 100; i++) {            /* the bit clears when the reset is done */
        delay(1);
        int v = read_reg(MPU_ADDR, MPU_PWR_MGMT_1);
        if (v >= 0 && !(v & 0x80)) break;
    }
    delay(100);
    write_reg(MPU_ADDR, MPU_SIGNAL_PATH_RESET, 0x07); /* gyro, accel, temp paths */
    delay(100);
    write_reg(MPU_ADDR, MPU_PWR_MGMT_1, 0x01); /* wake, clock = PLL on the X gyro */
    int who = read_reg(MPU_ADDR, MPU_WHO_AM_I);
    if (who < 0) return false;
    if (who != 0x68) debug_hex(F("MPU6050 WHO_AM_I is "), (uint8_t)who, F(", not 0x68: carrying on (a compatible clone?)"));
    write_reg(MPU_ADDR, MPU_CONFIG, 0x03);     /* DLPF 44 Hz accel / 42 Hz gyro, 1 kHz internal rate */
    write_reg(MPU_ADDR, MPU_SMPLRT_DIV, 9);    /* 1 kHz / (1 + 9) = 100 Hz */
    write_reg(MPU_ADDR, MPU_GYRO_CONFIG, GYRO_FS_SEL << 3);
    write_reg(MPU_ADDR, MPU_ACCEL_CONFIG, ACCEL_AFS_SEL << 3);
    int user = read_reg(MPU_ADDR, MPU_USER_CTRL);
    write_reg(MPU_ADDR, MPU_USER_CTRL, (uint8_t)((user < 0 ? 0 : user) & ~0x20)); /* I2C_MST_EN = 0 */
    write_reg(MPU_ADDR, MPU_INT_PIN_CFG, 0x02); /* I2C_BYPASS_EN: the magnetometer on the host bus */
    write_reg(MPU_ADDR, MPU_INT_ENABLE, 0x01);  /* DATA_RDY_EN */
    delay(60);                                  /* gyro start-up time */
    return true;
}

static MagKind mag_init()
{
    uint8_t id[3];
    if (read_regs(HMC_ADDR, HMC_ID_A, id, 3) && id[0] == 'H' && id[1] == '4' && id[2] == '3') {
        write_reg(HMC_ADDR, HMC_CRA, 0x18);          /* 1-sample average, 75 Hz, normal measurement */
        write_reg(HMC_ADDR, HMC_CRB, HMC_GAIN << 5);
        write_reg(HMC_ADDR, HMC_MODE, 0x00);         /* continuous (power-on default is single) */
        delay(30);                                   /* first data after 2 / 75 Hz */
        uint8_t discard[6];
        read_regs(HMC_ADDR, HMC_DATA, discard, 6);   /* the first reading may use the old gain */
        return MAG_HMC;
    }
    int first = read_reg(QMC_ADDR, QMC_DATA);        /* one read of 0x00 before the ID is reliable */
    if (first >= 0 && read_reg(QMC_ADDR, QMC_CHIP_ID) == 0xFF) {
        write_reg(QMC_ADDR, QMC_SET_RESET, 0x01);
        write_reg(QMC_ADDR, QMC_CTRL1, (uint8_t)((0 << 6) | (QMC_RNG << 4) | (2 << 2) | 0x01)); /* OSR 512, 100 Hz, continuous */
        return MAG_QMC;
    }
    debug(F("no HMC5883L or QMC5883L found: sending 6-axis frames"));
    return MAG_NONE;
}

void setup()
{
#if HMCS_LINK_IS_BT
    Serial.begin(115200);
    char name[24];
    snprintf(name, sizeof name, "hmcs-node-%d", HMCS_NODE_ID);
    HMCS_LINK.begin(name);
#else
#if HMCS_CONSOLE
    Serial.begin(115200);
#endif
    HMCS_LINK.begin(HMCS_LINK_BAUD);
#endif
#ifdef HMCS_BUSY_PIN
    pinMode(HMCS_BUSY_PIN, OUTPUT);
    digitalWrite(HMCS_BUSY_PIN, LOW);
#endif
    Wire.begin();
    Wire.setClock(I2C_HZ);
    while (!mpu_init()) {
        debug(F("MPU6050 not answering at 0x68; retrying"));
        delay(1000);
    }
    mag_kind = mag_init();
    memset(mag_slots, 0, sizeof mag_slots);
#ifdef HMCS_INT_PIN
    pinMode(HMCS_INT_PIN, INPUT);
    attachInterrupt(digitalPinToInterrupt(HMCS_INT_PIN), on_data_ready, RISING);
#endif
    /* A sample taken during the set-up delays is stale: clear its DATA_RDY so that the first frame
     * holds a fresh sample stamped when it was taken. */
    read_reg(MPU_ADDR, MPU_INT_STATUS);
}

static uint8_t read_magnetometer()
{
    uint8_t flags = 0;
    if (mag_kind == MAG_HMC) {
        int status = read_reg(HMC_ADDR, HMC_STATUS);
        if (status >= 0 && (status & 0x01)) { /* RDY: a new measurement since the last full read */
            if (read_regs(HMC_ADDR, HMC_DATA, mag_slots, 6)) {
                flags |= HMCS_FLAG_MAG_FRESH;
                for (int i = 0; i < 6; i += 2) {
                    int16_t v = (int16_t)((mag_slots[i] << 8) | mag_slots[i + 1]);
                    if (v == -4096) flags |= HMCS_FLAG_MAG_OVERFLOW;
                }
            }
        }
    } else if (mag_kind == MAG_QMC) {
        flags |= HMCS_FLAG_MAG_QMC;
        int status = read_reg(QMC_ADDR, QMC_STATUS);
        uint8_t raw[6];
        if (status >= 0 && (status & 0x01) && read_regs(QMC_ADDR, QMC_DATA, raw, 6)) { /* DRDY */
            hmcs_qmc_to_slots(raw, mag_slots);
            flags |= HMCS_FLAG_MAG_FRESH;
            if (status & 0x02) flags |= HMCS_FLAG_MAG_OVERFLOW; /* OVL */
        }
    }
    return flags;
}

/* Read one sample (the MPU6050 burst, then the magnetometer) and queue its frame on the link. */
static void send_sample(uint32_t t_us)
{
    uint8_t mpu[14];
    if (!read_regs(MPU_ADDR, MPU_ACCEL_XOUT_H, mpu, 14)) return; /* one burst: one sampling instant */
    uint8_t flags = read_magnetometer();
    /* Without the FIFO, a sample the loop did not fetch within 1.5 periods was overwritten: say so. */
    if (have_last && (uint32_t)(t_us - last_sample_us) > 15000u) flags |= HMCS_FLAG_FIFO_OVERFLOW;
    last_sample_us = t_us;
    have_last = true;
    uint8_t fs = hmcs_pack_fs(ACCEL_AFS_SEL, GYRO_FS_SEL, mag_kind == MAG_QMC ? QMC_RNG : HMC_GAIN);
    uint8_t frame[HMCS_IMU_FRAME_SIZE];
    size_t n = hmcs_encode_imu_frame(frame, HMCS_NODE_ID, seq, t_us, mpu, mag_slots, flags, fs);
    seq++;
    /* Never block on a slow or absent link: drop the frame instead (the host sees a sequence gap). */
#if HMCS_LINK_IS_BT
    if (!HMCS_LINK.hasClient()) return;
#else
    if (HMCS_LINK.availableForWrite() < (int)n) return;
#endif
    HMCS_LINK.write(frame, n);
}

void loop()
{
    uint32_t t_us;
#ifdef HMCS_INT_PIN
    if (!isr_ready) return;
    noInterrupts();
    t_us = isr_stamp_us;
    isr_ready = false;
    interrupts();
#ifdef HMCS_BUSY_PIN
    digitalWrite(HMCS_BUSY_PIN, HIGH);
#endif
    read_reg(MPU_ADDR, MPU_INT_STATUS); /* clears the interrupt */
#else
    int status = read_reg(MPU_ADDR, MPU_INT_STATUS); /* reading clears DATA_RDY_INT */
    if (status < 0 || !(status & 0x01)) return;
    t_us = micros();
#ifdef HMCS_BUSY_PIN
    digitalWrite(HMCS_BUSY_PIN, HIGH);
#endif
#endif
    send_sample(t_us);
#ifdef HMCS_BUSY_PIN
    digitalWrite(HMCS_BUSY_PIN, LOW);
#endif
}
