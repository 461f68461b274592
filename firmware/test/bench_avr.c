/* Cycle bench of the onboard tick on the AVR (run in simavr by
 * tests/devices/serial/test_onboard_cycles.py): a stand-alone ELF that loads the controller
 * block of bench_block.h (written by the test from `myohand design`'s controller) through
 * hand_on_frame, enables onboard mode, then times BENCH_TICKS calls of hand_tick with Timer1
 * at the CPU clock. Each tick's cost goes out on the UART as two bytes, little-endian; the
 * encoder count follows a closing ramp so the contact and free-motion paths both run.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <string.h>

#include "../hand_logic.h"
#include "../protocol.h"
#include "bench_block.h" /* BENCH_NZ, BENCH_FLOATS, BENCH_CRC, bench_block[] */

#ifndef BENCH_PART
/* 0 the whole hand_tick (onboard), 1 the controller step, 2 the feedback step, 3 one encoder
 * edge through the firmware's own INT0 handler (link with main_avr.c -Dmain=firmware_main),
 * 4 the whole hand_tick in host mode, 5 the controller step on pseudo-random operands and
 * states (saturating ones too), its results out instead of its cycles: u, xi_hat, z (int32
 * little-endian each), for the host to check bit for bit (firmware/sim/cycles.py), 6 the
 * whole onboard_step from pseudo-random encoder counts (y by the AVR's own conversion, the
 * saturation beyond its bound too), its results out the same way */
#define BENCH_PART 0
#endif
#ifndef BENCH_TICKS
#define BENCH_TICKS 600u
#endif

static void put(uint8_t b) {
    while (!(UCSR0A & _BV(UDRE0))) {
    }
    UDR0 = b;
}

static hand_state hand;
static uint8_t out[PROTO_MAX_FRAME];

__attribute__((unused)) static void frame(uint8_t type, const uint8_t *payload, uint8_t len) {
    static uint8_t seq;
    proto_frame f;
    f.type = type;
    f.seq = seq++;
    f.len = len;
    memcpy(f.payload, payload, len);
    (void)hand_on_frame(&hand, &f, 0, 0, out);
}

#if BENCH_PART == 3
/* Toggle PD2 (an output: the pin change still raises INT0) and time it with and without the
 * interrupt enabled: the difference is the handler's cost per edge, entry and exit included. */
static uint16_t time_edge(void) {
    uint16_t t0 = TCNT1;
    PIND = _BV(PD2);
    __asm__ __volatile__("nop\n nop\n nop\n nop\n nop\n nop" ::);
    return (uint16_t)(TCNT1 - t0);
}

int main(void) {
    UCSR0A = _BV(U2X0);
    UBRR0 = 1;
    UCSR0B = _BV(TXEN0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    TCCR1A = 0;
    TCCR1B = _BV(CS10);
    DDRD |= _BV(PD2);
    EICRA = _BV(ISC00);
    put(0xA5);
    put(0);
    put(0);
    sei();
    for (uint16_t k = 0; k < BENCH_TICKS; k++) {
        EIMSK = 0;
        uint16_t base = time_edge();
        EIFR = _BV(INTF0);
        EIMSK = _BV(INT0);
        uint16_t dt = (uint16_t)(time_edge() - base);
        put((uint8_t)dt);
        put((uint8_t)(dt >> 8));
    }
    put(0x5A);
    for (;;) {
    }
}
#else
int main(void) {
    UCSR0A = _BV(U2X0);
    UBRR0 = 1;
    UCSR0B = _BV(TXEN0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    TCCR1A = 0;
    TCCR1B = _BV(CS10); /* count every CPU cycle */
    hand_init(&hand, 32768UL, 1000U, 600000L, 4U);
    uint8_t pl[PROTO_MAX_PAYLOAD];
    proto_put_u16(pl, 1000U); /* STATE every tick, a 5 s watchdog: the bench sends nothing */
    proto_put_u16(pl + 2, 5000U);
    proto_put_u32(pl + 4, 600000UL);
    frame(PROTO_CONFIG, pl, 8);
    for (uint8_t off = 0; off < BENCH_FLOATS; off = (uint8_t)(off + 7u)) {
        uint8_t n = (uint8_t)(BENCH_FLOATS - off < 7u ? BENCH_FLOATS - off : 7u);
        pl[0] = off;
        memcpy(pl + 1, &bench_block[off], 4u * n);
        frame(PROTO_CTRL_DATA, pl, (uint8_t)(1u + 4u * n));
    }
    pl[0] = BENCH_NZ;
    proto_put_u16(pl + 1, BENCH_CRC);
    frame(PROTO_CTRL_COMMIT, pl, 3);
#if BENCH_PART != 4
    pl[0] = PROTO_MODE_ONBOARD;
    frame(PROTO_MODE, pl, 1);
#endif
    pl[0] = 1;
    frame(PROTO_ENABLE, pl, 1);
#if BENCH_PART == 4
    proto_put_u32(pl, (uint32_t)-150000L);
    pl[4] = 1;
    frame(PROTO_TORQUE, pl, 5);
#else
    proto_put_f32(pl, -150.0f);
    frame(PROTO_SETPOINT, pl, 4);
#endif
    {
        int32_t applied;
        uint8_t level;
        (void)hand_tick(&hand, 0, 0, 0, &applied, &level, out); /* the design swaps in here */
    }
    put(0xA5);
    put((uint8_t)hand.mode);
    put((uint8_t)hand.enabled);
    int32_t counts = 0;
    for (uint16_t k = 0; k < BENCH_TICKS; k++) {
        int32_t applied;
        uint8_t level;
        uint16_t t0 = TCNT1;
#if BENCH_PART == 5
        (void)applied;
        (void)level;
        (void)t0;
        {
            static uint32_t x = 12345u;
            int32_t *z = hand.ob.z;
            uint8_t nz = hand.ob.live.nz;
            if (k == 0) memset(z, 0, sizeof hand.ob.z);
            x = x * 1103515245u + 12345u;
            int32_t y = (int32_t)x >> ((k & 7u) ? 9 : 1); /* now and then far beyond any grasp */
            x = x * 1103515245u + 12345u;
            int32_t alpha = (int32_t)(x % 4000001u) - 2000000L;
            if ((k & 15u) == 15u) { /* any state at all, as a bug might leave it */
                for (uint8_t i = 0; i < nz; i++) {
                    x = x * 1103515245u + 12345u;
                    z[i] = (int32_t)x;
                }
            }
            int32_t xi;
            uint8_t clamped;
            int32_t u = onboard_imc_step(&hand.ob.live, z, y, alpha, 600000L, &xi, &clamped);
            uint8_t b[4];
            proto_put_u32(b, (uint32_t)u);
            for (uint8_t i = 0; i < 4; i++) put(b[i]);
            proto_put_u32(b, (uint32_t)xi);
            for (uint8_t i = 0; i < 4; i++) put(b[i]);
            for (uint8_t j = 0; j < nz; j++) {
                proto_put_u32(b, (uint32_t)z[j]);
                for (uint8_t i = 0; i < 4; i++) put(b[i]);
            }
        }
        continue;
#elif BENCH_PART == 6
        (void)applied;
        (void)level;
        (void)t0;
        {
            static uint32_t x = 54321u;
            x = x * 1103515245u + 12345u;
            int32_t c = (int32_t)(x >> 15) - 65536L; /* +-65536 counts: beyond y's bound too */
            int32_t u = onboard_step(&hand.ob, 1000UL * (k + 1u), c, 600000L, 4);
            uint8_t b[4];
            proto_put_u32(b, (uint32_t)u);
            for (uint8_t i = 0; i < 4; i++) put(b[i]);
            proto_put_u32(b, (uint32_t)hand.ob.xi_mnmm);
            for (uint8_t i = 0; i < 4; i++) put(b[i]);
            for (uint8_t j = 0; j < hand.ob.live.nz; j++) {
                proto_put_u32(b, (uint32_t)hand.ob.z[j]);
                for (uint8_t i = 0; i < 4; i++) put(b[i]);
            }
        }
        continue;
#elif BENCH_PART == 1
        int32_t xi;
        uint8_t clamped;
        (void)applied;
        (void)level;
        (void)onboard_imc_step(&hand.ob.live, hand.ob.z, counts * 25736L, -150000L, 600000L, &xi,
                               &clamped);
#elif BENCH_PART == 2
        (void)applied;
        (void)level;
        hand.ob.fb_step = onboard_feedback(&hand.ob.live, hand.ob.fb_step, hand.ob.xi_mnmm + 1000L * counts, 3);
#else
        (void)hand_tick(&hand, 1000UL * k, counts, 0, &applied, &level, out);
#endif
        uint16_t dt = (uint16_t)(TCNT1 - t0);
        put((uint8_t)dt);
        put((uint8_t)(dt >> 8));
        if (counts < 3000) counts += 6; /* closing at ~1.2 rad/s into the sponge */
    }
    put(0x5A);
    for (;;) {
    }
}
#endif
