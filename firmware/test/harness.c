/* Host-side harness for the firmware's protocol and session code (built by gcc in
 * tests/devices/serial/test_firmware.py). Modes:
 *
 *   harness selftest          CRC check value and one known frame; exit 0 when they hold
 *   harness parse             parse stdin byte by byte; print "frame TYPE SEQ PAYLOADHEX" per
 *                             frame, then "stats FRAMES CRC_ERRORS LENGTH_ERRORS"
 *   harness session           drive hand_logic from stdin lines:
 *                               rx NOW_US FAULTS HEX   feed bytes, print "tx HEX" per reply
 *                               tick NOW_US COUNTS FAULTS
 *                                                      print "tick APPLIED LEVEL HEX|-"
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../hand_logic.h"
#include "../protocol.h"

static void print_hex(const uint8_t *p, size_t n) {
    for (size_t i = 0; i < n; i++) printf("%02x", p[i]);
}

static int selftest(void) {
    const uint8_t check[] = "123456789";
    if (proto_crc16(check, 9, 0xFFFF) != 0x29B1) {
        fprintf(stderr, "crc check value wrong\n");
        return 1;
    }
    /* ENABLE seq=3 enable=1 from docs/serial-protocol.md */
    const uint8_t want[] = {0xa5, 0x5a, 0x01, 0x03, 0x03, 0x01, 0x56, 0xee};
    uint8_t out[PROTO_MAX_FRAME];
    uint8_t one = 1;
    size_t n = proto_encode(PROTO_ENABLE, 3, &one, 1, out);
    if (n != sizeof want || memcmp(out, want, n) != 0) {
        fprintf(stderr, "ENABLE frame wrong\n");
        return 1;
    }
    return 0;
}

static int parse(void) {
    proto_parser p;
    proto_frame f;
    proto_parser_init(&p);
    int c;
    while ((c = getchar()) != EOF) {
        if (proto_parser_feed(&p, (uint8_t)c, &f)) {
            printf("frame %u %u ", f.type, f.seq);
            print_hex(f.payload, f.len);
            printf("\n");
        }
    }
    printf("stats %lu %lu %lu\n", (unsigned long)p.frames, (unsigned long)p.crc_errors,
           (unsigned long)p.length_errors);
    return 0;
}

static size_t unhex(const char *s, uint8_t *out, size_t cap) {
    size_t n = 0;
    while (s[0] && s[1] && n < cap) {
        unsigned v;
        if (sscanf(s, "%2x", &v) != 1) break;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

static int session(void) {
    hand_state h;
    proto_parser p;
    proto_frame f;
    hand_init(&h, 65536u, 1000u, 600000, 4u);
    proto_parser_init(&p);
    char line[4096];
    static uint8_t bytes[2048];
    uint8_t out[PROTO_MAX_FRAME];
    while (fgets(line, sizeof line, stdin)) {
        unsigned long now_us, faults;
        long counts;
        char hex[4000];
        if (sscanf(line, "rx %lu %lu %3999s", &now_us, &faults, hex) == 3) {
            size_t n = unhex(hex, bytes, sizeof bytes);
            for (size_t i = 0; i < n; i++) {
                if (!proto_parser_feed(&p, bytes[i], &f)) continue;
                size_t m = hand_on_frame(&h, &f, (uint32_t)now_us, (uint8_t)faults, out);
                if (m) {
                    printf("tx ");
                    print_hex(out, m);
                    printf("\n");
                }
            }
        } else if (sscanf(line, "tick %lu %ld %lu", &now_us, &counts, &faults) == 3) {
            int32_t applied;
            uint8_t level;
            size_t m = hand_tick(&h, (uint32_t)now_us, (int32_t)counts, (uint8_t)faults, &applied,
                                 &level, out);
            printf("tick %ld %u ", (long)applied, level);
            if (m) {
                print_hex(out, m);
            } else {
                printf("-");
            }
            printf("\n");
        } else {
            fprintf(stderr, "bad line: %s", line);
            return 2;
        }
    }
    return 0;
}

int main(int argc, char **argv) {
    if (argc == 2 && strcmp(argv[1], "selftest") == 0) return selftest();
    if (argc == 2 && strcmp(argv[1], "parse") == 0) return parse();
    if (argc == 2 && strcmp(argv[1], "session") == 0) return session();
    fprintf(stderr, "usage: harness selftest|parse|session\n");
    return 2;
}
