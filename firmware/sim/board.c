/* The simulated board: the firmware ELF on simavr's ATmega328P, with the hand's pins exposed
 * to a host program (firmware/sim/board.py, through ctypes).
 *
 * The caller runs the core in slices (board_run_until) and, between slices, exchanges what a
 * real board's connectors carry:
 *   UART0        bytes in (queued here, fed to the core's receiver as its FIFO has room, at the
 *                baud rate simavr models) and bytes out (collected from the transmitter);
 *   PB3/PB0/PB1  motor PWM (OC2A), direction, driver enable: measured AT THE PINS, as the
 *                number of cycles the driver was on (PWM high and enable high), signed by the
 *                direction pin, since the last board_take_outputs (two corrections for
 *                simavr artefacts: OCR2A = 0xFF, see on_ocr2a; PORT writes on a pin the
 *                timer owns, see timer_owns_pin), and the cycle the firmware last changed
 *                the driver's setting (duty, direction, enable);
 *   PD6          vibrotactile PWM (OC0A): high cycles at the pin;
 *   PD2/PD3      quadrature encoder A/B: board_set_encoder spreads the edges to a target count
 *                evenly over a number of cycles (Gray code 00, 01, 11, 10 counting up, A = PD2
 *                is bit 0), so the firmware's INT0/INT1 service every edge as on a real encoder;
 *   PC0/PC1      over-current comparator and limit switch (active low) driven from outside.
 * A watchdog reset of the core (its WDT firing with WDE set) is counted, with its cycle.
 * board_hang() parks the program counter on a self-jump in unused flash with interrupts
 * enabled: the main loop stops, the interrupts keep running, without any test hook in the
 * firmware; only the firmware's tick interrupt (driver off after 3 unserved ticks) and the
 * AVR's own watchdog (reset) act.
 *
 * Nothing here is simavr's code: it is linked against Debian's libsimavr (-lsimavr -lelf).
 */
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <simavr/avr_extint.h>
#include <simavr/sim_core.h>
#include <simavr/avr_ioport.h>
#include <simavr/avr_timer.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_irq.h>
#include <simavr/sim_cycle_timers.h>

#define RX_QUEUE 4096U /* host -> AVR bytes waiting for the receiver FIFO */
#define TX_QUEUE 65536U /* AVR -> host bytes not yet taken */

typedef struct {
    uint64_t cycles;            /* cycles since the last take */
    int64_t drive_cycles;       /* cycles the driver was on, + closing (PB0 low), - opening */
    uint64_t pwm_high_cycles;   /* cycles PB3 was high, whatever the enable */
    uint64_t vib_high_cycles;   /* cycles PD6 was high */
    uint64_t last_drive_cycle;  /* last cycle the driver was on (0: never) */
    uint64_t drive_set_cycle;   /* last cycle the driver's setting changed (0: never) */
    uint64_t now;               /* the core's cycle counter */
    uint32_t resets;            /* watchdog resets so far */
    uint64_t last_reset_cycle;  /* cycle of the last one */
    uint8_t pwm, dir, enable, vib; /* pin levels now */
    int32_t encoder;            /* the count the encoder pins show now */
    uint32_t rx_dropped;        /* host bytes refused (queue full) */
    uint32_t tx_dropped;        /* AVR bytes lost (not taken in time) */
} board_outputs;

typedef struct board {
    avr_t *avr;
    void (*run_fn)(avr_t *);
    avr_irq_t *uart_in;
    uint8_t xon;
    uint8_t rx_q[RX_QUEUE];
    uint32_t rx_head, rx_tail;
    uint8_t tx_q[TX_QUEUE];
    uint32_t tx_head, tx_tail;
    /* pins */
    avr_irq_t *enc_a, *enc_b, *fault_oc, *fault_limit;
    avr_irq_t *pwm_irq, *dir_irq, *enable_irq, *vib_irq;
    uint8_t pwm, dir, enable, vib;
    uint8_t pwm_full, vib_full; /* OCR at TOP in non-inverting fast PWM: the pin stays high */
    uint64_t drive_since, vib_since, take_since, last_drive;
    uint64_t drive_set; /* last change of OCR2A, direction or enable: the firmware's write */
    int64_t drive_acc;
    uint64_t pwm_acc, vib_acc;
    /* encoder */
    int32_t enc_pos, enc_target;
    avr_cycle_count_t enc_interval;
    uint8_t portc_inputs; /* PC0, PC1 levels driven from outside */
    /* resets */
    uint32_t resets;
    uint64_t last_reset_cycle;
    uint32_t rx_dropped, tx_dropped;
    /* cycle profile (board_profile): cycles per flash word of the program counter */
    uint64_t *profile;
    uint32_t profile_words;
} board;

/* ---- UART ---------------------------------------------------------------------------------- */

static void feed_uart(board *b) {
    while (b->xon && b->rx_tail != b->rx_head) {
        uint8_t byte = b->rx_q[b->rx_tail];
        b->rx_tail = (b->rx_tail + 1U) % RX_QUEUE;
        avr_raise_irq(b->uart_in, byte); /* may call on_xoff before it returns */
    }
}

static void on_uart_out(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    board *b = param;
    uint32_t next = (b->tx_head + 1U) % TX_QUEUE;
    if (next == b->tx_tail) {
        b->tx_dropped++;
        return;
    }
    b->tx_q[b->tx_head] = (uint8_t)value;
    b->tx_head = next;
}

static void on_xon(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)value;
    board *b = param;
    b->xon = 1;
    feed_uart(b);
}

static void on_xoff(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)value;
    ((board *)param)->xon = 0;
}

/* ---- outputs: time-weighted pin levels ------------------------------------------------------ */

static void account_drive(board *b) {
    uint64_t now = b->avr->cycle;
    uint8_t pwm = b->pwm || b->pwm_full;
    if (pwm && b->enable) {
        int64_t dt = (int64_t)(now - b->drive_since);
        b->drive_acc += b->dir ? -dt : dt;
        b->last_drive = now;
    }
    if (pwm) b->pwm_acc += now - b->drive_since;
    b->drive_since = now;
}

static void account_vib(board *b) {
    uint64_t now = b->avr->cycle;
    if (b->vib || b->vib_full) b->vib_acc += now - b->vib_since;
    b->vib_since = now;
}

/* simavr 1.6 drives OCnA low for a whole period when OCRnA = TOP (0xFF) in fast PWM: its
 * compare match and overflow coincide and only the "clear" is applied. A real ATmega328P
 * holds the pin high (duty 256/256). The timers raise TIMER_IRQ_OUT_PWM0 with the new OCRnA
 * on every change in fast PWM mode; at TOP with COMnA = 10 (non-inverting) the pin counts
 * as high until OCRnA changes. (TCCR2A is at 0xB0, TCCR0A at 0x44; COMnA1 is bit 7.) */
#define TCCR0A_ADDR 0x44U
#define PINC_ADDR 0x26U
#define PIND_ADDR 0x29U
#define TCCR2A_ADDR 0xB0U

static uint8_t at_top_non_inverting(avr_t *avr, uint16_t tccr_addr, uint32_t ocr) {
    uint8_t com = (uint8_t)(avr->data[tccr_addr] >> 6);
    return (uint8_t)(ocr == 0xFFU && com == 2U);
}

static void on_ocr2a(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    board *b = param;
    account_drive(b);
    b->drive_set = b->avr->cycle;
    b->pwm_full = at_top_non_inverting(b->avr, TCCR2A_ADDR, value);
}

static void on_ocr0a(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    board *b = param;
    account_vib(b);
    b->vib_full = at_top_non_inverting(b->avr, TCCR0A_ADDR, value);
}

/* While COMnA is nonzero the timer owns OCnA: a real ATmega328P ignores the PORT bit. simavr
 * 1.6 does not: any write to the PORT register re-raises every output pin's IRQ with its PORT
 * bit (avr_ioport_update_irqs), so each `PORTB |= _BV(PB1)` in drive_motor drove OC2A's IRQ
 * low mid-pulse, and the plant got 0.4 % (at 134 N.mm) to 1 % (near full duty) less torque
 * than the firmware set (PD6 the same way at a write to PORTD; the firmware writes it only at
 * its init). So a pin's level counts from its timer's compare output (on_*_timer) while the
 * timer owns it, and from the pin's IRQ only while it does not (COMnA = 0: before the
 * firmware's init, after a reset). */
static uint8_t timer_owns_pin(avr_t *avr, uint16_t tccr_addr) {
    return (uint8_t)((avr->data[tccr_addr] >> 6) != 0U);
}

static void set_pwm(board *b, uint32_t value) {
    account_drive(b);
    b->pwm = (uint8_t)(value & 1U);
}

static void on_pwm(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    board *b = param;
    if (!timer_owns_pin(b->avr, TCCR2A_ADDR)) set_pwm(b, value);
}

static void on_pwm_timer(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    board *b = param;
    if (timer_owns_pin(b->avr, TCCR2A_ADDR)) set_pwm(b, value);
}

static void on_dir(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    board *b = param;
    account_drive(b);
    b->drive_set = b->avr->cycle;
    b->dir = (uint8_t)(value & 1U);
}

static void on_enable(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    board *b = param;
    account_drive(b);
    b->drive_set = b->avr->cycle;
    b->enable = (uint8_t)(value & 1U);
}

static void set_vib(board *b, uint32_t value) {
    account_vib(b);
    b->vib = (uint8_t)(value & 1U);
}

static void on_vib(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    board *b = param;
    if (!timer_owns_pin(b->avr, TCCR0A_ADDR)) set_vib(b, value);
}

static void on_vib_timer(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    board *b = param;
    if (timer_owns_pin(b->avr, TCCR0A_ADDR)) set_vib(b, value);
}

/* ---- inputs --------------------------------------------------------------------------------- */

static uint8_t gray_ab(int32_t count) {
    static const uint8_t seq[4] = {0x0U, 0x1U, 0x3U, 0x2U};
    return seq[(uint32_t)count & 3U];
}

static void show_encoder(board *b) {
    uint8_t ab = gray_ab(b->enc_pos);
    /* the external levels survive the firmware's own writes to PORTD/DDRD */
    avr_ioport_external_t ext = {.name = 'D', .mask = 0x0CU, .value = (uint8_t)(ab << 2)};
    avr_ioctl(b->avr, AVR_IOCTL_IOPORT_SET_EXTERNAL('D'), &ext);
    avr_raise_irq(b->enc_a, ab & 1U);
    avr_raise_irq(b->enc_b, (ab >> 1) & 1U);
}

static void show_portc(board *b) {
    avr_ioport_external_t ext = {.name = 'C', .mask = 0x03U, .value = b->portc_inputs};
    avr_ioctl(b->avr, AVR_IOCTL_IOPORT_SET_EXTERNAL('C'), &ext);
    avr_raise_irq(b->fault_oc, b->portc_inputs & 1U);
    avr_raise_irq(b->fault_limit, (b->portc_inputs >> 1) & 1U);
}

static avr_cycle_count_t encoder_edge(avr_t *avr, avr_cycle_count_t when, void *param) {
    (void)avr;
    board *b = param;
    if (b->enc_pos == b->enc_target) return 0;
    b->enc_pos += b->enc_target > b->enc_pos ? 1 : -1;
    show_encoder(b);
    return b->enc_pos == b->enc_target ? 0 : when + b->enc_interval;
}

/* simavr logs to stdout (and loading the ELF logs whatever the level): warnings and errors
 * go to stderr instead, so that stdout stays the caller's (myohand emulate prints the pty's
 * path there). */
static void board_logger(avr_t *avr, const int level, const char *format, va_list ap) {
    (void)avr;
    if (level <= LOG_WARNING) vfprintf(stderr, format, ap);
}

/* ---- public --------------------------------------------------------------------------------- */

board *board_new(const char *elf_path, uint32_t frequency_hz);
void board_free(board *b);
int board_run_until(board *b, uint64_t cycle);
uint32_t board_uart_write(board *b, const uint8_t *data, uint32_t n);
uint32_t board_uart_read(board *b, uint8_t *out, uint32_t max);
void board_set_encoder(board *b, int32_t target, uint32_t over_cycles);
void board_set_inputs(board *b, uint8_t over_current, uint8_t limit_switch);
void board_take_outputs(board *b, board_outputs *out);
int board_hang(board *b);

board *board_new(const char *elf_path, uint32_t frequency_hz) {
    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    avr_global_logger_set(board_logger);
    if (elf_read_firmware(elf_path, &fw) != 0) return NULL;
    avr_t *avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) return NULL;
    if (avr_init(avr) != 0) return NULL;
    avr->log = LOG_ERROR;
    fw.frequency = frequency_hz;
    avr_load_firmware(avr, &fw);
    avr->frequency = frequency_hz;

    board *b = calloc(1, sizeof *b);
    if (!b) return NULL;
    b->avr = avr;
    b->run_fn = avr->run;

    uint32_t flags = 0; /* no stdout echo, no sleeping in the core when the firmware polls */
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    b->uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            on_uart_out, b);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            on_xon, b);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            on_xoff, b);
    b->xon = 1;

    b->pwm_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 3);
    b->dir_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 0);
    b->enable_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 1);
    b->vib_irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 6);
    avr_irq_register_notify(b->pwm_irq, on_pwm, b);
    avr_irq_register_notify(b->dir_irq, on_dir, b);
    avr_irq_register_notify(b->enable_irq, on_enable, b);
    avr_irq_register_notify(b->vib_irq, on_vib, b);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('2'), TIMER_IRQ_OUT_PWM0),
                            on_ocr2a, b);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('0'), TIMER_IRQ_OUT_PWM0),
                            on_ocr0a, b);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('2'), TIMER_IRQ_OUT_COMP),
                            on_pwm_timer, b);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('0'), TIMER_IRQ_OUT_COMP),
                            on_vib_timer, b);

    b->enc_a = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 2);
    b->enc_b = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 3);
    b->fault_oc = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), 0);
    b->fault_limit = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('C'), 1);
    /* simavr's "strict" low-level emulation keeps re-raising INT0/INT1 every cycle while the
     * pin is low, even after the firmware has switched the pin to any-edge (ISC = 01); the
     * encoder idles low half the time, so turn that emulation off (a low level then raises
     * the flag once, as an edge would; the firmware never uses level mode). */
    avr_extint_set_strict_lvl_trig(avr, 0, 0);
    avr_extint_set_strict_lvl_trig(avr, 1, 0);
    b->portc_inputs = 0x03U; /* both inactive (high) */
    show_encoder(b);
    show_portc(b);
    return b;
}

void board_free(board *b) {
    if (!b) return;
    avr_terminate(b->avr);
    free(b->avr);
    free(b->profile);
    free(b);
}

/* The cycle profile: the cycles of each step of the core go to the word the program counter
 * was at, except a step that ends on an interrupt vector (the core took an interrupt after the
 * instruction): those go to the vector's word, so a handler's cost includes its entry (at
 * most the interrupted instruction's 1-4 cycles too many). The vector table is the first
 * PROFILE_VECTOR_BYTES of flash (26 vectors of 4 bytes on the ATmega328P). */
#define PROFILE_VECTOR_BYTES 104U
static void profile_step(board *b, uint32_t pc0, uint64_t cycles) {
    uint32_t pc = b->avr->pc;
    uint32_t at = (pc < PROFILE_VECTOR_BYTES && pc0 >= PROFILE_VECTOR_BYTES) ? pc : pc0;
    if (at / 2U < b->profile_words) b->profile[at / 2U] += cycles;
}

/* Start (on != 0, from zero) or stop profiling. */
int board_profile(board *b, int on);
int board_profile(board *b, int on) {
    free(b->profile);
    b->profile = NULL;
    b->profile_words = 0;
    if (!on) return 0;
    uint32_t words = (b->avr->flashend + 1U) / 2U;
    b->profile = calloc(words, sizeof *b->profile);
    if (!b->profile) return -1;
    b->profile_words = words;
    return 0;
}

/* Copy the profile (cycles per flash word) into out[0..n); returns the words copied. */
uint32_t board_profile_read(board *b, uint64_t *out, uint32_t n);
uint32_t board_profile_read(board *b, uint64_t *out, uint32_t n) {
    if (!b->profile) return 0;
    if (n > b->profile_words) n = b->profile_words;
    memcpy(out, b->profile, (size_t)n * sizeof *out);
    return n;
}

/* Run the core until its cycle counter reaches `cycle`. Returns 0, or the simavr state
 * (cpu_Done, cpu_Crashed) that stopped it. */
int board_run_until(board *b, uint64_t cycle) {
    avr_t *avr = b->avr;
    while (avr->cycle < cycle) {
        int resetting = avr->run != b->run_fn; /* the watchdog scheduled a reset for this step */
        uint32_t pc0 = avr->pc;
        avr_cycle_count_t c0 = avr->cycle;
        int state = avr_run(avr);
        if (b->profile) profile_step(b, pc0, avr->cycle - c0);
        if (resetting) {
            b->resets++;
            b->last_reset_cycle = avr->cycle;
            /* The reset floats every pin; the driver's pull-downs turn it off. simavr does not
             * raise the pin IRQs at reset, so do it (the cached levels must follow, or the
             * firmware's first PWM edge after its re-init would be filtered as "no change"). */
            avr_raise_irq(b->pwm_irq, 0);
            avr_raise_irq(b->dir_irq, 0);
            avr_raise_irq(b->enable_irq, 0);
            avr_raise_irq(b->vib_irq, 0);
            account_drive(b);
            account_vib(b);
            b->pwm_full = b->vib_full = 0;
            /* The reset also cleared the PIN registers, while the cached IRQ levels of the
             * inputs are unchanged (raising them again would be filtered): put the levels
             * the encoder and the fault inputs still drive back into PIND and PINC. */
            avr->data[PIND_ADDR] = (uint8_t)((avr->data[PIND_ADDR] & ~0x0CU) |
                                             (uint8_t)(gray_ab(b->enc_pos) << 2));
            avr->data[PINC_ADDR] = (uint8_t)((avr->data[PINC_ADDR] & ~0x03U) | b->portc_inputs);
        }
        if (state == cpu_Done || state == cpu_Crashed) return state;
    }
    return 0;
}

uint32_t board_uart_write(board *b, const uint8_t *data, uint32_t n) {
    uint32_t i = 0;
    for (; i < n; i++) {
        uint32_t next = (b->rx_head + 1U) % RX_QUEUE;
        if (next == b->rx_tail) break;
        b->rx_q[b->rx_head] = data[i];
        b->rx_head = next;
    }
    b->rx_dropped += n - i;
    feed_uart(b);
    return i;
}

uint32_t board_uart_read(board *b, uint8_t *out, uint32_t max) {
    uint32_t n = 0;
    while (n < max && b->tx_tail != b->tx_head) {
        out[n++] = b->tx_q[b->tx_tail];
        b->tx_tail = (b->tx_tail + 1U) % TX_QUEUE;
    }
    return n;
}

/* Move the encoder to `target` counts, one Gray-code edge at a time, spread evenly over the
 * next `over_cycles` cycles (a new target replaces the old one). */
void board_set_encoder(board *b, int32_t target, uint32_t over_cycles) {
    avr_cycle_timer_cancel(b->avr, encoder_edge, b);
    b->enc_target = target;
    int64_t steps = (int64_t)target - (int64_t)b->enc_pos;
    if (steps < 0) steps = -steps;
    if (steps == 0) return;
    uint64_t interval = (uint64_t)over_cycles / (uint64_t)steps;
    b->enc_interval = interval ? interval : 1U;
    avr_cycle_timer_register(b->avr, b->enc_interval, encoder_edge, b);
}

/* Fault inputs: nonzero = asserted (the pin is pulled low, as the comparator/switch would). */
void board_set_inputs(board *b, uint8_t over_current, uint8_t limit_switch) {
    b->portc_inputs = (uint8_t)((over_current ? 0U : 1U) | (limit_switch ? 0U : 2U));
    show_portc(b);
}

void board_take_outputs(board *b, board_outputs *out) {
    uint64_t now = b->avr->cycle;
    account_drive(b);
    account_vib(b);
    out->cycles = now - b->take_since;
    out->drive_cycles = b->drive_acc;
    out->pwm_high_cycles = b->pwm_acc;
    out->vib_high_cycles = b->vib_acc;
    out->last_drive_cycle = b->last_drive;
    out->drive_set_cycle = b->drive_set;
    out->now = now;
    out->resets = b->resets;
    out->last_reset_cycle = b->last_reset_cycle;
    out->pwm = b->pwm;
    out->dir = b->dir;
    out->enable = b->enable;
    out->vib = b->vib;
    out->encoder = b->enc_pos;
    out->rx_dropped = b->rx_dropped;
    out->tx_dropped = b->tx_dropped;
    b->take_since = now;
    b->drive_acc = 0;
    b->pwm_acc = 0;
    b->vib_acc = 0;
}

/* Stop the main loop: the program counter parks on `rjmp .` written in the last flash word
 * (unused by the firmware); the interrupt handlers keep running. Returns -1 if that word is
 * part of the program. */
int board_hang(board *b) {
    avr_t *avr = b->avr;
    uint32_t addr = avr->flashend - 1U; /* byte address of the last word */
    if (addr < avr->codeend) return -1;
    avr->flash[addr] = 0xFFU; /* rjmp .-2 = 0xCFFF, little endian */
    avr->flash[addr + 1U] = 0xCFU;
    avr->pc = addr;
    /* The main loop runs with interrupts on: a slice may have ended inside an ISR (I clear,
     * its RETI never to run), which would hang the interrupts too; a hang of the main loop
     * keeps them. */
    avr_sreg_set(avr, S_I, 1);
    return 0;
}

/* One byte of the core's data space (registers, I/O, RAM), for diagnostics. */
uint8_t board_peek(board *b, uint16_t addr);
uint8_t board_peek(board *b, uint16_t addr) {
    return addr <= b->avr->ramend ? b->avr->data[addr] : 0U;
}

/* The program counter (byte address), for diagnostics. */
uint32_t board_pc(board *b);
uint32_t board_pc(board *b) { return b->avr->pc; }
