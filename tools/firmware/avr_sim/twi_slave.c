/* The chip models as a slave on simavr's TWI (see twi_slave.h). */
#include "twi_slave.h"

#include <stdio.h>
#include <string.h>

#include "avr_twi.h"
#include "sim_irq.h"

uint64_t twi_slave_ns(const avr_t *avr, avr_cycle_count_t cycles)
{
    return (uint64_t)((unsigned __int128)cycles * 1000000000u / avr->frequency);
}

avr_cycle_count_t twi_slave_cycles(const avr_t *avr, uint64_t ns)
{
    return (avr_cycle_count_t)(((unsigned __int128)ns * avr->frequency + 999999999u) / 1000000000u);
}

double twi_slave_scl_hz(const twi_slave *s)
{
    const avr_twi_t *t = s->twi_io;
    uint8_t twbr = s->avr->data[t->r_twbr];
    uint8_t twps = s->avr->data[t->r_twsr] & 0x03;
    return (double)s->avr->frequency / (16.0 + 2.0 * twbr * (double)(1u << (2 * twps)));
}

/* Runs right after the instruction whose TWCR write put a byte on the bus (an address after a START
 * or repeated START, a data byte written, a data byte read): simavr has registered its state timer by
 * then, 9 us ahead for most bytes, at once for an address after a first START; move it to 9 SCL
 * periods from the byte's start. Only public simavr calls and the timer pool's public layout are used. */
static avr_cycle_count_t stretch_byte(struct avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)when;
    twi_slave *s = param;
    for (avr_cycle_timer_slot_p t = avr->cycle_timers.timer; t; t = t->next) {
        if (t->param != s->twi_io || t->timer == stretch_byte) continue;
        avr_cycle_timer_t fn = t->timer;
        avr_cycle_count_t byte = (avr_cycle_count_t)(9.0 * (double)avr->frequency / twi_slave_scl_hz(s) + 0.5);
        avr_cycle_count_t done = s->byte_start + byte;
        avr_cycle_timer_cancel(avr, fn, s->twi_io);
        avr_cycle_timer_register(avr, done > avr->cycle ? done - avr->cycle : 0, fn, s->twi_io);
        s->stretched++;
        break;
    }
    return 0;
}

static void reply(twi_slave *s, uint8_t msg, uint8_t data)
{
    avr_raise_irq(s->irq + TWI_IRQ_INPUT, avr_twi_irq_msg(msg, s->addr8, data));
}

static void on_master(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    twi_slave *s = param;
    avr_twi_msg_irq_t m;
    m.u.v = value;
    uint8_t msg = m.u.twi.msg;
    hmcs_bus_advance(s->bus, twi_slave_ns(s->avr, s->avr->cycle));
    if (s->trace) {
        fprintf(stderr, "twi %10llu %s%s%s%s addr %02x data %02x\n", (unsigned long long)s->avr->cycle,
                msg & TWI_COND_START ? "START " : "", msg & TWI_COND_STOP ? "STOP " : "",
                msg & TWI_COND_WRITE ? "WRITE " : "", msg & TWI_COND_READ ? "READ " : "", m.u.twi.addr,
                m.u.twi.data);
    }
    if (s->scl_timing && (msg & (TWI_COND_START | TWI_COND_WRITE | TWI_COND_READ)) && m.u.twi.addr)
    {
        s->byte_start = s->avr->cycle;
        avr_cycle_timer_register(s->avr, 0, stretch_byte, s);
    }
    if (msg & TWI_COND_STOP) {
        if (s->selected) hmcs_bus_stop(s->bus);
        s->selected = 0;
    }
    if (msg & TWI_COND_START) {
        /* A START while a transfer is open is a repeated START (Wire's endTransmission(false) then
         * requestFrom): no STOP comes between, so the read phase starts from the pointer just written. */
        if (s->selected) s->repeated_starts++;
        s->addr8 = m.u.twi.addr;
        s->selected = hmcs_bus_start(s->bus, (uint8_t)(s->addr8 >> 1), s->addr8 & 1);
        if (s->selected) reply(s, TWI_COND_ACK, 1);
        /* no reply is a NAK: simavr's master then reports SLA+W/R not acknowledged */
        return;
    }
    if (!s->selected) {
        if (msg & (TWI_COND_WRITE | TWI_COND_READ)) s->stray++;
        return;
    }
    if (msg & TWI_COND_WRITE) {
        s->writes++;
        if (hmcs_bus_write(s->bus, m.u.twi.data)) reply(s, TWI_COND_ACK, 1);
    } else if (msg & TWI_COND_READ) {
        s->reads++;
        reply(s, TWI_COND_READ, hmcs_bus_read(s->bus));
    }
}

void twi_slave_attach(twi_slave *s, avr_t *avr, hmcs_bus *bus, int trace, int scl_timing)
{
    static const char *names[2] = {"hmcs.twi.in", "hmcs.twi.out"};
    s->avr = avr;
    s->bus = bus;
    s->trace = trace;
    s->selected = 0;
    s->scl_timing = scl_timing;
    s->reads = s->writes = s->repeated_starts = s->stray = s->stretched = 0;
    s->twi_io = NULL;
    for (avr_io_t *io = avr->io_port; io; io = io->next) {
        if (io->kind && strcmp(io->kind, "twi") == 0) s->twi_io = io; /* avr_twi_t starts with its avr_io_t */
    }
    if (!s->twi_io) s->scl_timing = 0;
    s->irq = avr_alloc_irq(&avr->irq_pool, 0, 2, names);
    avr_irq_register_notify(s->irq + TWI_IRQ_OUTPUT, on_master, s);
    avr_connect_irq(s->irq + TWI_IRQ_INPUT, avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_INPUT));
    avr_connect_irq(avr_io_getirq(avr, AVR_IOCTL_TWI_GETIRQ(0), TWI_IRQ_OUTPUT), s->irq + TWI_IRQ_OUTPUT);
}
