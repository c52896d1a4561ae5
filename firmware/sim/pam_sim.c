/* Hardware in the loop, emulated: the firmware's ELF in simavr, an ATmega2560 at 16 MHz.
 *
 *   pam_sim build/pam_rig.elf [--a1 A1 --a2 A2 --b1 B1 --b2 B2] [--noise-deg S] [--seed N]
 *
 * - The MCU's USART0 is bridged to a new pty; its path is the first line printed
 *   ("pty /dev/pts/N"): what `pam-control serve --plant serial --rig` opens.
 * - The plant is an ARX(2, 2) model (eq. 3 of the paper; the coefficients come on the command
 *   line, so the caller passes the very model its Python emulator runs), stepped every 5 ms of
 *   the MCU's simulated time with u = (u1 - u2) / 2, where u1 and u2 are the valve voltages the
 *   firmware's PWM sets: the compare values Timer1 reports (OCR1A, OCR1B over ICR1 + 1, times
 *   5 V, i.e. the RC filter's mean), counted only while the pin is an output driven by the timer
 *   (after a reset the pins are inputs: 0 V).
 * - The potentiometer: theta (deg, plus Gaussian noise of --noise-deg) -> 0..5 V over -90..+90 deg,
 *   given to ADC0 whenever the firmware starts a conversion.
 * - Simulated time follows the wall clock (simavr sleeps through the MCU's idle time to its
 *   deadline), so the rig runs at 200 Hz in real time as hardware would.
 * - Lines on stdin: "status" prints one line of JSON (cycle, simulated time, the valve outputs,
 *   theta, busy and sleeping cycles, UART counters, when the last byte reached the MCU and since
 *   when both valves are at the safe 2 V); "reset" resets the MCU (as its reset pin would);
 *   faults of the line: "garbage", "cut", "crc" apply to the MCU's next outgoing frame (random
 *   bytes and a 0x00 before it; cut in half; one byte changed), "rxgarbage" sends random bytes and
 *   a 0x00 to the MCU; "quit" (or end of input) ends.
 */
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <pty.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_adc.h"
#include "avr_ioport.h"
#include "avr_timer.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_irq.h"
#include "sim_time.h"

/* ATmega2560 data-space addresses (datasheet, register summary). */
#define REG_DDRB 0x24u
#define REG_TCCR1A 0x80u
#define REG_ICR1L 0x86u
#define REG_ICR1H 0x87u
#define F_CPU_HZ 16000000u
#define PLANT_PERIOD_US 5000u
#define POLL_CYCLES 1600u /* look at the pty every 100 us of simulated time */
#define TXQ 4096u
#define RXQ 4096u

static avr_t *avr;
static int pty_master = -1;
static volatile sig_atomic_t stop_flag;

/* valve outputs, as Timer1 reports them */
static uint32_t ocr1a, ocr1b;
/* the plant */
static double a1 = -1.9567, a2 = 0.9576, b1 = 0.0126, b2 = 0.0124;
static double y0_deg, y1_deg, u_prev, noise_deg = 0.0;
static double last_u1_v, last_u2_v;
static uint64_t plant_steps;
static uint64_t rng_state = 0x9E3779B97F4A7C15u;
/* timing */
static uint64_t slept_cycles;
/* the line */
static uint8_t txq[TXQ];
static size_t txq_n;
static uint8_t rxq[RXQ];
static size_t rxq_head, rxq_tail;
static int uart_xon = 1;
static uint64_t uart_tx_bytes, uart_rx_bytes, adc_conversions;
static avr_irq_t *uart_in_irq, *adc0_irq;
/* the MCU's outgoing frame being assembled, and the fault to apply to the next one */
static uint8_t frame_buf[128];
static size_t frame_n;
static int pending_fault; /* 0 none, 1 garbage, 2 cut, 3 crc */
static uint64_t faults_applied;
/* watchdog observation, in simulated time */
static avr_cycle_count_t last_rx_cycle;
static avr_cycle_count_t safe_since_cycle;
static int was_safe;
/* the busy pin (D13, PB7): cycles spent high */
static avr_cycle_count_t busy_pin_cycles, busy_pin_since;
static int busy_pin;
static uint64_t busy_pin_pulses;
/* a sampling profile of the program counter while the MCU runs (byte addresses / 2) */
static uint32_t pc_hist[131072];

static double uniform(void)
{
    /* xorshift64*: reproducible with --seed */
    rng_state ^= rng_state >> 12;
    rng_state ^= rng_state << 25;
    rng_state ^= rng_state >> 27;
    return (double)((rng_state * 2685821657736338717ull) >> 11) / 9007199254740992.0;
}

static double gauss(void)
{
    double u = uniform(), v = uniform();
    if (u < 1e-300) {
        u = 1e-300;
    }
    return sqrt(-2.0 * log(u)) * cos(6.283185307179586 * v);
}

static double valve_v(int channel)
{
    uint8_t ddrb = avr->data[REG_DDRB];
    uint8_t tccr1a = avr->data[REG_TCCR1A];
    uint32_t top = (uint32_t)avr->data[REG_ICR1L] | ((uint32_t)avr->data[REG_ICR1H] << 8);
    int driven = channel == 0 ? ((ddrb & (1u << 5)) && (tccr1a & 0x80u))
                              : ((ddrb & (1u << 6)) && (tccr1a & 0x20u));
    if (!driven || top == 0u) {
        return 0.0;
    }
    uint32_t ocr = channel == 0 ? ocr1a : ocr1b;
    double d = (double)ocr / (double)(top + 1u);
    return 5.0 * (d > 1.0 ? 1.0 : d);
}

static void note_safe(void);

static avr_cycle_count_t plant_tick(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)param;
    last_u1_v = valve_v(0);
    last_u2_v = valve_v(1);
    note_safe();
    double u = 0.5 * (last_u1_v - last_u2_v);
    double y = -a1 * y0_deg - a2 * y1_deg + b1 * u + b2 * u_prev;
    y1_deg = y0_deg;
    y0_deg = y;
    u_prev = u;
    plant_steps++;
    return when + (avr_cycle_count_t)(F_CPU_HZ / 1000000u * PLANT_PERIOD_US);
}

/* Both valves at the safe 2 V, now? Kept with the cycle it became true, from the PWM writes
 * (exact) and the plant's steps (which also see the pins being released by a reset). */
static void note_safe(void)
{
    int safe = fabs(valve_v(0) - 2.0) < 1e-3 && fabs(valve_v(1) - 2.0) < 1e-3;
    if (safe && !was_safe) {
        safe_since_cycle = avr->cycle;
    }
    was_safe = safe;
}

static void on_pwm(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    *(uint32_t *)param = value;
    note_safe();
}

static void on_adc_trigger(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    double theta = y0_deg + (noise_deg > 0.0 ? noise_deg * gauss() : 0.0);
    double volts = (theta / 180.0 + 0.5) * 5.0;
    if (volts < 0.0) {
        volts = 0.0;
    } else if (volts > 5.0) {
        volts = 5.0;
    }
    adc_conversions++;
    avr_raise_irq(adc0_irq, (uint32_t)lround(volts * 1000.0));
}

static void flush_tx(void)
{
    size_t off = 0;
    while (off < txq_n) {
        ssize_t n = write(pty_master, txq + off, txq_n - off);
        if (n <= 0) {
            break; /* nobody reads (EAGAIN) or the slave is closed: the bytes are lost */
        }
        off += (size_t)n;
    }
    txq_n = 0;
}

static void tx_put(uint8_t b)
{
    if (txq_n >= TXQ) {
        flush_tx();
    }
    if (txq_n < TXQ) {
        txq[txq_n++] = b;
    }
}

static void on_busy_pin(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (value && !busy_pin) {
        busy_pin_since = avr->cycle;
        busy_pin_pulses++;
    } else if (!value && busy_pin) {
        busy_pin_cycles += avr->cycle - busy_pin_since;
    }
    busy_pin = value != 0u;
}

static void on_uart_out(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    uart_tx_bytes++;
    uint8_t b = (uint8_t)value;
    if (!pending_fault) {
        tx_put(b);
        return;
    }
    if (b != 0u && frame_n < sizeof frame_buf) {
        frame_buf[frame_n++] = b; /* hold the frame until its delimiter */
        return;
    }
    if (frame_n == 0u) {
        tx_put(b);
        return;
    }
    if (pending_fault == 1) {
        size_t n = 5u + (size_t)(uniform() * 60.0);
        for (size_t i = 0; i < n; i++) {
            tx_put((uint8_t)(1u + (uint32_t)(uniform() * 255.0)));
        }
        tx_put(0u);
    } else if (pending_fault == 2) {
        frame_n /= 2u;
    } else {
        uint8_t x = (uint8_t)(frame_buf[frame_n / 2u] ^ 0x5Au);
        frame_buf[frame_n / 2u] = x ? x : 0x5Au;
    }
    for (size_t i = 0; i < frame_n; i++) {
        tx_put(frame_buf[i]);
    }
    tx_put(0u);
    frame_n = 0u;
    pending_fault = 0;
    faults_applied++;
}

static void on_xon(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 1;
}

static void on_xoff(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 0;
}

/* Sleep through the MCU's idle time to its deadline on the wall clock, as simavr's own raw
 * callback does, counting the cycles spent asleep (busy = all - asleep). */
static void sleep_rt(avr_t *a, avr_cycle_count_t how_long)
{
    slept_cycles += how_long + 1u;
    uint64_t deadline_ns = avr_cycles_to_nsec(a, a->cycle + how_long);
    uint64_t now_ns = avr_get_time_stamp(a);
    if (now_ns < deadline_ns) {
        uint64_t us = (deadline_ns - now_ns) / 1000u;
        if (us > 0u) {
            usleep((useconds_t)us);
        }
    }
}

static void poll_line(void)
{
    flush_tx();
    uint8_t buf[512];
    size_t room = RXQ - (rxq_head - rxq_tail);
    if (room > sizeof buf) {
        room = sizeof buf;
    }
    if (room > 0u) {
        ssize_t n = read(pty_master, buf, room);
        for (ssize_t i = 0; i < n; i++) {
            rxq[rxq_head++ % RXQ] = buf[i];
        }
    }
    while (uart_xon && rxq_tail != rxq_head) {
        uart_rx_bytes++;
        last_rx_cycle = avr->cycle;
        avr_raise_irq(uart_in_irq, rxq[rxq_tail++ % RXQ]);
    }
}

static void print_status(void)
{
    double t_s = (double)avr->cycle / (double)F_CPU_HZ;
    printf("{\"cycle\": %llu, \"t_s\": %.6f, \"slept_cycles\": %llu, \"u1_v\": %.6f, "
           "\"u2_v\": %.6f, \"ocr1a\": %u, \"ocr1b\": %u, \"theta_deg\": %.6f, "
           "\"plant_steps\": %llu, \"uart_tx_bytes\": %llu, \"uart_rx_bytes\": %llu, "
           "\"adc_conversions\": %llu, \"faults_applied\": %llu, \"last_rx_t_s\": %.6f, "
           "\"safe\": %d, \"safe_since_t_s\": %.6f, \"busy_pin_cycles\": %llu, "
           "\"busy_pin_pulses\": %llu, \"state\": %d}\n",
           (unsigned long long)avr->cycle, t_s, (unsigned long long)slept_cycles, valve_v(0),
           valve_v(1), (unsigned)ocr1a, (unsigned)ocr1b, y0_deg,
           (unsigned long long)plant_steps, (unsigned long long)uart_tx_bytes,
           (unsigned long long)uart_rx_bytes, (unsigned long long)adc_conversions,
           (unsigned long long)faults_applied, (double)last_rx_cycle / (double)F_CPU_HZ, was_safe,
           (double)safe_since_cycle / (double)F_CPU_HZ, (unsigned long long)busy_pin_cycles,
           (unsigned long long)busy_pin_pulses, (int)avr->state);
    fflush(stdout);
}

static void poll_stdin(void)
{
    static char line[256];
    static size_t n;
    char c;
    for (;;) {
        ssize_t r = read(STDIN_FILENO, &c, 1);
        if (r == 0) {
            stop_flag = 1; /* end of input */
            return;
        }
        if (r < 0) {
            return;
        }
        if (c != '\n') {
            if (n + 1u < sizeof line) {
                line[n++] = c;
            }
            continue;
        }
        line[n] = '\0';
        n = 0;
        if (strcmp(line, "status") == 0) {
            print_status();
        } else if (strcmp(line, "reset") == 0) {
            avr_reset(avr);
            printf("{\"reset\": true, \"cycle\": %llu}\n", (unsigned long long)avr->cycle);
            fflush(stdout);
        } else if (strcmp(line, "garbage") == 0) {
            pending_fault = 1;
        } else if (strcmp(line, "cut") == 0) {
            pending_fault = 2;
        } else if (strcmp(line, "crc") == 0) {
            pending_fault = 3;
        } else if (strcmp(line, "rxgarbage") == 0) {
            for (int i = 0; i < 40 && rxq_head - rxq_tail < RXQ; i++) {
                rxq[rxq_head++ % RXQ] = (uint8_t)(1u + (uint32_t)(uniform() * 255.0));
            }
            if (rxq_head - rxq_tail < RXQ) {
                rxq[rxq_head++ % RXQ] = 0u;
            }
        } else if (strcmp(line, "profile") == 0) {
            printf("{\"profile\": [");
            int first = 1;
            for (uint32_t w = 0; w < 131072u; w++) {
                if (pc_hist[w]) {
                    printf("%s[%u, %u]", first ? "" : ", ", (unsigned)(w * 2u), pc_hist[w]);
                    first = 0;
                }
            }
            printf("]}\n");
            fflush(stdout);
        } else if (strcmp(line, "quit") == 0) {
            stop_flag = 1;
        }
    }
}

static void on_signal(int sig)
{
    (void)sig;
    stop_flag = 1;
}

static int arg_double(int argc, char **argv, int *i, const char *name, double *out)
{
    if (strcmp(argv[*i], name) != 0) {
        return 0;
    }
    if (*i + 1 >= argc) {
        fprintf(stderr, "pam_sim: %s needs a value\n", name);
        exit(2);
    }
    char *end;
    *out = strtod(argv[++*i], &end);
    if (*end != '\0' || !isfinite(*out)) {
        fprintf(stderr, "pam_sim: %s: not a number: %s\n", name, argv[*i]);
        exit(2);
    }
    return 1;
}

int main(int argc, char **argv)
{
    if (argc < 2) {
        fprintf(stderr, "usage: pam_sim FIRMWARE.elf [--a1 --a2 --b1 --b2 X] [--noise-deg S] "
                        "[--seed N]\n");
        return 2;
    }
    double seed = 0.0;
    for (int i = 2; i < argc; i++) {
        if (!(arg_double(argc, argv, &i, "--a1", &a1) || arg_double(argc, argv, &i, "--a2", &a2) ||
              arg_double(argc, argv, &i, "--b1", &b1) || arg_double(argc, argv, &i, "--b2", &b2) ||
              arg_double(argc, argv, &i, "--noise-deg", &noise_deg) ||
              arg_double(argc, argv, &i, "--seed", &seed))) {
            fprintf(stderr, "pam_sim: unknown argument %s\n", argv[i]);
            return 2;
        }
    }
    rng_state ^= (uint64_t)seed * 0xD1B54A32D192ED03u + 1u;

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(argv[1], &fw) != 0) {
        fprintf(stderr, "pam_sim: cannot read %s\n", argv[1]);
        return 1;
    }
    avr = avr_make_mcu_by_name("atmega2560");
    if (!avr) {
        fprintf(stderr, "pam_sim: simavr has no atmega2560\n");
        return 1;
    }
    avr_init(avr);
    avr->log = LOG_ERROR;
    avr_load_firmware(avr, &fw);
    avr->frequency = F_CPU_HZ;
    avr->vcc = avr->avcc = avr->aref = 5000;
    avr->sleep = sleep_rt;

    /* the pty: raw, non-blocking; the slave stays open so the pty outlives a server restart */
    int slave = -1;
    if (openpty(&pty_master, &slave, NULL, NULL, NULL) != 0) {
        perror("pam_sim: openpty");
        return 1;
    }
    struct termios tio;
    if (tcgetattr(slave, &tio) == 0) {
        cfmakeraw(&tio);
        tcsetattr(slave, TCSANOW, &tio);
    }
    fcntl(pty_master, F_SETFL, fcntl(pty_master, F_GETFL) | O_NONBLOCK);
    fcntl(STDIN_FILENO, F_SETFL, fcntl(STDIN_FILENO, F_GETFL) | O_NONBLOCK);

    /* the UART: no console echo of its own; our hooks on output, flow control and input */
    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)AVR_UART_FLAG_STDIO;
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            on_uart_out, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            on_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            on_xoff, NULL);
    uart_in_irq = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    /* the valves and the potentiometer */
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('1'), TIMER_IRQ_OUT_PWM0),
                            on_pwm, &ocr1a);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('1'), TIMER_IRQ_OUT_PWM1),
                            on_pwm, &ocr1b);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_OUT_TRIGGER),
                            on_adc_trigger, NULL);
    adc0_irq = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 7), on_busy_pin,
                            NULL);
    avr_cycle_timer_register_usec(avr, PLANT_PERIOD_US, plant_tick, NULL);

    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    signal(SIGPIPE, SIG_IGN);
    printf("pty %s\n", ttyname(slave));
    fflush(stdout);

    avr_cycle_count_t next_poll = 0;
    uint32_t stdin_every = 0;
    while (!stop_flag) {
        int st = avr_run(avr);
        if (st == cpu_Done || st == cpu_Crashed) {
            fprintf(stderr, "pam_sim: the MCU stopped (state %d) at cycle %llu\n", st,
                    (unsigned long long)avr->cycle);
            print_status();
            return 1;
        }
        if (avr->cycle >= next_poll) {
            next_poll = avr->cycle + POLL_CYCLES;
            if (avr->state == cpu_Running) {
                pc_hist[(avr->pc >> 1) & 131071u]++;
            }
            poll_line();
            if (++stdin_every >= 20u) { /* every 2 ms */
                stdin_every = 0;
                poll_stdin();
            }
        }
    }
    flush_tx();
    close(pty_master);
    close(slave);
    return 0;
}
