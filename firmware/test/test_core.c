/* Host tests of the portable core against firmware/golden/packets.txt (the file the Python
 * codec's tests read too), and of the rig's state machine. Build and run: make host-test. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "pam_frame.h"
#include "pam_rig.h"
#include "pam_wire.h"

static int failures;
static int checks;

#define CHECK(cond)                                                                    \
    do {                                                                               \
        checks++;                                                                      \
        if (!(cond)) {                                                                 \
            failures++;                                                                \
            fprintf(stderr, "%s:%d: check failed: %s\n", __FILE__, __LINE__, #cond);   \
        }                                                                              \
    } while (0)

static size_t unhex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = strlen(s);
    if (n % 2u || n / 2u > cap) {
        return (size_t)-1;
    }
    for (size_t i = 0; i < n / 2u; i++) {
        unsigned v;
        if (sscanf(s + 2u * i, "%2x", &v) != 1) {
            return (size_t)-1;
        }
        out[i] = (uint8_t)v;
    }
    return n / 2u;
}

static int same_hex(const uint8_t *b, size_t n, const char *hex)
{
    uint8_t want[256];
    size_t m = unhex(hex, want, sizeof want);
    return m == n && memcmp(b, want, n) == 0;
}

/* Feed a whole frame (delimiter included) to a deframer; the status of its last byte. */
static enum pam_frame_status feed_all(struct pam_deframer *d, const uint8_t *b, size_t n)
{
    enum pam_frame_status st = PAM_FRAME_NONE;
    for (size_t i = 0; i < n; i++) {
        st = pam_deframer_feed(d, b[i]);
    }
    return st;
}

static void golden(const char *path)
{
    FILE *f = fopen(path, "r");
    CHECK(f != NULL);
    if (f == NULL) {
        return;
    }
    char line[1024];
    int n_c = 0, n_m = 0, n_crc = 0, n_bad = 0;
    while (fgets(line, sizeof line, f)) {
        line[strcspn(line, "\r\n")] = '\0';
        if (line[0] == '#' || line[0] == '\0') {
            continue;
        }
        char kind[8], a[128], b[128], c[128], d[128], e[128], g[128], h[256], i[256];
        uint8_t buf[256], fr[128];
        if (sscanf(line, "%7s", kind) != 1) {
            continue;
        }
        if (strcmp(kind, "CRC") == 0) {
            unsigned want;
            CHECK(sscanf(line, "CRC %127s %x", a, &want) == 2);
            size_t n = unhex(a, buf, sizeof buf);
            CHECK(pam_crc16(buf, n) == want);
            n_crc++;
        } else if (strcmp(kind, "C") == 0) {
            CHECK(sscanf(line, "C %127s %127s %127s %127s %255s %255s", a, b, c, d, h, i) == 6);
            uint8_t pkt[64];
            size_t n = unhex(h, pkt, sizeof pkt);
            struct pam_command cmd;
            CHECK(pam_decode_command(pkt, n, &cmd) == PAM_CMD_OK);
            CHECK(cmd.seq == (uint32_t)strtoul(a, NULL, 10));
            CHECK(cmd.flags == (uint8_t)strtoul(b, NULL, 10));
            CHECK(cmd.u1_v == (float)strtod(c, NULL));
            CHECK(cmd.u2_v == (float)strtod(d, NULL));
            /* the frame: encode matches, and the deframer gives the packet back */
            size_t fn = pam_frame_encode(pkt, n, fr, sizeof fr);
            CHECK(same_hex(fr, fn, i));
            struct pam_deframer df;
            pam_deframer_init(&df);
            CHECK(feed_all(&df, fr, fn) == PAM_FRAME_OK);
            CHECK(df.pkt_len == n && memcmp(df.pkt, pkt, n) == 0);
            n_c++;
        } else if (strcmp(kind, "M") == 0) {
            CHECK(sscanf(line, "M %127s %127s %127s %127s %127s %127s %255s %255s", a, b, c, d,
                         e, g, h, i) == 8);
            struct pam_measurement m;
            m.seq = (uint32_t)strtoul(a, NULL, 10);
            m.echo_seq = (uint32_t)strtoul(b, NULL, 10);
            m.echo_age_us = (uint32_t)strtoul(c, NULL, 10);
            m.t_us = (uint64_t)strtoull(d, NULL, 10);
            m.status = (uint8_t)strtoul(e, NULL, 10);
            m.theta_deg = (float)strtod(g, NULL);
            size_t n = pam_encode_measurement(&m, buf, sizeof buf);
            CHECK(same_hex(buf, n, h));
            size_t fn = pam_frame_encode(buf, n, fr, sizeof fr);
            CHECK(same_hex(fr, fn, i));
            n_m++;
        } else if (strcmp(kind, "BAD") == 0) {
            CHECK(sscanf(line, "BAD %127s %255s", a, h) == 2);
            size_t n = unhex(h, buf, sizeof buf);
            struct pam_deframer df;
            pam_deframer_init(&df);
            buf[n] = 0u;
            CHECK(feed_all(&df, buf, n + 1u) == PAM_FRAME_ERROR);
            if (strcmp(a, "crc") == 0) {
                CHECK(df.crc_errors == 1u);
            } else if (strcmp(a, "cobs") == 0) {
                CHECK(df.cobs_errors == 1u);
            } else {
                CHECK(df.short_frames == 1u);
            }
            n_bad++;
        }
    }
    fclose(f);
    CHECK(n_c >= 5 && n_m >= 5 && n_crc >= 1 && n_bad >= 3);
    printf("golden: %d commands, %d measurements, %d CRCs, %d bad frames\n", n_c, n_m, n_crc,
           n_bad);
}

static void floats(void)
{
    const float vals[] = {0.0f, -0.0f, 1.0f, -3.25f, 5.0f, 0.15625f, 1e-40f, 3.4e38f, -45.0f};
    for (size_t i = 0; i < sizeof vals / sizeof vals[0]; i++) {
        double d = (double)vals[i];
        uint64_t want;
        memcpy(&want, &d, sizeof want);
        CHECK(pam_f32_to_f64_bits(vals[i]) == want);
        /* back: exact, but for float subnormals, which are flushed to zero */
        CHECK(pam_f64_bits_to_f32(want) == (fabsf(vals[i]) < 1.2e-38f ? 0.0f : vals[i]));
    }
    CHECK(pam_f32_to_f64_bits(NAN) == UINT64_C(0x7FF8000000000000));
    CHECK(isnan(pam_f64_bits_to_f32(UINT64_C(0x7FF8000000000001))));
    CHECK(isinf(pam_f64_bits_to_f32(UINT64_C(0x47F0000000000000)))); /* 2**128 */
    /* round to nearest against the host's own conversion */
    const double ds[] = {3.3, 0.7, 2.0000001, 4.999999999, 1.0 / 3.0, 1e-300, 1.00000005960464478};
    for (size_t i = 0; i < sizeof ds / sizeof ds[0]; i++) {
        uint64_t bits;
        memcpy(&bits, &ds[i], sizeof bits);
        float want = (float)ds[i];
        if (fabs(ds[i]) < 1.2e-38) {
            want = 0.0f;
        }
        CHECK(pam_f64_bits_to_f32(bits) == want);
    }
}

static size_t make_cmd_frame(uint32_t seq, uint8_t flags, double u1, double u2, uint8_t *fr,
                             size_t cap)
{
    uint8_t p[PAM_COMMAND_SIZE] = {'P', 'A', 'M', 'C', 1};
    uint64_t b1, b2;
    memcpy(&b1, &u1, sizeof b1);
    memcpy(&b2, &u2, sizeof b2);
    p[5] = flags;
    pam_put_be32(p + 8, seq);
    pam_put_be64(p + 16, b1);
    pam_put_be64(p + 24, b2);
    return pam_frame_encode(p, sizeof p, fr, cap);
}

static int send_cmd(struct pam_rig *rig, uint32_t seq, uint8_t flags, double u1, double u2,
                    uint32_t now)
{
    uint8_t fr[64];
    size_t n = make_cmd_frame(seq, flags, u1, u2, fr, sizeof fr);
    int changed = 0;
    for (size_t i = 0; i < n; i++) {
        changed |= pam_rig_rx_byte(rig, fr[i], now);
    }
    return changed;
}

static uint8_t tick_status(struct pam_rig *rig, uint16_t adc, uint32_t now, float *theta,
                           int *changed)
{
    uint8_t fr[PAM_MEAS_FRAME_MAX];
    size_t n = pam_rig_tick(rig, adc, now, fr, sizeof fr, changed);
    CHECK(n > 0u);
    struct pam_deframer d;
    pam_deframer_init(&d);
    CHECK(feed_all(&d, fr, n) == PAM_FRAME_OK);
    CHECK(d.pkt_len == PAM_MEASUREMENT_SIZE);
    *theta = pam_f64_bits_to_f32(pam_get_be64(d.pkt + 32));
    return d.pkt[5];
}

static void rig_rules(void)
{
    struct pam_rig_config cfg = {50000u, 0.1f, 2048.0f, 1, 16u, 4080u};
    struct pam_rig rig;
    pam_rig_init(&rig, &cfg);
    float th;
    int ch;
    uint32_t t = 1000u;
    /* boot: the safe state, 3 measurements with HOLDING | CMD_TIMEOUT, commands ignored */
    CHECK(rig.u1_v == 2.0f && rig.u2_v == 2.0f);
    for (int i = 0; i < 3; i++) {
        CHECK(send_cmd(&rig, 1u + (uint32_t)i, 0u, 3.0, 1.0, t) == 0);
        uint8_t st = tick_status(&rig, 2148u, t, &th, &ch);
        CHECK(st == (PAM_STATUS_HOLDING | PAM_STATUS_CMD_TIMEOUT));
        CHECK(th == 10.0f); /* (2148 - 2048) * 0.1 */
        t += 5000u;
    }
    CHECK(rig.cmd_ignored_boot == 3u);
    /* a command is applied at once */
    CHECK(send_cmd(&rig, 10u, 0u, 3.0, 1.0, t) == 1);
    CHECK(rig.u1_v == 3.0f && rig.u2_v == 1.0f);
    CHECK(tick_status(&rig, 2048u, t + 100u, &th, &ch) == 0u);
    /* an older or equal seq while live is refused; a newer one taken */
    CHECK(send_cmd(&rig, 10u, 0u, 4.0, 0.0, t + 200u) == 0);
    CHECK(send_cmd(&rig, 9u, 0u, 4.0, 0.0, t + 300u) == 0);
    CHECK(rig.cmd_stale == 2u);
    CHECK(send_cmd(&rig, 11u, 0u, 4.0, 0.0, t + 400u) == 1);
    /* HOLD */
    CHECK(send_cmd(&rig, 12u, PAM_CMD_HOLD, 4.0, 0.0, t + 500u) == 1);
    CHECK(rig.u1_v == 2.0f && rig.u2_v == 2.0f);
    CHECK(tick_status(&rig, 2048u, t + 600u, &th, &ch) == PAM_STATUS_HOLDING);
    CHECK(send_cmd(&rig, 13u, 0u, 2.5, 1.5, t + 700u) == 1);
    /* bad commands: out of range, NaN, garbage: counted, outputs unchanged */
    CHECK(send_cmd(&rig, 14u, 0u, 5.5, 1.0, t + 800u) == 0);
    CHECK(send_cmd(&rig, 15u, 0u, NAN, 1.0, t + 800u) == 0);
    CHECK(rig.cmd_bad == 2u);
    for (int i = 0; i < 300; i++) {
        pam_rig_rx_byte(&rig, (uint8_t)(i % 255 + 1), t + 900u);
    }
    pam_rig_rx_byte(&rig, 0u, t + 900u);
    CHECK(rig.u1_v == 2.5f && rig.u2_v == 1.5f);
    CHECK(rig.rx.overflows == 1u);
    /* the command timeout: 50 ms after the last good command, the safe state */
    uint32_t t_last = t + 700u;
    CHECK(tick_status(&rig, 2048u, t_last + 50000u, &th, &ch) == 0u && ch == 0);
    CHECK(tick_status(&rig, 2048u, t_last + 50001u, &th, &ch) ==
          (PAM_STATUS_HOLDING | PAM_STATUS_CMD_TIMEOUT));
    CHECK(ch == 1 && rig.u1_v == 2.0f && rig.u2_v == 2.0f && rig.timeouts == 1u);
    /* after a timeout any seq is accepted (a restarted server starts at 1) */
    CHECK(send_cmd(&rig, 1u, 0u, 3.5, 0.5, t_last + 60000u) == 1);
    CHECK(tick_status(&rig, 2048u, t_last + 61000u, &th, &ch) == 0u);
    /* a command taken after the tick's time stamp (while its ADC sampled) is not 71 min old */
    CHECK(send_cmd(&rig, 2u, 0u, 3.5, 0.5, t_last + 61500u) == 0);
    CHECK(tick_status(&rig, 2048u, t_last + 61400u, &th, &ch) == 0u && ch == 0);
    /* sensor fault, sign, overrun, clock wrap */
    CHECK(tick_status(&rig, 3u, t_last + 62000u, &th, &ch) & PAM_STATUS_SENSOR_FAULT);
    rig.cfg.theta_sign = -1;
    pam_rig_overrun(&rig);
    CHECK(tick_status(&rig, 2148u, t_last + 63000u, &th, &ch) == PAM_STATUS_OVERRUN);
    CHECK(th == -10.0f);
    /* the microsecond clock wraps: echo age and timeout in wrapping arithmetic */
    pam_rig_init(&rig, &cfg);
    uint32_t w = 0xFFFFF000u;
    for (int i = 0; i < 3; i++) {
        (void)tick_status(&rig, 2048u, w, &th, &ch);
    }
    CHECK(send_cmd(&rig, 5u, 0u, 3.0, 1.0, w) == 1);
    CHECK(tick_status(&rig, 2048u, w + 10000u, &th, &ch) == 0u); /* wrapped past 0 */
    CHECK(rig.t_hi == 1u);
    CHECK(tick_status(&rig, 2048u, w + 60000u, &th, &ch) & PAM_STATUS_CMD_TIMEOUT);
    /* seq_delta */
    CHECK(pam_seq_delta(1u, 0xFFFFFFFFu) == 2);
    CHECK(pam_seq_delta(0xFFFFFFFFu, 1u) == -2);
    CHECK(pam_seq_delta(0x80000000u, 0u) == INT32_MIN);
}

static void framing_edges(void)
{
    uint8_t big[300], enc[320], dec[320];
    for (size_t i = 0; i < sizeof big; i++) {
        big[i] = (uint8_t)(i % 7u ? i : 0u);
    }
    for (size_t n = 0; n <= sizeof big; n += 13u) {
        size_t e = pam_cobs_encode(big, n, enc, sizeof enc);
        CHECK(e > 0u && memchr(enc, 0, e) == NULL);
        CHECK(pam_cobs_decode(enc, e, dec, sizeof dec) == (int32_t)n);
        CHECK(memcmp(dec, big, n) == 0);
    }
    CHECK(pam_cobs_encode(big, 100u, enc, 50u) == 0u);           /* short output */
    CHECK(pam_frame_encode(big, 65u, enc, sizeof enc) == 0u);     /* payload too long */
    CHECK(pam_frame_encode(big, 0u, enc, sizeof enc) == 0u);      /* empty */
    uint8_t bad[] = {0x05, 0x11};
    CHECK(pam_cobs_decode(bad, sizeof bad, dec, sizeof dec) == -1); /* runs past the end */
}

int main(int argc, char **argv)
{
    const char *path = argc > 1 ? argv[1] : "golden/packets.txt";
    golden(path);
    floats();
    rig_rules();
    framing_edges();
    printf("%d checks, %d failures\n", checks, failures);
    return failures ? 1 : 0;
}
