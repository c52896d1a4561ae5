/* The ATmega2560 (Arduino Mega 2560) board layer: the potentiometer on ADC0 (A0), the two valve
 * voltages as 4 kHz 12-bit PWM on OC1A (D11, valve 1) and OC1B (D12, valve 2) into RC filters,
 * the line on USART0 (the board's USB serial) at 1 Mbaud, the hardware watchdog. Everything the
 * protocol needs is in the portable core (../../core); this file only moves bytes, readings and
 * duty cycles between it and the pins. See firmware/README.md for the wiring and why PWM.
 *
 * Timing: Timer1 runs the PWM and is the clock: its overflow (every 250 us) counts time and
 * every 20th one is a 5 ms tick. At a tick four ADC conversions run back to back under the ADC
 * interrupt (the CPU sleeps meanwhile); their sum (0..4092) is theta's reading. Received bytes go
 * through a ring buffer to the core in the main loop; a command that changes the outputs is
 * written to OCR1A/OCR1B at once. Frames leave through a ring buffer drained by the UDRE
 * interrupt. The main loop sleeps (idle) whenever there is nothing to do.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <stdint.h>

#include "pam_rig.h"

#ifndef F_CPU
#define F_CPU 16000000UL
#endif

#define PWM_TOP 3999u          /* 16 MHz / 4000 = 4 kHz, 4000 steps (about 12 bits) */
#define OVF_US 250u            /* one Timer1 period */
#define OVF_PER_TICK 20u       /* 20 x 250 us = 5 ms */
#define VALVE_FULL_SCALE_V 5.0f /* duty 1 = the 5 V supply, after the RC filter */
#define ADC_SAMPLES 4u
#define RX_SIZE 128u /* powers of two */
#define TX_SIZE 128u
#define RX_BATCH 48u

/* The potentiometer: 0..5 V over -90..+90 deg; four 10-bit samples summed (0..4092). */
#define THETA_ZERO 2048.0f
#define THETA_DEG_PER_UNIT (180.0f / 4096.0f)
#ifndef THETA_SIGN
#define THETA_SIGN 1
#endif
#define CMD_TIMEOUT_US 50000u

static volatile uint32_t ovf_count;
static volatile uint8_t tick_phase;
static volatile uint8_t tick_due;
static volatile uint8_t tick_missed;

static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head;
static volatile uint8_t rx_tail;
static volatile uint8_t rx_overflow;
static volatile uint8_t rx_delims; /* 0x00 bytes received: frames ended, counted in the ISR */
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head;
static volatile uint8_t tx_tail;

static volatile uint16_t adc_sum;
static volatile uint8_t adc_n;
static volatile uint8_t adc_ready;

static struct pam_rig rig;

/* D13 (PB7, the board's LED) is high while the core works on a command or a tick: a scope (or
 * the simavr harness) sees the busy time per tick on it. */
#define BUSY_ON() (PORTB |= _BV(PB7))
#define BUSY_OFF() (PORTB &= (uint8_t)~_BV(PB7))

ISR(TIMER1_OVF_vect)
{
    ovf_count++;
    if (++tick_phase >= OVF_PER_TICK) {
        tick_phase = 0u;
        if (tick_due) {
            tick_missed = 1u;
        }
        tick_due = 1u;
    }
}

ISR(USART0_RX_vect)
{
    uint8_t b = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1u) & (RX_SIZE - 1u));
    if (next == rx_tail) {
        rx_overflow = 1u; /* dropped: the deframer resynchronises on the next 0x00 */
        return;
    }
    rx_buf[rx_head] = b;
    rx_head = next;
    if (b == 0u) {
        rx_delims++;
    }
}

ISR(USART0_UDRE_vect)
{
    if (tx_tail == tx_head) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail];
    tx_tail = (uint8_t)((tx_tail + 1u) & (TX_SIZE - 1u));
}

ISR(ADC_vect)
{
    adc_sum = (uint16_t)(adc_sum + ADC);
    if (++adc_n < ADC_SAMPLES) {
        ADCSRA |= _BV(ADSC);
    } else {
        adc_ready = 1u;
    }
}

/* Microseconds since reset, wrapping at 2**32 (about 71 minutes). */
static uint32_t micros(void)
{
    uint8_t sreg = SREG;
    cli();
    uint32_t ovf = ovf_count;
    uint16_t tcnt = TCNT1;
    if ((TIFR1 & _BV(TOV1)) && tcnt < PWM_TOP / 2u) {
        ovf++; /* an overflow is pending: it happened before TCNT1 was read */
    }
    SREG = sreg;
    return ovf * OVF_US + (uint32_t)(tcnt >> 4); /* 16 counts per us */
}

static uint8_t rx_fill(void)
{
    return (uint8_t)((rx_head - rx_tail) & (RX_SIZE - 1u));
}

static int rx_ready(uint8_t delims_seen)
{
    return rx_tail != rx_head && (rx_delims != delims_seen || rx_fill() >= RX_SIZE / 2u);
}

static uint16_t duty(float v)
{
    float c = v * ((float)(PWM_TOP + 1u) / VALVE_FULL_SCALE_V) + 0.5f;
    if (!(c > 0.0f)) {
        return 0u;
    }
    return c >= (float)PWM_TOP ? (uint16_t)PWM_TOP : (uint16_t)c;
}

static void valves_write(float u1_v, float u2_v)
{
    uint16_t a = duty(u1_v);
    uint16_t b = duty(u2_v);
    uint8_t sreg = SREG;
    cli(); /* 16-bit registers: one atomic pair of writes */
    OCR1A = a;
    OCR1B = b;
    SREG = sreg;
}

static void uart_write(const uint8_t *p, size_t n)
{
    for (size_t i = 0; i < n; i++) {
        uint8_t next = (uint8_t)((tx_head + 1u) & (TX_SIZE - 1u));
        if (next == tx_tail) {
            break; /* full: the rest of this frame is lost; the next one begins with 0x00 */
        }
        tx_buf[tx_head] = p[i];
        tx_head = next;
    }
    UCSR0B |= _BV(UDRIE0);
}

static void board_init(void)
{
    /* The valves first: safe state (2 V both) before anything else runs. */
    DDRB |= _BV(PB5) | _BV(PB6) | _BV(PB7);
    TCCR1A = _BV(COM1A1) | _BV(COM1B1) | _BV(WGM11);  /* fast PWM, TOP = ICR1 (mode 14) */
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS10);     /* no prescaler */
    ICR1 = PWM_TOP;
    valves_write(PAM_U0_V, PAM_U0_V);
    TIMSK1 = _BV(TOIE1);
    /* USART0: 1 Mbaud (U2X, UBRR 1: exact at 16 MHz), 8N1, RX interrupt. */
    UCSR0A = _BV(U2X0);
    UBRR0 = 1u;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    /* ADC0 against AVcc, 125 kHz ADC clock (prescaler 128), interrupt on completion. */
    ADMUX = _BV(REFS0);
    ADCSRB = 0u;
    DIDR0 = _BV(ADC0D);
    ADCSRA = _BV(ADEN) | _BV(ADIE) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0);
    set_sleep_mode(SLEEP_MODE_IDLE);
}

int main(void)
{
    wdt_reset();
    wdt_enable(WDTO_60MS); /* a hung loop resets the MCU; the boot puts the valves safe */
    board_init();
    const struct pam_rig_config cfg = {
        CMD_TIMEOUT_US, THETA_DEG_PER_UNIT, THETA_ZERO, THETA_SIGN, 16u, 4076u,
    };
    pam_rig_init(&rig, &cfg);
    uart_write((const uint8_t *)"\0", 1u); /* end whatever partial frame the line holds */
    sei();
    uint8_t frame[PAM_MEAS_FRAME_MAX];
    uint8_t sampling = 0u;
    uint8_t delims_seen = 0u;
    uint32_t t_sample = 0u;
    for (;;) {
        wdt_reset();
        /* Bytes are handed to the core once a frame has ended (or the buffer is half full), not
         * one wake-up per byte; at most RX_BATCH bytes per pass, so a flood on the line cannot
         * starve the tick (or the watchdog); one time stamp per batch. */
        if (rx_ready(delims_seen)) {
            BUSY_ON();
            uint32_t now = micros();
            for (uint8_t i = 0; i < RX_BATCH && rx_tail != rx_head; i++) {
                uint8_t b = rx_buf[rx_tail];
                rx_tail = (uint8_t)((rx_tail + 1u) & (RX_SIZE - 1u));
                if (b == 0u) {
                    delims_seen++; /* a delimiter the ISR counted, now taken */
                }
                if (pam_rig_rx_byte(&rig, b, now)) {
                    valves_write(rig.u1_v, rig.u2_v);
                }
            }
            BUSY_OFF();
        }
        if (tick_due && !sampling) {
            tick_due = 0u;
            if (tick_missed) {
                tick_missed = 0u;
                pam_rig_overrun(&rig);
            }
            t_sample = micros();
            adc_sum = 0u;
            adc_n = 0u;
            adc_ready = 0u;
            sampling = 1u;
            ADCSRA |= _BV(ADSC);
        }
        if (sampling && adc_ready) {
            BUSY_ON();
            sampling = 0u;
            int changed = 0;
            size_t n = pam_rig_tick(&rig, adc_sum, t_sample, frame, sizeof frame, &changed);
            if (changed) {
                valves_write(rig.u1_v, rig.u2_v);
            }
            uart_write(frame, n);
            BUSY_OFF();
        }
        cli();
        if (!rx_ready(delims_seen) && !(tick_due && !sampling) && !(sampling && adc_ready)) {
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}
