/* The hand firmware's session logic, hardware-free: frames in, replies and the torque to
 * apply out. Mirrors controller/devices/serial/emulator.py (same watchdog, enable, CONFIG
 * and HELLO rules); main_avr.c wires it to the UART, timer, encoder and motor driver. */
#ifndef MYOHAND_HAND_LOGIC_H
#define MYOHAND_HAND_LOGIC_H

#include <stddef.h>
#include <stdint.h>

#include "onboard.h"
#include "protocol.h"

#define FW_MAJOR 0u
#define FW_MINOR 1u
#define FW_PATCH 0u

typedef struct {
    /* fixed by the hardware */
    uint32_t counts_per_rev;
    uint16_t tick_rate_hz;
    int32_t hw_limit_mnmm;
    uint8_t feedback_levels;
    /* configured by CONFIG */
    uint16_t rate_hz;
    uint16_t watchdog_ms;
    uint32_t watchdog_us; /* watchdog_ms * 1000 (no multiply a tick) */
    int32_t limit_mnmm;
    uint16_t decimation;
    /* session */
    uint8_t enabled;
    uint8_t status_latch;
    int32_t torque_cmd_mnmm;
    uint8_t level;
    uint8_t cmd_seq;
    uint32_t last_torque_us;
    uint8_t tx_seq;
    uint16_t tick_count;
    uint32_t watchdog_trips;
    /* onboard mode (docs/serial-protocol.md): the controller runs here */
    uint8_t mode;
    float rad_per_count;
    float dt_s;
    onboard_state ob;
} hand_state;

void hand_init(hand_state *h, uint32_t counts_per_rev, uint16_t tick_rate_hz, int32_t hw_limit_mnmm,
               uint8_t feedback_levels);

/* Act on one host frame at time now_us; writes any reply into out (PROTO_MAX_FRAME bytes)
 * and returns its length (0: no reply). faults are the hardware fault bits now. */
size_t hand_on_frame(hand_state *h, const proto_frame *f, uint32_t now_us, uint8_t faults,
                     uint8_t *out);

/* One control tick: watchdog, faults, limit; in onboard mode the controller step too. Sets *applied_mnmm (the torque to drive) and
 * *level (vibrotactile), writes the ENCODER frame into out when this tick sends one and
 * returns its length (0 on decimated ticks). In onboard mode the frame is STATE, and a silent
 * host starts the hold/ramp instead of the immediate watchdog trip. */
size_t hand_tick(hand_state *h, uint32_t now_us, int32_t counts, uint8_t faults,
                 int32_t *applied_mnmm, uint8_t *level, uint8_t *out);

#endif
