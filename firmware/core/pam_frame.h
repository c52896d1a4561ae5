/* The serial transport's framing: COBS(packet || CRC-16/CCITT-FALSE big-endian) || 0x00.
 *
 * docs/rig-protocol.md section 10; the same bytes as pam_control/serialframe.py (checked by both
 * against firmware/golden/packets.txt). Fixed buffers, every length checked.
 */
#ifndef PAM_FRAME_H
#define PAM_FRAME_H

#include <stddef.h>
#include <stdint.h>

#define PAM_MAX_PAYLOAD 64u
#define PAM_CRC_SIZE 2u
/* Largest frame without its delimiter. */
#define PAM_MAX_FRAME (PAM_MAX_PAYLOAD + PAM_CRC_SIZE + 1u)

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, not reflected, no final XOR. */
uint16_t pam_crc16(const uint8_t *data, size_t len);

/* COBS-encode len bytes into out (cap bytes); returns the encoded length, 0 if cap is short. */
size_t pam_cobs_encode(const uint8_t *in, size_t len, uint8_t *out, size_t cap);

/* COBS-decode len bytes (no delimiter) into out; returns the decoded length, or -1 if the code
 * bytes are inconsistent or out is too short. */
int32_t pam_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t cap);

/* Frame a packet (1..PAM_MAX_PAYLOAD bytes) into out, delimiter included; 0 if it cannot. */
size_t pam_frame_encode(const uint8_t *pkt, size_t len, uint8_t *out, size_t cap);

enum pam_frame_status {
    PAM_FRAME_NONE = 0, /* byte taken, no frame ended */
    PAM_FRAME_OK,       /* a valid frame ended: its packet is in pkt[0..pkt_len) */
    PAM_FRAME_ERROR     /* a frame ended and was rejected (counted) */
};

struct pam_deframer {
    uint8_t buf[PAM_MAX_FRAME];
    uint8_t pkt[PAM_MAX_FRAME];
    uint8_t len;
    uint8_t overflow;
    uint8_t pkt_len;
    uint16_t frames;
    uint16_t crc_errors;
    uint16_t cobs_errors;
    uint16_t short_frames;
    uint16_t overflows;
};

void pam_deframer_init(struct pam_deframer *d);
/* Take one byte of the line. */
enum pam_frame_status pam_deframer_feed(struct pam_deframer *d, uint8_t byte);

#endif
