/*
 * Runs the node firmware (the ELF that tools/firmware/build.sh makes) on simavr's cycle-accurate AVR,
 * with the chip models of tools/firmware/chips on its TWI bus, and hands the bytes it sends on the link
 * UART to the host: to a file, to stdout, or to a pseudo-terminal that the host opens as a serial port.
 * Simulated time is the AVR's own clock (its cycle counter); the chips' sample clocks derive from it.
 *
 *   hmcs_avr_sim --elf hmcs_node.elf [options]
 *     --mcu NAME          atmega2560 (default) or atmega328p
 *     --freq HZ           CPU clock (default 16000000)
 *     --seconds S         simulated seconds to run (default 10)
 *     --mag hmc|qmc|none  the magnetometer behind the MPU6050's bypass (default hmc)
 *     --who-am-i 0xNN     the MPU6050's WHO_AM_I (default 0x68)
 *     --no-mpu            no MPU6050 on the bus either (address 0x68 NAKs)
 *     --data FILE         raw counts fed to the chips, one sample a line, cycled when exhausted:
 *                           mpu AX AY AZ TEMP GX GY GZ     (MPU6050 registers 0x3B..0x48)
 *                           mag X Y Z                      (magnetometer, chip axes)
 *                         '#' starts a comment. Without a file every count is 0.
 *     --mpu-rate-hz HZ    force the MPU6050's sample rate (for rate sweeps; default: its registers)
 *     --link-uart N       the UART that carries the frames (default 1; 0 on an ATmega328P)
 *     --link DEST         where the link bytes go: a file path, '-' (stdout), or 'pty': a
 *                         pseudo-terminal whose slave path is printed as "link: PATH"; the run
 *                         starts when a line arrives on stdin (the host has opened the port) and
 *                         the program exits after "end: N" once another line arrives (the host has
 *                         read everything)
 *     --console-uart N    the UART whose lines go to stderr as "console: ..." (default 0; -1: none)
 *     --int-pin PB        drive the MPU6050 INT output onto this pin, port letter and bit (E4 is a
 *                         Mega's D2, D2 an Uno's D2)
 *     --busy-pin PB       measure how long this pin is high (HMCS_BUSY_PIN builds)
 *     --trace-twi         every TWI message to stderr
 *     --simavr-twi-timing keep simavr's own TWI byte time (9 us, a 1 MHz bus, whatever TWBR says);
 *                         by default each byte takes 9 periods of the SCL rate the firmware set
 *     --simavr-uart-timing keep simavr's own link UART byte time (it counts a parity bit even when
 *                         parity is off: 11 bits for 8N1); by default a byte takes the bits on the wire
 *
 * At the end a summary line goes to stderr: "summary: key=value ...", with the cycles simulated, the
 * link bytes, the console lines, the TWI starts and NAKs, and, with --busy-pin, the busy windows
 * (count, mean, max cycles).
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <pty.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <unistd.h>

#include "avr_ioport.h"
#include "avr_twi.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_irq.h"
#include "sim_regbit.h"
#include "sim_time.h"

#include "hmcs_chips.h"

#include "twi_slave.h"

/* ---- the counts fed to the chips ---- */

typedef struct {
    int16_t (*mpu)[7];
    size_t n_mpu, cap_mpu;
    int32_t (*mag)[3];
    size_t n_mag, cap_mag;
} counts_table;

static void fail(const char *fmt, const char *arg)
{
    fprintf(stderr, "hmcs_avr_sim: ");
    fprintf(stderr, fmt, arg);
    fputc('\n', stderr);
    exit(2);
}

static void load_counts(counts_table *t, const char *path)
{
    FILE *f = fopen(path, "r");
    if (!f) {
        fprintf(stderr, "hmcs_avr_sim: cannot read --data %s: %s\n", path, strerror(errno));
        exit(2);
    }
    char line[512];
    int lineno = 0;
    while (fgets(line, sizeof line, f)) {
        lineno++;
        char *hash = strchr(line, '#');
        if (hash) *hash = 0;
        char kind[8];
        long v[7];
        int n = sscanf(line, "%7s %ld %ld %ld %ld %ld %ld %ld", kind, &v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &v[6]);
        if (n <= 0) continue;
        if (strcmp(kind, "mpu") == 0 && n == 8) {
            if (t->n_mpu == t->cap_mpu) {
                t->cap_mpu = t->cap_mpu ? 2 * t->cap_mpu : 1024;
                t->mpu = realloc(t->mpu, t->cap_mpu * sizeof *t->mpu);
            }
            for (int i = 0; i < 7; i++) {
                if (v[i] < -32768 || v[i] > 32767) goto bad;
                t->mpu[t->n_mpu][i] = (int16_t)v[i];
            }
            t->n_mpu++;
        } else if (strcmp(kind, "mag") == 0 && n == 4) {
            if (t->n_mag == t->cap_mag) {
                t->cap_mag = t->cap_mag ? 2 * t->cap_mag : 1024;
                t->mag = realloc(t->mag, t->cap_mag * sizeof *t->mag);
            }
            for (int i = 0; i < 3; i++) t->mag[t->n_mag][i] = (int32_t)v[i];
            t->n_mag++;
        } else {
            goto bad;
        }
        continue;
    bad:
        fprintf(stderr, "hmcs_avr_sim: %s line %d: expected 'mpu' and 7 int16 counts or 'mag' and 3 counts\n", path,
                lineno);
        exit(2);
    }
    fclose(f);
}

static void table_mpu(void *ctx, uint32_t k, int16_t out[7])
{
    counts_table *t = ctx;
    if (t->n_mpu) memcpy(out, t->mpu[k % t->n_mpu], 7 * sizeof(int16_t));
}

static void table_mag(void *ctx, uint32_t m, int32_t out[3])
{
    counts_table *t = ctx;
    if (t->n_mag) memcpy(out, t->mag[m % t->n_mag], 3 * sizeof(int32_t));
}

/* ---- the run ---- */

typedef struct {
    avr_t *avr;
    hmcs_bus bus;
    twi_slave twi;
    /* link UART */
    int link_fd;
    avr_uart_t *link_uart;
    avr_cycle_count_t uart_fixed; /* the byte time we set, to see simavr recompute it */
    int uart_timing;
    uint64_t link_bytes;
    avr_cycle_count_t link_first, link_last; /* cycles of the first and the last link byte */
    /* console UART */
    char console[256];
    size_t console_len;
    uint32_t console_lines;
    /* INT pin */
    avr_irq_t *int_irq;
    int int_level;
    uint32_t int_pulses;
    /* busy pin */
    avr_cycle_count_t busy_since;
    int busy;
    uint64_t busy_count, busy_total, busy_max;
} run_state;

static run_state S;

/* simavr 1.6 times a UART byte as start + data + parity + stop bits whatever UCSRnC's parity mode (it
 * has no parity field): 11 bits for 8N1, where the wire carries 10. Take the parity bit back out when
 * parity is off, each time simavr recomputes the byte time (a baud rate write). */
static void uart_fix_timing(avr_uart_t *u)
{
    if (!u || !S.uart_timing || u->cycles_per_byte == S.uart_fixed) return;
    int data_bits = 5 + avr_regbit_get(S.avr, u->ucsz) + 4 * avr_regbit_get(S.avr, u->ucsz2);
    if (data_bits > 9) data_bits = 8;
    int stop_bits = 1 + avr_regbit_get(S.avr, u->usbs);
    int parity = (S.avr->data[u->r_ucsrc] & 0x30) != 0; /* UPMn1:0 */
    int simavr_bits = 1 + data_bits + 1 + stop_bits, wire_bits = 1 + data_bits + parity + stop_bits;
    S.uart_fixed = u->cycles_per_byte * (avr_cycle_count_t)wire_bits / (avr_cycle_count_t)simavr_bits;
    u->cycles_per_byte = S.uart_fixed;
}

static void on_link_byte(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    uart_fix_timing(S.link_uart);
    uint8_t b = (uint8_t)value;
    for (;;) {
        ssize_t n = write(S.link_fd, &b, 1);
        if (n == 1) break;
        if (n < 0 && errno == EINTR) continue;
        fprintf(stderr, "hmcs_avr_sim: writing the link: %s\n", strerror(errno));
        exit(1);
    }
    if (S.link_bytes == 0) S.link_first = S.avr->cycle;
    S.link_last = S.avr->cycle;
    S.link_bytes++;
}

static void console_flush(void)
{
    if (!S.console_len) return;
    fprintf(stderr, "console: %.*s\n", (int)S.console_len, S.console);
    S.console_len = 0;
    S.console_lines++;
}

static void on_console_byte(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    char c = (char)value;
    if (c == '\r') return;
    if (c == '\n' || S.console_len == sizeof S.console) {
        console_flush();
        if (c == '\n') return;
    }
    S.console[S.console_len++] = c;
}

static void on_busy_pin(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (value && !S.busy) {
        S.busy = 1;
        S.busy_since = S.avr->cycle;
    } else if (!value && S.busy) {
        S.busy = 0;
        uint64_t d = S.avr->cycle - S.busy_since;
        S.busy_count++;
        S.busy_total += d;
        if (d > S.busy_max) S.busy_max = d;
    }
}

/* The INT pin follows the MPU6050 model: a timer at each sample instant and at each pulse end. */
static avr_cycle_count_t int_pin_timer(struct avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)param;
    uint64_t now = twi_slave_ns(avr, when);
    hmcs_bus_advance(&S.bus, now);
    int level = hmcs_mpu_int_level(&S.bus);
    if (level != S.int_level) {
        S.int_level = level;
        if (level) S.int_pulses++;
        avr_raise_irq(S.int_irq, (uint32_t)level);
    }
    uint64_t next = hmcs_mpu_next_sample_ns(&S.bus);
    uint64_t pulse_end = S.bus.mpu.last_ns + 50000u;
    if (S.bus.mpu.last_ns != HMCS_NO_SAMPLE && pulse_end > now && pulse_end < next) next = pulse_end;
    if (next == HMCS_NO_SAMPLE || next > now + 1000000u) next = now + 1000000u; /* asleep: look again in 1 ms */
    avr_cycle_count_t c = twi_slave_cycles(avr, next);
    return c > when ? c : when + 1;
}

static avr_irq_t *pin_irq(avr_t *avr, const char *spec, const char *option)
{
    if (!spec || strlen(spec) != 2 || spec[0] < 'A' || spec[0] > 'L' || spec[1] < '0' || spec[1] > '7')
        fail("%s needs a port letter and a bit, e.g. E4", option);
    avr_irq_t *irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(spec[0]), spec[1] - '0');
    if (!irq) fail("this MCU has no pin %s", spec);
    return irq;
}

static void quiet_uart(avr_t *avr, char n)
{
    uint32_t flags = 0;
    /* no stdio echo, and no host sleep while the firmware polls for input */
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS(n), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_POLL_SLEEP | AVR_UART_FLAG_STDIO);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS(n), &flags);
}

static void wait_line(void)
{
    int c;
    while ((c = getchar()) != EOF && c != '\n') {
    }
}

int main(int argc, char **argv)
{
    const char *elf = NULL, *mcu = "atmega2560", *data = NULL, *link = NULL, *int_pin = NULL, *busy_pin = NULL;
    unsigned long freq = 16000000ul;
    double seconds = 10.0, rate_hz = 0.0;
    hmcs_mag_kind mag = HMCS_MAG_HMC;
    int who = 0x68, mpu_present = 1, link_uart = 1, console_uart = 0, trace = 0, scl_timing = 1, uart_timing = 1;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *v = i + 1 < argc ? argv[i + 1] : NULL;
#define TAKE() (v ? (i++, v) : (fail("%s needs a value", a), ""))
        if (!strcmp(a, "--elf")) elf = TAKE();
        else if (!strcmp(a, "--mcu")) mcu = TAKE();
        else if (!strcmp(a, "--freq")) freq = strtoul(TAKE(), NULL, 0);
        else if (!strcmp(a, "--seconds")) seconds = atof(TAKE());
        else if (!strcmp(a, "--mag")) {
            const char *m = TAKE();
            if (!strcmp(m, "hmc")) mag = HMCS_MAG_HMC;
            else if (!strcmp(m, "qmc")) mag = HMCS_MAG_QMC;
            else if (!strcmp(m, "none")) mag = HMCS_MAG_NONE;
            else fail("--mag takes hmc, qmc or none, not %s", m);
        } else if (!strcmp(a, "--who-am-i")) who = (int)strtol(TAKE(), NULL, 0);
        else if (!strcmp(a, "--no-mpu")) mpu_present = 0;
        else if (!strcmp(a, "--data")) data = TAKE();
        else if (!strcmp(a, "--mpu-rate-hz")) rate_hz = atof(TAKE());
        else if (!strcmp(a, "--link-uart")) link_uart = atoi(TAKE());
        else if (!strcmp(a, "--link")) link = TAKE();
        else if (!strcmp(a, "--console-uart")) console_uart = atoi(TAKE());
        else if (!strcmp(a, "--int-pin")) int_pin = TAKE();
        else if (!strcmp(a, "--busy-pin")) busy_pin = TAKE();
        else if (!strcmp(a, "--trace-twi")) trace = 1;
        else if (!strcmp(a, "--simavr-twi-timing")) scl_timing = 0;
        else if (!strcmp(a, "--simavr-uart-timing")) uart_timing = 0;
        else fail("unknown option %s (see the top of hmcs_avr_sim.c)", a);
#undef TAKE
    }
    if (!elf) fail("%s", "--elf is required");
    if (seconds <= 0 || freq == 0) fail("%s", "--seconds and --freq must be positive");
    if (link_uart < 0 || link_uart > 3 || console_uart > 3) fail("%s", "UARTs are numbered 0..3");

    /* simavr's loader reports on stdout, which may be the link or the control channel: hush it */
    fflush(stdout);
    int saved_stdout = dup(STDOUT_FILENO), devnull = open("/dev/null", O_WRONLY);
    if (saved_stdout >= 0 && devnull >= 0) dup2(devnull, STDOUT_FILENO);
    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    int elf_status = elf_read_firmware(elf, &fw);
    avr_t *avr = elf_status == 0 ? avr_make_mcu_by_name(mcu) : NULL;
    if (avr) {
        avr_init(avr);
        avr->frequency = (uint32_t)freq;
        avr->log = LOG_ERROR;
        avr_load_firmware(avr, &fw);
    }
    fflush(stdout);
    if (saved_stdout >= 0 && devnull >= 0) {
        dup2(saved_stdout, STDOUT_FILENO);
        close(saved_stdout);
        close(devnull);
    }
    if (elf_status != 0) fail("cannot load the ELF %s", elf);
    if (!avr) fail("simavr does not know the MCU %s", mcu);
    S.avr = avr;

    counts_table table;
    memset(&table, 0, sizeof table);
    if (data) load_counts(&table, data);
    hmcs_chip_io io = {&table, table_mpu, table_mag, NULL};
    hmcs_bus_init(&S.bus, mag, (uint8_t)who, mpu_present, &io);
    if (rate_hz > 0) S.bus.mpu.period_override_ns = (uint64_t)(1e9 / rate_hz + 0.5);
    twi_slave_attach(&S.twi, avr, &S.bus, trace, scl_timing);

    /* the link */
    char uart_name = (char)('0' + link_uart);
    quiet_uart(avr, uart_name);
    int pty_mode = link && !strcmp(link, "pty");
    if (!link || !strcmp(link, "-")) {
        S.link_fd = STDOUT_FILENO;
    } else if (pty_mode) {
        int master, slave;
        if (openpty(&master, &slave, NULL, NULL, NULL) != 0) fail("openpty: %s", strerror(errno));
        struct termios tio;
        tcgetattr(slave, &tio);
        cfmakeraw(&tio);
        tcsetattr(slave, TCSANOW, &tio);
        printf("link: %s\n", ttyname(slave));
        fflush(stdout);
        S.link_fd = master; /* the slave stays open here too, so the port never hangs up mid-run */
        wait_line();
    } else {
        S.link_fd = open(link, O_WRONLY | O_CREAT | O_TRUNC, 0644);
        if (S.link_fd < 0) fail("cannot write --link %s", link);
    }
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ(uart_name), UART_IRQ_OUTPUT), on_link_byte,
                            NULL);
    for (avr_io_t *io = avr->io_port; io; io = io->next) {
        if (io->kind && !strcmp(io->kind, "uart") && ((avr_uart_t *)io)->name == uart_name) S.link_uart = (avr_uart_t *)io;
    }
    S.uart_timing = uart_timing;
    if (console_uart >= 0 && console_uart != link_uart) {
        char c = (char)('0' + console_uart);
        quiet_uart(avr, c);
        avr_irq_t *irq = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ(c), UART_IRQ_OUTPUT);
        if (irq) avr_irq_register_notify(irq, on_console_byte, NULL);
    }
    if (int_pin) {
        S.int_irq = pin_irq(avr, int_pin, "--int-pin");
        avr_raise_irq(S.int_irq, 0);
        avr_cycle_timer_register(avr, 1, int_pin_timer, NULL);
    }
    if (busy_pin) avr_irq_register_notify(pin_irq(avr, busy_pin, "--busy-pin"), on_busy_pin, NULL);

    avr_cycle_count_t end = (avr_cycle_count_t)(seconds * (double)freq);
    int state = cpu_Running;
    while (avr->cycle < end && state != cpu_Done && state != cpu_Crashed) state = avr_run(avr);
    console_flush();
    if (state == cpu_Crashed) fprintf(stderr, "hmcs_avr_sim: the firmware crashed at cycle %llu\n",
                                      (unsigned long long)avr->cycle);
    fprintf(stderr,
            "summary: cycles=%llu freq=%lu link_bytes=%llu link_first=%llu link_last=%llu link_cycles_per_byte=%llu console_lines=%u twi_starts=%u twi_naks=%u "
            "twi_reads=%u twi_repeated_starts=%u twi_stray=%u twi_stretched=%u scl_hz=%.0f int_pulses=%u mpu_samples=%u busy_count=%llu busy_mean=%.1f busy_max=%llu\n",
            (unsigned long long)avr->cycle, freq, (unsigned long long)S.link_bytes,
            (unsigned long long)S.link_first, (unsigned long long)S.link_last,
            (unsigned long long)(S.link_uart ? S.link_uart->cycles_per_byte : 0), S.console_lines,
            S.bus.starts, S.bus.naks, S.twi.reads, S.twi.repeated_starts, S.twi.stray, S.twi.stretched,
            S.twi.twi_io ? twi_slave_scl_hz(&S.twi) : 0.0, S.int_pulses, S.bus.mpu.k, (unsigned long long)S.busy_count,
            S.busy_count ? (double)S.busy_total / (double)S.busy_count : 0.0, (unsigned long long)S.busy_max);
    if (pty_mode) {
        tcdrain(S.link_fd);
        printf("end: %llu\n", (unsigned long long)S.link_bytes);
        fflush(stdout);
        wait_line();
    }
    return state == cpu_Crashed ? 1 : 0;
}
