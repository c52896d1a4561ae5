#include "pam_wire.h"

#include <string.h>

void pam_put_be16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v >> 8);
    p[1] = (uint8_t)v;
}

void pam_put_be32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v >> 24);
    p[1] = (uint8_t)(v >> 16);
    p[2] = (uint8_t)(v >> 8);
    p[3] = (uint8_t)v;
}

void pam_put_be64(uint8_t *p, uint64_t v)
{
    pam_put_be32(p, (uint32_t)(v >> 32));
    pam_put_be32(p + 4, (uint32_t)v);
}

uint32_t pam_get_be32(const uint8_t *p)
{
    return ((uint32_t)p[0] << 24) | ((uint32_t)p[1] << 16) | ((uint32_t)p[2] << 8) | p[3];
}

uint64_t pam_get_be64(const uint8_t *p)
{
    return ((uint64_t)pam_get_be32(p) << 32) | pam_get_be32(p + 4);
}

/* The conversions work on 32-bit halves: 64-bit shifts are loops on an 8-bit MCU. */
uint64_t pam_f32_to_f64_bits(float f)
{
    uint32_t b;
    memcpy(&b, &f, sizeof b);
    uint32_t sign = b & 0x80000000u;
    uint32_t exp = (b >> 23) & 0xFFu;
    uint32_t man = b & 0x7FFFFFu;
    uint32_t hi;
    uint32_t lo;
    if (exp == 0xFFu) {
        if (man) {
            return UINT64_C(0x7FF8000000000000);
        }
        hi = sign | 0x7FF00000u;
        lo = 0u;
    } else if (exp == 0u && man == 0u) {
        hi = sign;
        lo = 0u;
    } else {
        uint32_t e = exp + (1023u - 127u);
        if (exp == 0u) { /* a subnormal float is a normal double: normalise it */
            e = 1023u - 126u;
            while (!(man & 0x800000u)) {
                man <<= 1;
                e--;
            }
            man &= 0x7FFFFFu;
        }
        hi = sign | (e << 20) | (man >> 3);
        lo = man << 29;
    }
    return ((uint64_t)hi << 32) | lo;
}

static float f64_hilo_to_f32(uint32_t hi, uint32_t lo)
{
    uint32_t sign = hi & 0x80000000u;
    uint32_t exp = (hi >> 20) & 0x7FFu;
    uint32_t man_hi = hi & 0xFFFFFu; /* the top 20 of the 52 mantissa bits */
    uint32_t out;
    if (exp == 0x7FFu) {
        out = sign | 0x7F800000u | ((man_hi | lo) ? 0x400000u : 0u);
    } else if (exp == 0u) {
        out = sign;
    } else {
        int32_t e = (int32_t)exp - 1023 + 127;
        if (e >= 0xFF) {
            out = sign | 0x7F800000u;
        } else if (e <= 0) {
            out = sign; /* below float's normal range: flush to zero */
        } else {
            uint32_t m = (man_hi << 3) | (lo >> 29);
            uint32_t rest = lo & 0x1FFFFFFFu;
            out = sign | ((uint32_t)e << 23) | m;
            if (rest > 0x10000000u || (rest == 0x10000000u && (m & 1u))) {
                out += 1u; /* a carry out of the mantissa bumps the exponent: still correct */
            }
        }
    }
    float f;
    memcpy(&f, &out, sizeof f);
    return f;
}

float pam_f64_bits_to_f32(uint64_t d)
{
    return f64_hilo_to_f32((uint32_t)(d >> 32), (uint32_t)d);
}

/* A binary64 (as its high and low words) in [0, 5], as Python's 0 <= v <= 5: -0.0 passes, NaN
 * does not. 32-bit words throughout: 64-bit arithmetic is slow on an 8-bit MCU. */
static int volts_ok(uint32_t hi, uint32_t lo)
{
    if ((hi & 0x7FFFFFFFu) == 0u && lo == 0u) {
        return 1;
    }
    return (hi & 0x80000000u) == 0u && (hi < 0x40140000u || (hi == 0x40140000u && lo == 0u));
}

enum pam_cmd_result pam_decode_command(const uint8_t *buf, size_t len, struct pam_command *out)
{
    if (buf == NULL || len != PAM_COMMAND_SIZE) {
        return PAM_CMD_LENGTH;
    }
    if (buf[0] != 'P' || buf[1] != 'A' || buf[2] != 'M' || buf[3] != 'C') {
        return PAM_CMD_MAGIC;
    }
    if (buf[4] != PAM_VERSION) {
        return PAM_CMD_VERSION;
    }
    uint32_t u1_hi = pam_get_be32(buf + 16);
    uint32_t u1_lo = pam_get_be32(buf + 20);
    uint32_t u2_hi = pam_get_be32(buf + 24);
    uint32_t u2_lo = pam_get_be32(buf + 28);
    if (!volts_ok(u1_hi, u1_lo) || !volts_ok(u2_hi, u2_lo)) {
        return PAM_CMD_RANGE;
    }
    out->flags = buf[5];
    out->seq = pam_get_be32(buf + 8);
    out->u1_v = f64_hilo_to_f32(u1_hi, u1_lo);
    out->u2_v = f64_hilo_to_f32(u2_hi, u2_lo);
    return PAM_CMD_OK;
}

size_t pam_encode_measurement(const struct pam_measurement *m, uint8_t *buf, size_t cap)
{
    if (m == NULL || buf == NULL || cap < PAM_MEASUREMENT_SIZE) {
        return 0u;
    }
    buf[0] = 'P';
    buf[1] = 'A';
    buf[2] = 'M';
    buf[3] = 'M';
    buf[4] = PAM_VERSION;
    buf[5] = m->status;
    pam_put_be16(buf + 6, 0u);
    pam_put_be32(buf + 8, m->seq);
    pam_put_be32(buf + 12, m->echo_seq);
    pam_put_be32(buf + 16, m->echo_age_us);
    pam_put_be32(buf + 20, 0u);
    pam_put_be64(buf + 24, m->t_us);
    pam_put_be64(buf + 32, pam_f32_to_f64_bits(m->theta_deg));
    return PAM_MEASUREMENT_SIZE;
}

int32_t pam_seq_delta(uint32_t a, uint32_t b)
{
    uint32_t d = a - b; /* wraps: defined for unsigned */
    if (d >= 0x80000000u) {
        return -(int32_t)(0xFFFFFFFFu - d) - 1;
    }
    return (int32_t)d;
}
