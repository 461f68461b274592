/* Serial hand protocol: CRC, framing and the byte-at-a-time parser (see protocol.h). */
#include "protocol.h"

#include <string.h>

#ifdef __AVR__
#include <avr/pgmspace.h>
/* 512-byte aligned in flash: an entry's address is the table's high byte and 2 i (below) */
#define CRC_TABLE_ATTR PROGMEM __attribute__((aligned(512)))
#define CRC_TABLE_READ(i) pgm_read_word(&crc_table[(i)])
#else
#define CRC_TABLE_ATTR
#define CRC_TABLE_READ(i) (crc_table[(i)])
#endif

/* table[i] = CRC register after shifting byte i (in the top 8 bits) through poly 0x1021. */
static const uint16_t crc_table[256] CRC_TABLE_ATTR = {
    0x0000, 0x1021, 0x2042, 0x3063, 0x4084, 0x50A5, 0x60C6, 0x70E7, 0x8108, 0x9129, 0xA14A,
    0xB16B, 0xC18C, 0xD1AD, 0xE1CE, 0xF1EF, 0x1231, 0x0210, 0x3273, 0x2252, 0x52B5, 0x4294,
    0x72F7, 0x62D6, 0x9339, 0x8318, 0xB37B, 0xA35A, 0xD3BD, 0xC39C, 0xF3FF, 0xE3DE, 0x2462,
    0x3443, 0x0420, 0x1401, 0x64E6, 0x74C7, 0x44A4, 0x5485, 0xA56A, 0xB54B, 0x8528, 0x9509,
    0xE5EE, 0xF5CF, 0xC5AC, 0xD58D, 0x3653, 0x2672, 0x1611, 0x0630, 0x76D7, 0x66F6, 0x5695,
    0x46B4, 0xB75B, 0xA77A, 0x9719, 0x8738, 0xF7DF, 0xE7FE, 0xD79D, 0xC7BC, 0x48C4, 0x58E5,
    0x6886, 0x78A7, 0x0840, 0x1861, 0x2802, 0x3823, 0xC9CC, 0xD9ED, 0xE98E, 0xF9AF, 0x8948,
    0x9969, 0xA90A, 0xB92B, 0x5AF5, 0x4AD4, 0x7AB7, 0x6A96, 0x1A71, 0x0A50, 0x3A33, 0x2A12,
    0xDBFD, 0xCBDC, 0xFBBF, 0xEB9E, 0x9B79, 0x8B58, 0xBB3B, 0xAB1A, 0x6CA6, 0x7C87, 0x4CE4,
    0x5CC5, 0x2C22, 0x3C03, 0x0C60, 0x1C41, 0xEDAE, 0xFD8F, 0xCDEC, 0xDDCD, 0xAD2A, 0xBD0B,
    0x8D68, 0x9D49, 0x7E97, 0x6EB6, 0x5ED5, 0x4EF4, 0x3E13, 0x2E32, 0x1E51, 0x0E70, 0xFF9F,
    0xEFBE, 0xDFDD, 0xCFFC, 0xBF1B, 0xAF3A, 0x9F59, 0x8F78, 0x9188, 0x81A9, 0xB1CA, 0xA1EB,
    0xD10C, 0xC12D, 0xF14E, 0xE16F, 0x1080, 0x00A1, 0x30C2, 0x20E3, 0x5004, 0x4025, 0x7046,
    0x6067, 0x83B9, 0x9398, 0xA3FB, 0xB3DA, 0xC33D, 0xD31C, 0xE37F, 0xF35E, 0x02B1, 0x1290,
    0x22F3, 0x32D2, 0x4235, 0x5214, 0x6277, 0x7256, 0xB5EA, 0xA5CB, 0x95A8, 0x8589, 0xF56E,
    0xE54F, 0xD52C, 0xC50D, 0x34E2, 0x24C3, 0x14A0, 0x0481, 0x7466, 0x6447, 0x5424, 0x4405,
    0xA7DB, 0xB7FA, 0x8799, 0x97B8, 0xE75F, 0xF77E, 0xC71D, 0xD73C, 0x26D3, 0x36F2, 0x0691,
    0x16B0, 0x6657, 0x7676, 0x4615, 0x5634, 0xD94C, 0xC96D, 0xF90E, 0xE92F, 0x99C8, 0x89E9,
    0xB98A, 0xA9AB, 0x5844, 0x4865, 0x7806, 0x6827, 0x18C0, 0x08E1, 0x3882, 0x28A3, 0xCB7D,
    0xDB5C, 0xEB3F, 0xFB1E, 0x8BF9, 0x9BD8, 0xABBB, 0xBB9A, 0x4A75, 0x5A54, 0x6A37, 0x7A16,
    0x0AF1, 0x1AD0, 0x2AB3, 0x3A92, 0xFD2E, 0xED0F, 0xDD6C, 0xCD4D, 0xBDAA, 0xAD8B, 0x9DE8,
    0x8DC9, 0x7C26, 0x6C07, 0x5C64, 0x4C45, 0x3CA2, 0x2C83, 0x1CE0, 0x0CC1, 0xEF1F, 0xFF3E,
    0xCF5D, 0xDF7C, 0xAF9B, 0xBFBA, 0x8FD9, 0x9FF8, 0x6E17, 0x7E36, 0x4E55, 0x5E74, 0x2E93,
    0x3EB2, 0x0ED1, 0x1EF0};

uint16_t proto_crc16(const uint8_t *data, size_t n, uint16_t crc) {
#ifdef __AVR__
    /* The same table walk in assembly (a STATE frame's CRC every tick): 19 cycles a byte
     * where avr-gcc's loop took ~24. crc hi ^ byte indexes the table; with the table on a
     * 512-byte boundary the entry's address is (hi8(table) + bit 7 of the index, 2 index)
     * (a shift and a carry, no 16-bit add); the new crc is (crc lo ^ entry hi, entry lo). */
    if (!n) return crc;
    __asm__ __volatile__(
        "1:\n\t"
        "ld   r30, %a[d]+\n\t"
        "eor  r30, %B[c]\n\t"
        "lsl  r30\n\t"
        "ldi  r31, hi8(crc_table)\n\t"
        "adc  r31, __zero_reg__\n\t"
        "lpm  __tmp_reg__, Z+\n\t"
        "lpm  r30, Z\n\t"
        "eor  r30, %A[c]\n\t"
        "mov  %B[c], r30\n\t"
        "mov  %A[c], __tmp_reg__\n\t"
        "sbiw %[n], 1\n\t"
        "brne 1b\n\t"
        : [c] "+r"(crc), [d] "+e"(data), [n] "+w"(n)
        : "m"(crc_table)
        : "r30", "r31");
    return crc;
#else
    for (size_t i = 0; i < n; i++) {
        crc = (uint16_t)((crc << 8) ^ CRC_TABLE_READ(((crc >> 8) ^ data[i]) & 0xFFu));
    }
    return crc;
#endif
}

void proto_put_u16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

void proto_put_u32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

void proto_put_f32(uint8_t *p, float v) { memcpy(p, &v, 4); }

float proto_get_f32(const uint8_t *p) {
    float v;
    memcpy(&v, p, 4);
    return v;
}

uint16_t proto_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

uint32_t proto_get_u32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

void proto_parser_init(proto_parser *p) { memset(p, 0, sizeof *p); }

/* Drop the first byte of the buffer and rescan the rest for a sync pair. */
static void parser_shift(proto_parser *p) {
    uint8_t start = 1;
    while (start < p->n) {
        if (p->buf[start] == PROTO_SYNC0 && (start + 1 == p->n || p->buf[start + 1] == PROTO_SYNC1)) {
            break;
        }
        start++;
    }
    p->dropped_bytes += start;
    p->n = (uint8_t)(p->n - start);
    memmove(p->buf, p->buf + start, p->n);
}

/* Check whether the buffer holds a complete frame; 1 frame, 0 need more, -1 bad candidate. */
static int parser_check(proto_parser *p, proto_frame *out) {
    if (p->n < 1) return 0;
    if (p->buf[0] != PROTO_SYNC0) return -1;
    if (p->n < 2) return 0;
    if (p->buf[1] != PROTO_SYNC1) return -1;
    if (p->n < 5) return 0;
    uint8_t len = p->buf[2];
    if (len > PROTO_MAX_PAYLOAD) {
        p->length_errors++;
        return -1;
    }
    uint8_t total = (uint8_t)(5u + len + 2u);
    if (p->n < total) return 0;
    uint16_t crc = proto_crc16(p->buf + 2, 3u + len, 0xFFFFu);
    if (crc != proto_get_u16(p->buf + 5 + len)) {
        p->crc_errors++;
        return -1;
    }
    out->len = len;
    out->type = p->buf[3];
    out->seq = p->buf[4];
    memcpy(out->payload, p->buf + 5, len);
    p->frames++;
    p->n = (uint8_t)(p->n - total);
    memmove(p->buf, p->buf + total, p->n);
    return 1;
}

bool proto_parser_feed(proto_parser *p, uint8_t byte, proto_frame *out) {
    if (p->n >= PROTO_MAX_FRAME) parser_shift(p); /* cannot happen: a full buffer decides */
    p->buf[p->n++] = byte;
    /* Mid-frame behind a good header: nothing to decide yet (the common case, cheaply). */
    if (p->n > 5u && p->buf[2] <= PROTO_MAX_PAYLOAD && p->n < (uint8_t)(p->buf[2] + 7u) &&
        p->buf[0] == PROTO_SYNC0 && p->buf[1] == PROTO_SYNC1) {
        return false;
    }
    for (;;) {
        int r = parser_check(p, out);
        if (r >= 0) {
            /* A frame may leave bytes behind that start a further one; they wait. */
            return r == 1;
        }
        parser_shift(p);
    }
}

size_t proto_encode(uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t len, uint8_t *out) {
    if (len > PROTO_MAX_PAYLOAD) return 0;
    out[0] = PROTO_SYNC0;
    out[1] = PROTO_SYNC1;
    out[2] = len;
    out[3] = type;
    out[4] = seq;
    if (len) memcpy(out + 5, payload, len);
    proto_put_u16(out + 5 + len, proto_crc16(out + 2, 3u + len, 0xFFFFu));
    return 7u + len;
}

size_t proto_encode_hello_reply(uint8_t seq, uint8_t fw_major, uint8_t fw_minor, uint8_t fw_patch,
                                uint32_t counts_per_rev, uint16_t rate_hz, uint16_t watchdog_ms,
                                int32_t torque_limit_mnmm, uint8_t feedback_levels, uint8_t *out) {
    uint8_t pl[17];
    pl[0] = PROTO_VERSION;
    pl[1] = fw_major;
    pl[2] = fw_minor;
    pl[3] = fw_patch;
    proto_put_u32(pl + 4, counts_per_rev);
    proto_put_u16(pl + 8, rate_hz);
    proto_put_u16(pl + 10, watchdog_ms);
    proto_put_u32(pl + 12, (uint32_t)torque_limit_mnmm);
    pl[16] = feedback_levels;
    return proto_encode(PROTO_HELLO_REPLY, seq, pl, sizeof pl, out);
}

size_t proto_encode_encoder(uint8_t seq, uint32_t timestamp_us, int32_t counts,
                            int32_t torque_mnmm, uint8_t status, uint8_t faults, uint8_t cmd_seq,
                            uint8_t *out) {
    uint8_t pl[15];
    proto_put_u32(pl, timestamp_us);
    proto_put_u32(pl + 4, (uint32_t)counts);
    proto_put_u32(pl + 8, (uint32_t)torque_mnmm);
    pl[12] = status;
    pl[13] = faults;
    pl[14] = cmd_seq;
    return proto_encode(PROTO_ENCODER, seq, pl, sizeof pl, out);
}

/* The bytes of v, little-endian (inlined: STATE writes five a tick). */
static inline __attribute__((always_inline)) void put32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

size_t proto_encode_state(uint8_t seq, const proto_state *st, uint8_t *out) {
    /* the payload written in place (no copy): STATE goes out every tick in onboard mode. The
     * CRC's first two bytes (LEN, TYPE) never change: their CRC is computed once. */
    static uint16_t crc_len_type;
    uint8_t *pl = out + 5;
    out[0] = PROTO_SYNC0;
    out[1] = PROTO_SYNC1;
    out[2] = 25u;
    out[3] = PROTO_STATE;
    out[4] = seq;
    if (!crc_len_type) crc_len_type = proto_crc16(out + 2, 2u, 0xFFFFu); /* (never 0) */
    put32(pl, st->timestamp_us);
    put32(pl + 4, (uint32_t)st->counts);
    put32(pl + 8, (uint32_t)st->torque_mnmm);
    pl[12] = st->status;
    pl[13] = st->faults;
    pl[14] = st->cmd_seq;
    put32(pl + 15, (uint32_t)st->xi_hat_mnmm);
    put32(pl + 19, (uint32_t)st->alpha_mnmm);
    pl[23] = st->level;
    pl[24] = st->phase;
    proto_put_u16(out + 30, proto_crc16(out + 4, 26u, crc_len_type));
    return 32u;
}

size_t proto_encode_ack(uint8_t seq, uint8_t acked_type, uint8_t acked_seq, uint8_t result,
                        uint8_t *out) {
    uint8_t pl[3] = {acked_type, acked_seq, result};
    return proto_encode(PROTO_ACK, seq, pl, sizeof pl, out);
}

size_t proto_encode_pong(uint8_t seq, uint32_t nonce, uint32_t timestamp_us, uint8_t *out) {
    uint8_t pl[8];
    proto_put_u32(pl, nonce);
    proto_put_u32(pl + 4, timestamp_us);
    return proto_encode(PROTO_PONG, seq, pl, sizeof pl, out);
}
