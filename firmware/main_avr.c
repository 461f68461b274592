/* Reference firmware for an ATmega328P board (Arduino Uno/Nano class, 16 MHz), avr-libc.
 *
 * Hardware glue only; the protocol and session logic (protocol.c, hand_logic.c) are
 * unit-tested on the host. Pins:
 *   PD0/PD1  UART 1 Mbaud (U2X, UBRR0 = 1: exact at 16 MHz)
 *   PD2/PD3  quadrature encoder A/B (INT0 on either edge of A, B read for the direction:
 *            2 counts per line; counting all four edges cost the CPU at a fast closing)
 *   PB3      motor PWM (OC2A, fast PWM 62.5 kHz), PB0 direction, PB1 driver enable
 *   PD6      vibrotactile motor PWM (OC0A)
 *   PC0      over-current comparator (active low), PC1 over-travel limit switch (active low)
 * Timer1 (CTC, 2 MHz count) makes the 1 kHz tick and the microsecond clock. The AVR
 * hardware watchdog (60 ms) resets the board if the main loop ever hangs; the protocol's
 * torque watchdog (hand_logic.c) covers a silent host.
 *
 * Torque to PWM is open loop (duty proportional to |torque| / hardware limit); a board with a
 * current-sensing driver should close a current loop here.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <util/atomic.h>
#include <string.h>

#include "hand_logic.h"
#include "protocol.h"

#define ENCODER_COUNTS_PER_REV 32768UL /* 512 lines x 2 edges (of A) x 32:1 gear to the finger */
#define TICK_RATE_HZ 1000U
#define HW_TORQUE_LIMIT_MNMM 600000L
#define FEEDBACK_LEVELS 4U

/* ---- UART: interrupt-driven ring buffers ------------------------------------------------ */
#define RX_SIZE 128U
#define TX_SIZE 128U
/* the rings wrap by masking: their sizes are powers of two */
typedef char ring_sizes_are_powers_of_two[((RX_SIZE & (RX_SIZE - 1U)) | (TX_SIZE & (TX_SIZE - 1U))) == 0U ? 1 : -1];
static volatile uint8_t rx_buf[RX_SIZE], tx_buf[TX_SIZE];
static volatile uint8_t rx_head, rx_tail, tx_head, tx_tail;

/* The UART's handlers in assembly (a byte in or out every 10 us at 1 Mbaud, 43 bytes a ms in
 * onboard mode): avr-gcc's saved r0, r1 and cleared r1 for nothing; these save only what they
 * use (r24, r25, r30, r31 and SREG). Same rings as before: the receiver drops a byte when its
 * ring is full (the host's CRC catches it); the transmitter stops its interrupt when empty. */
ISR(USART_RX_vect, ISR_NAKED) {
    __asm__ __volatile__(
        "push r24\n\t"
        "in r24, __SREG__\n\t"
        "push r24\n\t"
        "push r25\n\t"
        "push r30\n\t"
        "push r31\n\t"
        "lds r25, %[udr]\n\t"
        "lds r30, rx_head\n\t"
        "mov r24, r30\n\t"
        "subi r24, 0xFF\n\t" /* head + 1 */
        "andi r24, %[mask]\n\t"
        "lds r31, rx_tail\n\t"
        "cp r24, r31\n\t"
        "breq 1f\n\t"
        "ldi r31, 0\n\t"
        "subi r30, lo8(-(rx_buf))\n\t"
        "sbci r31, hi8(-(rx_buf))\n\t"
        "st Z, r25\n\t"
        "sts rx_head, r24\n"
        "1:\n\t"
        "pop r31\n\t"
        "pop r30\n\t"
        "pop r25\n\t"
        "pop r24\n\t"
        "out __SREG__, r24\n\t"
        "pop r24\n\t"
        "reti\n\t" ::[udr] "n"(_SFR_MEM_ADDR(UDR0)),
        [mask] "n"(RX_SIZE - 1U));
}

ISR(USART_UDRE_vect, ISR_NAKED) {
    __asm__ __volatile__(
        "push r24\n\t"
        "in r24, __SREG__\n\t"
        "push r24\n\t"
        "push r30\n\t"
        "push r31\n\t"
        "lds r30, tx_tail\n\t"
        "lds r24, tx_head\n\t"
        "cp r24, r30\n\t"
        "brne 1f\n\t"
        "lds r24, %[ucsrb]\n\t" /* empty: UDRIE0 off */
        "andi r24, %[noudrie]\n\t"
        "sts %[ucsrb], r24\n\t"
        "rjmp 2f\n"
        "1:\n\t"
        "mov r24, r30\n\t"
        "subi r24, 0xFF\n\t" /* tail + 1 */
        "andi r24, %[mask]\n\t"
        "sts tx_tail, r24\n\t"
        "ldi r31, 0\n\t"
        "subi r30, lo8(-(tx_buf))\n\t"
        "sbci r31, hi8(-(tx_buf))\n\t"
        "ld r24, Z\n\t"
        "sts %[udr], r24\n"
        "2:\n\t"
        "pop r31\n\t"
        "pop r30\n\t"
        "pop r24\n\t"
        "out __SREG__, r24\n\t"
        "pop r24\n\t"
        "reti\n\t" ::[udr] "n"(_SFR_MEM_ADDR(UDR0)),
        [ucsrb] "n"(_SFR_MEM_ADDR(UCSR0B)), [noudrie] "n"(0xFF & ~_BV(UDRIE0)),
        [mask] "n"(TX_SIZE - 1U));
}

static void uart_send(const uint8_t *p, size_t n) {
    /* Whole frames or nothing past the free space, copied in at most two runs (a STATE frame
     * every tick: byte by byte through the volatile ring this took ~24 cycles a byte). The
     * UDRE handler only moves tx_tail; tx_head is published after the bytes are in. */
    uint8_t head = tx_head;
    uint8_t room = (uint8_t)((tx_tail - head - 1U) & (TX_SIZE - 1U));
    if (n > room) n = room; /* full: drop the rest of the frame rather than block */
    uint8_t first = (uint8_t)(TX_SIZE - head);
    if (first > n) first = (uint8_t)n;
    memcpy((uint8_t *)&tx_buf[head], p, first);
    memcpy((uint8_t *)tx_buf, p + first, n - first);
    tx_head = (uint8_t)((head + n) & (TX_SIZE - 1U));
    UCSR0B |= _BV(UDRIE0);
}

static int uart_getc(void) {
    if (rx_head == rx_tail) return -1;
    uint8_t b = rx_buf[rx_tail];
    rx_tail = (uint8_t)((rx_tail + 1U) % RX_SIZE);
    return b;
}

/* ---- clock and tick ---------------------------------------------------------------------- */
static volatile uint32_t ms_count;
static volatile uint8_t tick_pending;
static volatile uint8_t ticks_unserved; /* ticks since the main loop last served one */

/* More ticks unserved than this and the main loop is hung (or stalled far beyond any tick's
 * work): the tick interrupt turns the driver off at once, instead of the motor keeping its
 * last PWM until the AVR watchdog resets the chip 60 ms later. */
#define MAX_TICKS_UNSERVED 3U

ISR(TIMER1_COMPA_vect) {
    ms_count++;
    tick_pending = 1;
    if (ticks_unserved < MAX_TICKS_UNSERVED) {
        ticks_unserved++;
    } else {
        PORTB &= (uint8_t)~_BV(PB1); /* driver enable off */
        OCR2A = 0;
    }
}

static uint32_t micros(void) {
    uint32_t ms;
    uint16_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        ms = ms_count;
        t = TCNT1;
        if ((TIFR1 & _BV(OCF1A)) && t < 1000U) ms++; /* the compare fired, ISR not yet run */
    }
    return ms * 1000UL + t / 2U;
}

/* ---- encoder ------------------------------------------------------------------------------ */
/* The counts since the main loop last folded them live in GPIOR1 (low byte) and GPIOR2 (high
 * byte), two of the ATmega328P's general-purpose I/O registers: `in`/`out` take one cycle
 * where a RAM variable's `lds`/`sts` take two, and the handler below is on the hottest path
 * of a fast closing. */
#define ENC_LO GPIOR1
#define ENC_HI GPIOR2
static int32_t encoder_counts; /* main loop only */

/* Either edge of A: after it, A != B means one step closing (the Gray sequence 00, 01, 11, 10
 * with A as bit 0), A == B one step opening. Two counts per line, not four: decoding all four
 * edges with a transition table took ~100 % of the CPU at the fastest closing (22 rad/s,
 * ~115 000 A edges/s; firmware/README.md, "Cycle budget"). In assembly (the C handler took 51
 * cycles with its entry and exit, this one 40): PIND read once, A ^ B into T, the 16-bit count
 * in GPIOR1:GPIOR2; only r24, r25 and SREG are touched, and saved. A missed edge cannot be
 * detected this way (F_ENCODER is never set). */
ISR(INT0_vect, ISR_NAKED) {
    __asm__ __volatile__(
        "push r24\n\t"
        "in r24, __SREG__\n\t"
        "push r24\n\t"
        "push r25\n\t"
        "in r24, %[pind]\n\t"
        "sbrc r24, %[b]\n\t"
        "com r24\n\t"        /* bit A of r24 = A ^ B */
        "bst r24, %[a]\n\t"
        "in r24, %[lo]\n\t"
        "in r25, %[hi]\n\t"
        "brts 1f\n\t"
        "sbiw r24, 1\n\t"
        "rjmp 2f\n"
        "1:\n\t"
        "adiw r24, 1\n"
        "2:\n\t"
        "out %[hi], r25\n\t"
        "out %[lo], r24\n\t"
        "pop r25\n\t"
        "pop r24\n\t"
        "out __SREG__, r24\n\t"
        "pop r24\n\t"
        "reti\n\t" ::[pind] "I"(_SFR_IO_ADDR(PIND)),
        [lo] "I"(_SFR_IO_ADDR(ENC_LO)), [hi] "I"(_SFR_IO_ADDR(ENC_HI)), [a] "I"(PD2),
        [b] "I"(PD3));
}

/* The counts since the last call (interrupts off while reading and clearing them). */
static int16_t encoder_take(void) {
    int16_t delta;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        delta = (int16_t)((uint16_t)ENC_LO | ((uint16_t)ENC_HI << 8));
        ENC_LO = 0;
        ENC_HI = 0;
    }
    return delta;
}

/* ---- outputs and fault inputs ------------------------------------------------------------- */
/* Fast PWM holds OC2A high for OCR2A + 1 of every 256 timer counts, so the duty is d/256
 * with d = OCR2A + 1 = 1..256, and d = 0 is the driver's enable pin off. d resolves 600/256 =
 * 2.3 N.mm; the remainder of each tick's duty is carried to the next (first-order error
 * feedback), so the torque averaged over a few ticks is exact (truncating to d/255 biased the
 * settled grip by ~1 % of the step on the simulated board). */
static uint32_t duty_remainder;

static void drive_motor(int32_t torque_mnmm) {
    uint32_t magnitude = (uint32_t)(torque_mnmm < 0 ? -torque_mnmm : torque_mnmm);
    if (magnitude > (uint32_t)HW_TORQUE_LIMIT_MNMM) magnitude = (uint32_t)HW_TORQUE_LIMIT_MNMM;
    uint32_t scaled = magnitude * 256UL + (torque_mnmm ? duty_remainder : 0UL);
    /* d = scaled / limit and the remainder, by shift and subtract (9 quotient bits: scaled <
     * 257 limit), ~150 cycles where the library's 32-bit division took ~600 */
    uint32_t div = (uint32_t)HW_TORQUE_LIMIT_MNMM << 8;
    uint16_t d = 0;
    for (uint8_t b = 9; b; b--) {
        d = (uint16_t)(d << 1);
        if (scaled >= div) {
            scaled -= div;
            d |= 1u;
        }
        div >>= 1;
    }
    if (d > 256u) {
        d = 256u;
        duty_remainder = 0;
    } else {
        duty_remainder = scaled;
    }
    if (torque_mnmm < 0) {
        PORTB |= _BV(PB0);
    } else {
        PORTB &= (uint8_t)~_BV(PB0);
    }
    OCR2A = (uint8_t)(d ? d - 1u : 0u);
    if (d == 0) {
        PORTB &= (uint8_t)~_BV(PB1);
    } else {
        PORTB |= _BV(PB1);
    }
}

static uint8_t read_faults(void) {
    uint8_t f = 0;
    if (!(PINC & _BV(PC0))) f |= PROTO_F_OVER_CURRENT;
    if (!(PINC & _BV(PC1))) f |= PROTO_F_LIMIT_SWITCH;
    return f;
}

static void hardware_init(void) {
    /* UART 1 Mbaud, 8N1 */
    UCSR0A = _BV(U2X0);
    UBRR0 = 1;
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    /* Timer1: CTC, prescaler 8 (2 MHz), 1 kHz compare */
    TCCR1A = 0;
    TCCR1B = _BV(WGM12) | _BV(CS11);
    OCR1A = 1999;
    TIMSK1 = _BV(OCIE1A);
    /* Encoder inputs with pull-ups, an interrupt on either edge of A */
    DDRD &= (uint8_t)~(_BV(PD2) | _BV(PD3));
    PORTD |= _BV(PD2) | _BV(PD3);
    EICRA = _BV(ISC00); /* INT0 on any change of A */
    EIMSK = _BV(INT0);
    /* Motor: PB3 PWM (Timer2 fast PWM, no prescaler), PB0 direction, PB1 enable (off) */
    DDRB |= _BV(PB3) | _BV(PB0) | _BV(PB1);
    PORTB &= (uint8_t)~_BV(PB1);
    TCCR2A = _BV(COM2A1) | _BV(WGM21) | _BV(WGM20);
    TCCR2B = _BV(CS20);
    OCR2A = 0;
    /* Vibrotactile: PD6 PWM (Timer0 fast PWM) */
    DDRD |= _BV(PD6);
    TCCR0A = _BV(COM0A1) | _BV(WGM01) | _BV(WGM00);
    TCCR0B = _BV(CS01);
    OCR0A = 0;
    /* Fault inputs with pull-ups */
    DDRC &= (uint8_t)~(_BV(PC0) | _BV(PC1));
    PORTC |= _BV(PC0) | _BV(PC1);
}

int main(void) {
    static hand_state hand;
    static proto_parser parser;
    static proto_frame frame;
    static uint8_t out[PROTO_MAX_FRAME];

    wdt_enable(WDTO_60MS);
    hardware_init();
    drive_motor(0);
    hand_init(&hand, ENCODER_COUNTS_PER_REV, TICK_RATE_HZ, HW_TORQUE_LIMIT_MNMM, FEEDBACK_LEVELS);
    proto_parser_init(&parser);
    sei();

    for (;;) {
        wdt_reset();
        int c;
        while ((c = uart_getc()) >= 0) {
            if (proto_parser_push(&parser, (uint8_t)c, &frame)) {
                size_t n = hand_on_frame(&hand, &frame, micros(), read_faults(), out);
                if (!hand.enabled) drive_motor(0); /* an e-stop acts now, not at the next tick */
                if (n) uart_send(out, n);
            }
        }
        if (tick_pending) {
            tick_pending = 0;
            ticks_unserved = 0;
            int32_t counts;
            encoder_counts += encoder_take(); /* < 32768 edges per tick: 30x the fastest closing */
            counts = encoder_counts;
            int32_t applied;
            uint8_t level;
            size_t n = hand_tick(&hand, micros(), counts, read_faults(), &applied, &level, out);
            drive_motor(applied);
            /* level < FEEDBACK_LEVELS; the duty step is a constant (no division per tick) */
            OCR0A = (uint8_t)(FEEDBACK_LEVELS > 1U ? level * (255U / (FEEDBACK_LEVELS - 1U)) : 0U);
            if (n) uart_send(out, n);
        }
    }
}
