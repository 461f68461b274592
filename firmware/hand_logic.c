/* The hand firmware's session logic (see hand_logic.h and docs/serial-protocol.md). */
#include "hand_logic.h"

#include <stdbool.h>

static void hand_disable(hand_state *h) {
    h->enabled = 0;
    h->torque_cmd_mnmm = 0;
}

static void hand_set_mode(hand_state *h, uint8_t mode) {
    h->mode = mode;
    h->torque_cmd_mnmm = 0;
    if (mode == PROTO_MODE_ONBOARD) onboard_start(&h->ob);
}

void hand_init(hand_state *h, uint32_t counts_per_rev, uint16_t tick_rate_hz, int32_t hw_limit_mnmm,
               uint8_t feedback_levels) {
    h->counts_per_rev = counts_per_rev;
    h->tick_rate_hz = tick_rate_hz;
    h->hw_limit_mnmm = hw_limit_mnmm;
    h->feedback_levels = feedback_levels ? feedback_levels : 1;
    h->rate_hz = tick_rate_hz;
    h->watchdog_ms = 100;
    h->watchdog_us = 100000UL;
    h->limit_mnmm = hw_limit_mnmm;
    h->decimation = 1;
    h->status_latch = 0;
    h->level = 0;
    h->cmd_seq = 0;
    h->last_torque_us = 0;
    h->tx_seq = 0;
    h->tick_count = 0;
    h->watchdog_trips = 0;
    h->rad_per_count = 6.28318530718f / (float)(counts_per_rev ? counts_per_rev : 1u);
    h->dt_s = 1.0f / (float)(tick_rate_hz ? tick_rate_hz : 1u);
    onboard_init(&h->ob, 1000000UL / (tick_rate_hz ? tick_rate_hz : 1u), h->rad_per_count);
    h->mode = PROTO_MODE_HOST;
    hand_disable(h);
}

static uint8_t next_seq(hand_state *h) { return h->tx_seq++; }

size_t hand_on_frame(hand_state *h, const proto_frame *f, uint32_t now_us, uint8_t faults,
                     uint8_t *out) {
    switch (f->type) {
    case PROTO_TORQUE:
        if (f->len != 5) break;
        if (h->mode != PROTO_MODE_HOST) {
            return proto_encode_ack(next_seq(h), PROTO_TORQUE, f->seq, PROTO_ACK_REFUSED, out);
        }
        h->torque_cmd_mnmm = (int32_t)proto_get_u32(f->payload);
        h->level = f->payload[4] < h->feedback_levels ? f->payload[4] : (uint8_t)(h->feedback_levels - 1);
        h->cmd_seq = f->seq;
        h->last_torque_us = now_us;
        return 0;
    case PROTO_HEARTBEAT:
        if (f->len != 4) break;
        return proto_encode_pong(next_seq(h), proto_get_u32(f->payload), now_us, out);
    case PROTO_HELLO:
        if (f->len != 1) break;
        /* A new session starts in the safe state, in host mode (the design is kept). */
        hand_disable(h);
        hand_set_mode(h, PROTO_MODE_HOST);
        h->status_latch = 0;
        return proto_encode_hello_reply(next_seq(h), FW_MAJOR, FW_MINOR, FW_PATCH, h->counts_per_rev,
                                        (uint16_t)(h->tick_rate_hz / h->decimation), h->watchdog_ms,
                                        h->limit_mnmm, h->feedback_levels, out);
    case PROTO_ENABLE: {
        if (f->len != 1) break;
        uint8_t result = PROTO_ACK_OK;
        if (f->payload[0] && faults) {
            result = PROTO_ACK_REFUSED;
        } else if (f->payload[0]) {
            h->enabled = 1;
            h->status_latch &= (uint8_t)~PROTO_ST_WATCHDOG;
            h->last_torque_us = now_us;
            if (h->mode == PROTO_MODE_ONBOARD) {
                onboard_restart(&h->ob);
                h->ob.phase = ONBOARD_TRACK; /* the last set point, tracked again */
                h->ob.hold_steps = 0;
            }
        } else {
            hand_disable(h);
        }
        return proto_encode_ack(next_seq(h), PROTO_ENABLE, f->seq, result, out);
    }
    case PROTO_CONFIG: {
        if (f->len != 8) break;
        uint16_t rate = proto_get_u16(f->payload);
        uint16_t wd = proto_get_u16(f->payload + 2);
        int32_t limit = (int32_t)proto_get_u32(f->payload + 4);
        uint8_t ok = rate >= 1 && rate <= h->tick_rate_hz && wd >= 10 && wd <= 5000 && limit > 0 &&
                     limit <= h->hw_limit_mnmm;
        if (ok) {
            uint16_t dec = (uint16_t)(((uint32_t)h->tick_rate_hz + rate / 2u) / rate);
            h->decimation = dec < 1u ? 1u : dec;
            h->rate_hz = rate;
            h->watchdog_ms = wd;
            h->watchdog_us = (uint32_t)wd * 1000u;
            h->limit_mnmm = limit;
        }
        return proto_encode_ack(next_seq(h), PROTO_CONFIG, f->seq,
                                ok ? PROTO_ACK_OK : PROTO_ACK_REFUSED, out);
    }
    case PROTO_CTRL_DATA: {
        if (f->len < 5 || (f->len - 1u) % 4u != 0) break;
        bool ok = onboard_stage(&h->ob, f->payload[0], f->payload + 1, (uint8_t)((f->len - 1u) / 4u));
        return proto_encode_ack(next_seq(h), PROTO_CTRL_DATA, f->seq,
                                ok ? PROTO_ACK_OK : PROTO_ACK_REFUSED, out);
    }
    case PROTO_CTRL_COMMIT: {
        if (f->len != 3) break;
        bool ok = onboard_commit(&h->ob, f->payload[0], proto_get_u16(f->payload + 1));
        return proto_encode_ack(next_seq(h), PROTO_CTRL_COMMIT, f->seq,
                                ok ? PROTO_ACK_OK : PROTO_ACK_REFUSED, out);
    }
    case PROTO_MODE: {
        if (f->len != 1) break;
        uint8_t mode = f->payload[0];
        bool has_design = h->ob.live.nz != 0;
        bool ok = mode == PROTO_MODE_HOST || (mode == PROTO_MODE_ONBOARD && has_design);
        if (ok && mode != h->mode) {
            /* Changing who runs the controller: safe state until the host enables again. */
            hand_disable(h);
            hand_set_mode(h, mode);
        }
        return proto_encode_ack(next_seq(h), PROTO_MODE, f->seq,
                                ok ? PROTO_ACK_OK : PROTO_ACK_REFUSED, out);
    }
    case PROTO_SETPOINT:
        if (f->len != 4) break;
        if (h->mode != PROTO_MODE_ONBOARD) {
            return proto_encode_ack(next_seq(h), PROTO_SETPOINT, f->seq, PROTO_ACK_REFUSED, out);
        }
        onboard_setpoint(&h->ob, proto_get_f32(f->payload));
        h->cmd_seq = f->seq;
        h->last_torque_us = now_us;
        return 0;
    default:
        if (f->type >= 0x80) return 0; /* a hand-to-host type (an echo): ignore */
        return proto_encode_ack(next_seq(h), f->type, f->seq, PROTO_ACK_UNKNOWN_TYPE, out);
    }
    return proto_encode_ack(next_seq(h), f->type, f->seq, PROTO_ACK_BAD_PAYLOAD, out);
}

static int32_t clamp_limit(int32_t command, int32_t limit) {
    return command > limit ? limit : command < -limit ? -limit : command;
}

size_t hand_tick(hand_state *h, uint32_t now_us, int32_t counts, uint8_t faults,
                 int32_t *applied_mnmm, uint8_t *level, uint8_t *out) {
    /* Unsigned subtraction: correct across the 71-minute wrap of the microsecond clock. */
    bool silent = (uint32_t)(now_us - h->last_torque_us) > h->watchdog_us;
    bool onboard = h->mode == PROTO_MODE_ONBOARD;
    if (h->enabled && silent) {
        if (onboard) {
            onboard_link_silent(&h->ob); /* hold, then ramp to release, then off (below) */
        } else {
            h->watchdog_trips++;
            h->status_latch |= PROTO_ST_WATCHDOG;
            hand_disable(h);
        }
    }
    if (faults && h->enabled) hand_disable(h);
    int32_t command, applied;
    if (onboard) {
        /* The controller runs every tick, enabled or not: disabled, the observer sees u = 0
         * (the torque the motor gets), so xi_hat stays honest. */
        command = onboard_step(&h->ob, now_us, counts, h->enabled ? h->limit_mnmm : 0,
                               h->feedback_levels);
        if (h->ob.phase == ONBOARD_OFF && h->enabled) {
            /* the ramp to release is done and the host is still silent: the watchdog trips */
            h->watchdog_trips++;
            h->status_latch |= PROTO_ST_WATCHDOG;
            hand_disable(h);
        }
        applied = h->enabled ? clamp_limit(command, h->limit_mnmm) : 0;
        h->level = h->ob.fb_step;
    } else {
        command = h->enabled ? h->torque_cmd_mnmm : 0;
        applied = clamp_limit(command, h->limit_mnmm);
    }
    uint8_t status = h->status_latch;
    if (applied != command && h->enabled) status |= PROTO_ST_SATURATED;
    if (h->enabled) status |= PROTO_ST_ENABLED;
    if (onboard) {
        status |= PROTO_ST_ONBOARD;
        if (h->ob.phase == ONBOARD_HOLD) status |= PROTO_ST_HOLD;
        if (h->ob.phase == ONBOARD_RAMP) status |= PROTO_ST_RAMP;
    }
    *applied_mnmm = applied;
    *level = h->enabled ? h->level : 0;
    if (++h->tick_count < h->decimation) return 0;
    h->tick_count = 0;
    if (onboard) {
        proto_state st = {now_us,   counts,         applied,          status, faults, h->cmd_seq,
                          h->ob.xi_mnmm, h->ob.alpha_mnmm, *level, h->ob.phase};
        return proto_encode_state(next_seq(h), &st, out);
    }
    return proto_encode_encoder(next_seq(h), now_us, counts, applied, status, faults, h->cmd_seq, out);
}
