#include "pam_rig.h"

#include <string.h>

static void go_safe(struct pam_rig *rig)
{
    rig->u1_v = PAM_U0_V;
    rig->u2_v = PAM_U0_V;
}

void pam_rig_init(struct pam_rig *rig, const struct pam_rig_config *cfg)
{
    memset(rig, 0, sizeof *rig);
    rig->cfg = *cfg;
    if (rig->cfg.theta_sign != -1) {
        rig->cfg.theta_sign = 1;
    }
    pam_deframer_init(&rig->rx);
    rig->boot_left = PAM_BOOT_PACKETS;
    rig->timed_out = 1u; /* no command yet: the safe state */
    go_safe(rig);
}

/* Microseconds from then to now on the wrapping clock; 0 if then is (just) after now: a command
 * taken while the tick sampled its ADC is newer than the tick's time stamp, not 71 min old. */
static uint32_t age_us(uint32_t now_us, uint32_t then_us)
{
    uint32_t d = now_us - then_us;
    return d >= 0x80000000u ? 0u : d;
}

static int live(const struct pam_rig *rig, uint32_t now_us)
{
    return rig->have_cmd && !rig->timed_out &&
           age_us(now_us, rig->cmd_rx_us) <= rig->cfg.timeout_us;
}

int pam_rig_rx_byte(struct pam_rig *rig, uint8_t byte, uint32_t now_us)
{
    /* The per-byte path stays small; the packet's handling is a call of its own, so its register
     * saves are paid once per frame, not once per byte. */
    if (pam_deframer_feed(&rig->rx, byte) != PAM_FRAME_OK) {
        return 0;
    }
    return pam_rig_on_packet(rig, now_us);
}

int pam_rig_on_packet(struct pam_rig *rig, uint32_t now_us)
{
    struct pam_command cmd;
    if (pam_decode_command(rig->rx.pkt, rig->rx.pkt_len, &cmd) != PAM_CMD_OK) {
        rig->cmd_bad++;
        return 0;
    }
    if (rig->boot_left) {
        rig->cmd_ignored_boot++;
        return 0;
    }
    if (live(rig, now_us) && pam_seq_delta(cmd.seq, rig->cmd_seq) <= 0) {
        rig->cmd_stale++; /* not newer than the one in force */
        return 0;
    }
    rig->have_cmd = 1u;
    rig->timed_out = 0u;
    rig->cmd_seq = cmd.seq;
    rig->cmd_rx_us = now_us;
    rig->cmd_ok++;
    float u1 = rig->u1_v;
    float u2 = rig->u2_v;
    rig->hold = (cmd.flags & PAM_CMD_HOLD) ? 1u : 0u;
    if (rig->hold) {
        go_safe(rig);
    } else {
        rig->u1_v = cmd.u1_v;
        rig->u2_v = cmd.u2_v;
    }
    return rig->u1_v != u1 || rig->u2_v != u2;
}

void pam_rig_overrun(struct pam_rig *rig)
{
    rig->overrun = 1u;
}

uint8_t pam_rig_status(const struct pam_rig *rig, uint32_t now_us)
{
    uint8_t st = 0u;
    if (rig->boot_left || !rig->have_cmd || rig->timed_out ||
        age_us(now_us, rig->cmd_rx_us) > rig->cfg.timeout_us) {
        st |= PAM_STATUS_HOLDING | PAM_STATUS_CMD_TIMEOUT;
    }
    return st;
}

size_t pam_rig_tick(struct pam_rig *rig, uint16_t adc, uint32_t now_us, uint8_t *out, size_t cap,
                    int *changed)
{
    *changed = 0;
    if (cap < PAM_MEAS_FRAME_MAX) {
        return 0u;
    }
    /* 64-bit time from the wrapping 32-bit microsecond clock. */
    if (rig->started && now_us < rig->last_now_us) {
        rig->t_hi++;
    }
    rig->started = 1u;
    rig->last_now_us = now_us;
    /* The command timeout (the software watchdog), checked here, on the timer's tick. */
    if (rig->have_cmd && !rig->timed_out &&
        age_us(now_us, rig->cmd_rx_us) > rig->cfg.timeout_us) {
        rig->timed_out = 1u;
        rig->timeouts++;
        float u1 = rig->u1_v;
        float u2 = rig->u2_v;
        go_safe(rig);
        *changed = rig->u1_v != u1 || rig->u2_v != u2;
    }
    struct pam_measurement m;
    m.status = pam_rig_status(rig, now_us);
    if (rig->hold) {
        m.status |= PAM_STATUS_HOLDING;
    }
    if (rig->overrun) {
        m.status |= PAM_STATUS_OVERRUN;
        rig->overrun = 0u;
    }
    if (adc < rig->cfg.adc_min_valid || adc > rig->cfg.adc_max_valid) {
        m.status |= PAM_STATUS_SENSOR_FAULT;
    }
    rig->meas_seq = rig->meas_seq + 1u ? rig->meas_seq + 1u : 1u; /* 0 means "none": skip it */
    m.seq = rig->meas_seq;
    if (rig->have_cmd) {
        uint32_t age = age_us(now_us, rig->cmd_rx_us);
        m.echo_seq = rig->cmd_seq;
        m.echo_age_us = age > 0xFFFFFFFEu ? 0xFFFFFFFEu : age;
    } else {
        m.echo_seq = 0u;
        m.echo_age_us = PAM_ECHO_AGE_NONE;
    }
    m.t_us = ((uint64_t)rig->t_hi << 32) | now_us;
    m.theta_deg = (float)rig->cfg.theta_sign * ((float)adc - rig->cfg.theta_zero_count) *
                  rig->cfg.theta_deg_per_count;
    uint8_t pkt[PAM_MEASUREMENT_SIZE];
    size_t n = pam_encode_measurement(&m, pkt, sizeof pkt);
    if (rig->boot_left) {
        rig->boot_left--;
    }
    return pam_frame_encode(pkt, n, out, cap);
}
