/* The rig's state machine: commands in, measurements out, the safe state (docs/rig-protocol.md
 * sections 5.1, 5.3 and 10). Portable: the board layer passes in bytes, ADC readings and the
 * time, and writes out the valve voltages and frames this returns.
 *
 * - A valid command is applied at once (pam_rig_rx_byte returns 1: write the outputs now); HOLD
 *   puts both valves at PAM_U0_V. While a command is live, only newer seqs are accepted.
 * - No valid command for timeout_us: the safe state (both at PAM_U0_V), HOLDING | CMD_TIMEOUT,
 *   until a valid command comes (accepted whatever its seq).
 * - After reset: the first PAM_BOOT_PACKETS measurements carry HOLDING | CMD_TIMEOUT and no
 *   command is accepted before they have gone, so a server that was running trips.
 * - The sign convention: u = (u1 - u2) / 2 > 0 raises theta; theta = sign * (adc - zero) * scale.
 */
#ifndef PAM_RIG_H
#define PAM_RIG_H

#include <stddef.h>
#include <stdint.h>

#include "pam_frame.h"
#include "pam_wire.h"

#define PAM_U0_V 2.0f
#define PAM_BOOT_PACKETS 3u
/* A measurement frame: 40 bytes + CRC, COBS, delimiter. */
#define PAM_MEAS_FRAME_MAX (PAM_MEASUREMENT_SIZE + PAM_CRC_SIZE + 2u)

struct pam_rig_config {
    uint32_t timeout_us;       /* command timeout (50 ms recommended) */
    float theta_deg_per_count; /* potentiometer scale, deg per ADC unit */
    float theta_zero_count;    /* ADC units at theta = 0 */
    int8_t theta_sign;         /* +1 or -1: the wiring of the potentiometer */
    uint16_t adc_min_valid;    /* readings outside [min, max] are a sensor fault (open wiper) */
    uint16_t adc_max_valid;
};

struct pam_rig {
    struct pam_rig_config cfg;
    struct pam_deframer rx;
    uint32_t meas_seq;
    uint32_t cmd_seq;
    uint32_t cmd_rx_us;
    uint32_t last_now_us;
    uint32_t t_hi; /* high word of the 64-bit microsecond clock (the 32-bit one wraps) */
    float u1_v;    /* the valve voltages in force */
    float u2_v;
    uint8_t have_cmd;
    uint8_t hold; /* the command in force asks for HOLD */
    uint8_t timed_out;
    uint8_t boot_left;
    uint8_t overrun;
    uint8_t started;
    /* counters */
    uint16_t cmd_ok;
    uint16_t cmd_bad;
    uint16_t cmd_stale;
    uint16_t cmd_ignored_boot;
    uint16_t timeouts;
};

void pam_rig_init(struct pam_rig *rig, const struct pam_rig_config *cfg);

/* One byte from the line at now_us. Returns 1 when the valve voltages changed: write them now. */
int pam_rig_rx_byte(struct pam_rig *rig, uint8_t byte, uint32_t now_us);

/* The packet the deframer (rig->rx) just completed, at now_us: what pam_rig_rx_byte does with a
 * frame. Returns 1 when the valve voltages changed. */
#if defined(__GNUC__)
__attribute__((noinline))
#endif
int pam_rig_on_packet(struct pam_rig *rig, uint32_t now_us);

/* The tick at now_us with the ADC reading adc: checks the command timeout (*changed = 1 when
 * that moved the valves to the safe state), builds the measurement frame into out (cap bytes,
 * at least PAM_MEAS_FRAME_MAX) and returns its length (0 if cap is too short). */
size_t pam_rig_tick(struct pam_rig *rig, uint16_t adc, uint32_t now_us, uint8_t *out, size_t cap,
                    int *changed);

/* Note a missed tick deadline: OVERRUN in the next measurement. */
void pam_rig_overrun(struct pam_rig *rig);

/* The status bits the next measurement would carry now (without sensor bits). */
uint8_t pam_rig_status(const struct pam_rig *rig, uint32_t now_us);

#endif
