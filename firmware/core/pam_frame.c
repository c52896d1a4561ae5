#include "pam_frame.h"

#include <string.h>

/* Byte-wise CRC-16/CCITT-FALSE in 8-bit operations only (the xmodem update, split into its high
 * and low bytes): no table, no 16-bit shifts, which an 8-bit MCU does one bit at a time. */
uint16_t pam_crc16(const uint8_t *data, size_t len)
{
    uint8_t hi = 0xFFu;
    uint8_t lo = 0xFFu;
    for (size_t i = 0; i < len; i++) {
        uint8_t x = (uint8_t)(hi ^ data[i]);
        x ^= (uint8_t)(x >> 4);
        hi = (uint8_t)(lo ^ (uint8_t)(x >> 3) ^ (uint8_t)(x << 4));
        lo = (uint8_t)((uint8_t)(x << 5) ^ x);
    }
    return (uint16_t)(((uint16_t)hi << 8) | lo);
}

size_t pam_cobs_encode(const uint8_t *in, size_t len, uint8_t *out, size_t cap)
{
    /* Worst case: one code byte per 254 data bytes, plus the first. */
    if (out == NULL || (in == NULL && len) || cap < len + len / 254u + 1u) {
        return 0u;
    }
    size_t code_at = 0;
    size_t o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < len; i++) {
        if (in[i] == 0u) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
            continue;
        }
        out[o++] = in[i];
        code++;
        if (code == 0xFFu && i + 1u < len) { /* a full block carries no implied zero */
            out[code_at] = code;
            code_at = o++;
            code = 1;
        }
    }
    out[code_at] = code;
    return o;
}

int32_t pam_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t cap)
{
    size_t i = 0;
    size_t o = 0;
    while (i < len) {
        uint8_t code = in[i];
        if (code == 0u || i + code > len) {
            return -1;
        }
        for (size_t j = i + 1u; j < i + code; j++) {
            if (in[j] == 0u || o >= cap) {
                return -1;
            }
            out[o++] = in[j];
        }
        i += code;
        if (code != 0xFFu && i < len) {
            if (o >= cap) {
                return -1;
            }
            out[o++] = 0u;
        }
    }
    return (int32_t)o;
}

size_t pam_frame_encode(const uint8_t *pkt, size_t len, uint8_t *out, size_t cap)
{
    uint8_t tmp[PAM_MAX_PAYLOAD + PAM_CRC_SIZE];
    if (pkt == NULL || len == 0u || len > PAM_MAX_PAYLOAD) {
        return 0u;
    }
    memcpy(tmp, pkt, len);
    uint16_t crc = pam_crc16(pkt, len);
    tmp[len] = (uint8_t)(crc >> 8);
    tmp[len + 1u] = (uint8_t)crc;
    if (cap < 1u) {
        return 0u;
    }
    size_t n = pam_cobs_encode(tmp, len + PAM_CRC_SIZE, out, cap - 1u);
    if (n == 0u) {
        return 0u;
    }
    out[n] = 0u;
    return n + 1u;
}

void pam_deframer_init(struct pam_deframer *d)
{
    memset(d, 0, sizeof *d);
}

enum pam_frame_status pam_deframer_feed(struct pam_deframer *d, uint8_t byte)
{
    if (byte != 0u) {
        if (d->overflow) {
            return PAM_FRAME_NONE;
        }
        if (d->len >= PAM_MAX_FRAME) {
            d->overflow = 1u; /* discard up to the next delimiter */
            d->overflows++;
            d->len = 0u;
            return PAM_FRAME_NONE;
        }
        d->buf[d->len++] = byte;
        return PAM_FRAME_NONE;
    }
    if (d->overflow) {
        d->overflow = 0u;
        return PAM_FRAME_ERROR;
    }
    if (d->len == 0u) {
        return PAM_FRAME_NONE; /* an empty frame: ignored */
    }
    int32_t n = pam_cobs_decode(d->buf, d->len, d->pkt, sizeof d->pkt);
    d->len = 0u;
    if (n < 0) {
        d->cobs_errors++;
        return PAM_FRAME_ERROR;
    }
    if ((uint32_t)n <= PAM_CRC_SIZE) {
        d->short_frames++;
        return PAM_FRAME_ERROR;
    }
    size_t plen = (size_t)n - PAM_CRC_SIZE;
    uint16_t got = (uint16_t)(((uint16_t)d->pkt[plen] << 8) | d->pkt[plen + 1u]);
    if (got != pam_crc16(d->pkt, plen)) {
        d->crc_errors++;
        return PAM_FRAME_ERROR;
    }
    d->pkt_len = (uint8_t)plen;
    d->frames++;
    return PAM_FRAME_OK;
}
