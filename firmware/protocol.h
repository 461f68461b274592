/* Serial hand protocol, version 1 (docs/serial-protocol.md): framing, CRC, parser.
 *
 * Portable C99 with no dynamic memory: the same code runs on the AVR and in the host
 * unit test (firmware/test/test_protocol.c). Frames are
 *   A5 5A | LEN | TYPE | SEQ | PAYLOAD[LEN] | CRC16 (little-endian)
 * with CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over LEN..PAYLOAD.
 */
#ifndef MYOHAND_PROTOCOL_H
#define MYOHAND_PROTOCOL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#define PROTO_VERSION 2u
#define PROTO_SYNC0 0xA5u
#define PROTO_SYNC1 0x5Au
#define PROTO_MAX_PAYLOAD 32u
#define PROTO_MAX_FRAME (5u + PROTO_MAX_PAYLOAD + 2u)

enum proto_type {
    PROTO_HELLO = 0x01,
    PROTO_TORQUE = 0x02,
    PROTO_ENABLE = 0x03,
    PROTO_CONFIG = 0x04,
    PROTO_HEARTBEAT = 0x05,
    PROTO_CTRL_DATA = 0x06,   /* onboard mode: a slice of the controller block */
    PROTO_CTRL_COMMIT = 0x07, /* onboard mode: check the block, swap it in at a tick */
    PROTO_MODE = 0x08,        /* host (0) or onboard (1) */
    PROTO_SETPOINT = 0x09,    /* onboard mode: alpha, float32 N.mm */
    PROTO_HELLO_REPLY = 0x81,
    PROTO_ENCODER = 0x82,
    PROTO_ACK = 0x83,
    PROTO_PONG = 0x84,
    PROTO_STATE = 0x85 /* onboard mode: ENCODER's fields + xi_hat, alpha, level, phase */
};

enum proto_mode { PROTO_MODE_HOST = 0, PROTO_MODE_ONBOARD = 1 };

enum proto_status {
    PROTO_ST_ENABLED = 0x01,
    PROTO_ST_WATCHDOG = 0x02,
    PROTO_ST_SATURATED = 0x04,
    PROTO_ST_ONBOARD = 0x08, /* the controller runs on the hand */
    PROTO_ST_HOLD = 0x10,    /* onboard, link silent: holding the last set point */
    PROTO_ST_RAMP = 0x20     /* onboard, link silent: ramping the set point to release */
};

enum proto_fault {
    PROTO_F_OVER_CURRENT = 0x01,
    PROTO_F_LIMIT_SWITCH = 0x02,
    PROTO_F_ENCODER = 0x04,
    PROTO_F_OVER_TEMPERATURE = 0x08,
    PROTO_F_SUPPLY = 0x10
};

enum proto_ack { PROTO_ACK_OK = 0, PROTO_ACK_REFUSED = 1, PROTO_ACK_BAD_PAYLOAD = 2,
                 PROTO_ACK_UNKNOWN_TYPE = 3 };

/* One CRC-checked frame. */
typedef struct {
    uint8_t type;
    uint8_t seq;
    uint8_t len;
    uint8_t payload[PROTO_MAX_PAYLOAD];
} proto_frame;

/* Byte-at-a-time parser (small enough for a UART receive interrupt). On a bad length or
 * CRC it rescans the bytes after the first sync byte, as the host's parser does. */
typedef struct {
    uint8_t buf[PROTO_MAX_FRAME];
    uint8_t n;
    uint32_t frames;
    uint32_t crc_errors;
    uint32_t length_errors;
    uint32_t dropped_bytes;
} proto_parser;

uint16_t proto_crc16(const uint8_t *data, size_t n, uint16_t crc);

void proto_parser_init(proto_parser *p);

/* Add one byte; returns true and fills *out when it completes a valid frame. At most one
 * frame completes per byte. */
bool proto_parser_feed(proto_parser *p, uint8_t byte, proto_frame *out);

/* proto_parser_feed with its commonest case inline: a byte in the middle of a frame behind a
 * good header only needs storing (the call itself cost ~60 cycles a byte on the AVR). */
static inline bool proto_parser_push(proto_parser *p, uint8_t byte, proto_frame *out) {
    uint8_t n = p->n;
    if (n > 5u && p->buf[2] <= PROTO_MAX_PAYLOAD && (uint8_t)(n + 1u) < (uint8_t)(p->buf[2] + 7u) &&
        p->buf[0] == PROTO_SYNC0 && p->buf[1] == PROTO_SYNC1) {
        p->buf[n] = byte;
        p->n = (uint8_t)(n + 1u);
        return false;
    }
    return proto_parser_feed(p, byte, out);
}

/* Frame a payload into out (PROTO_MAX_FRAME bytes); returns the frame length, 0 if too long. */
size_t proto_encode(uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t len, uint8_t *out);

/* Little-endian field access (floats: IEEE 754 binary32, as both AVR and x86 store them). */
void proto_put_f32(uint8_t *p, float v);
float proto_get_f32(const uint8_t *p);
void proto_put_u16(uint8_t *p, uint16_t v);
void proto_put_u32(uint8_t *p, uint32_t v);
uint16_t proto_get_u16(const uint8_t *p);
uint32_t proto_get_u32(const uint8_t *p);

/* Hand -> host messages, each written into out; return the frame length. */
size_t proto_encode_hello_reply(uint8_t seq, uint8_t fw_major, uint8_t fw_minor, uint8_t fw_patch,
                                uint32_t counts_per_rev, uint16_t rate_hz, uint16_t watchdog_ms,
                                int32_t torque_limit_mnmm, uint8_t feedback_levels, uint8_t *out);
size_t proto_encode_encoder(uint8_t seq, uint32_t timestamp_us, int32_t counts,
                            int32_t torque_mnmm, uint8_t status, uint8_t faults, uint8_t cmd_seq,
                            uint8_t *out);
size_t proto_encode_ack(uint8_t seq, uint8_t acked_type, uint8_t acked_seq, uint8_t result,
                        uint8_t *out);
/* STATE's fields (docs/serial-protocol.md), passed by pointer: as twelve arguments most went
 * on the stack and the encoder saved every register (~250 cycles a tick). */
typedef struct {
    uint32_t timestamp_us;
    int32_t counts;
    int32_t torque_mnmm;
    uint8_t status, faults, cmd_seq;
    int32_t xi_hat_mnmm, alpha_mnmm;
    uint8_t level, phase;
} proto_state;
size_t proto_encode_state(uint8_t seq, const proto_state *st, uint8_t *out);
size_t proto_encode_pong(uint8_t seq, uint32_t nonce, uint32_t timestamp_us, uint8_t *out);

#endif
