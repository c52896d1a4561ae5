/* The rig protocol's packets (version 1), byte by byte: docs/rig-protocol.md section 2.
 *
 * Portable C11, no allocation, no hardware. Multi-byte fields are big-endian; the doubles of the
 * protocol are IEEE 754 binary64, carried here as their 64 bits so that a target whose double
 * is 32 bits (avr-gcc) converts them exactly once, to and from float.
 */
#ifndef PAM_WIRE_H
#define PAM_WIRE_H

#include <stddef.h>
#include <stdint.h>

#define PAM_VERSION 1u
#define PAM_COMMAND_SIZE 32u
#define PAM_MEASUREMENT_SIZE 40u

#define PAM_CMD_HOLD 0x01u

#define PAM_STATUS_HOLDING 0x01u
#define PAM_STATUS_CMD_TIMEOUT 0x02u
#define PAM_STATUS_SENSOR_FAULT 0x04u
#define PAM_STATUS_HW_ESTOP 0x08u
#define PAM_STATUS_OVERRUN 0x10u

#define PAM_ECHO_AGE_NONE 0xFFFFFFFFu

/* What decoding a command says. */
enum pam_cmd_result {
    PAM_CMD_OK = 0,
    PAM_CMD_LENGTH,  /* not 32 bytes */
    PAM_CMD_MAGIC,   /* not "PAMC" */
    PAM_CMD_VERSION, /* not version 1 */
    PAM_CMD_RANGE    /* a voltage non-finite or outside [0, 5] V */
};

struct pam_command {
    uint32_t seq;
    uint8_t flags;
    float u1_v; /* volts, [0, 5] */
    float u2_v;
};

struct pam_measurement {
    uint32_t seq;
    uint32_t echo_seq;
    uint32_t echo_age_us;
    uint64_t t_us;
    float theta_deg;
    uint8_t status;
};

void pam_put_be16(uint8_t *p, uint16_t v);
void pam_put_be32(uint8_t *p, uint32_t v);
void pam_put_be64(uint8_t *p, uint64_t v);
uint32_t pam_get_be32(const uint8_t *p);
uint64_t pam_get_be64(const uint8_t *p);

/* float <-> the bits of the binary64 with the same value (exact one way; round to nearest even
 * the other, subnormals flushed to zero, NaN to the quiet NaN 0x7FF8000000000000). */
uint64_t pam_f32_to_f64_bits(float f);
float pam_f64_bits_to_f32(uint64_t d);

/* Decode a command packet of len bytes; *out is written only on PAM_CMD_OK. */
enum pam_cmd_result pam_decode_command(const uint8_t *buf, size_t len, struct pam_command *out);

/* Encode a measurement into buf (cap bytes); returns PAM_MEASUREMENT_SIZE, or 0 if cap is short. */
size_t pam_encode_measurement(const struct pam_measurement *m, uint8_t *buf, size_t cap);

/* Signed distance from b to a modulo 2**32 (serial-number arithmetic): > 0 when a is newer. */
int32_t pam_seq_delta(uint32_t a, uint32_t b);

#endif
