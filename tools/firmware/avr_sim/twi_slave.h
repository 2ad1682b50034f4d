/*
 * The chip models (tools/firmware/chips) as a slave on simavr's TWI: simavr's master sends messages
 * (START with the address byte, WRITE with a data byte, READ asking for one, STOP) on the TWI's
 * output IRQ and takes ACKs and read data on its input IRQ.
 */
#ifndef HMCS_TWI_SLAVE_H
#define HMCS_TWI_SLAVE_H

#include <stdint.h>

#include "sim_avr.h"

#include "hmcs_chips.h"

typedef struct {
    avr_t *avr;
    hmcs_bus *bus;
    avr_irq_t *irq; /* ours: [TWI_IRQ_INPUT] to the AVR, [TWI_IRQ_OUTPUT] from it */
    int trace;
    int scl_timing; /* stretch simavr's byte times to the SCL rate that TWBR/TWSR set */
    void *twi_io;   /* simavr's TWI peripheral (the owner of its state timer) */
    avr_cycle_count_t byte_start; /* the cycle the byte in flight started */
    int selected;   /* a START addressed one of our chips; later messages are ours */
    uint8_t addr8;  /* its address byte (7-bit address << 1 | R/W) */
    uint32_t reads, writes, repeated_starts, stray, stretched;
} twi_slave;

/* scl_timing: simavr 1.6 times a TWI byte as 9 us whatever the bit rate (it ignores TWBR: a 1 MHz bus),
 * and the address byte after a first START as no time at all; with scl_timing the harness ends every
 * byte (address or data, with its ACK bit) 9 SCL periods of the configured rate after it started
 * (22.5 us at 400 kHz), so the CPU waits as long as on the real bus. START and STOP conditions keep
 * simavr's timing (3 us; about 1.5 SCL periods on a real 400 kHz bus). */
void twi_slave_attach(twi_slave *s, avr_t *avr, hmcs_bus *bus, int trace, int scl_timing);

/* The SCL rate the TWI registers set (Hz): F_CPU / (16 + 2 TWBR 4^TWPS). */
double twi_slave_scl_hz(const twi_slave *s);

/* The AVR's cycle counter as nanoseconds and back (rounded up), for the chips' clocks. */
uint64_t twi_slave_ns(const avr_t *avr, avr_cycle_count_t cycles);
avr_cycle_count_t twi_slave_cycles(const avr_t *avr, uint64_t ns);

#endif
