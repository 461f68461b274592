/* The onboard Fig. 2 force controller (see onboard.h and docs/serial-protocol.md). */
#include "onboard.h"

#include <math.h>
#include <string.h>

#include "protocol.h"

/* Offsets of the parts of a block of size nz. */
#define O_BD(nz) ((nz) * (nz))
#define O_CD(nz) (O_BD(nz) + 3u * (nz))
#define O_DD(nz) (O_CD(nz) + 2u * (nz))
#define O_F(nz) (O_DD(nz) + 6u)
#define O_CI(nz) (O_F(nz) + 1u)
#define O_T(nz) (O_CI(nz) + 1u)
#define O_P(nz) (O_T(nz) + 3u * (nz))
#define O_TAIL(nz) (O_P(nz) + 8u)

enum { TAIL_FULL_SCALE = 0, TAIL_N_STEPS, TAIL_HYST, TAIL_RELEASE, TAIL_RAMP, TAIL_HOLD };

static float tail(const onboard_design *d, uint8_t i) { return d->blk[O_TAIL(d->nz) + i]; }

void onboard_init(onboard_state *s) { memset(s, 0, sizeof *s); }

bool onboard_stage(onboard_state *s, uint8_t off, const uint8_t *bytes, uint8_t n) {
    s->swap_pending = 0;
    if ((uint16_t)off + n > ONBOARD_BLOCK_MAX) return false;
    memcpy(&s->staged.blk[off], bytes, (size_t)n * sizeof(float));
    return true;
}

static uint16_t row_mask(const float *row, uint8_t n) {
    uint16_t mask = 0;
    for (uint8_t j = 0; j < n; j++) {
        if (row[j] != 0.0f) mask |= (uint16_t)(1u << j);
    }
    return mask;
}

bool onboard_commit(onboard_state *s, uint8_t nz, uint16_t crc) {
    s->swap_pending = 0;
    if (nz < 1 || nz > ONBOARD_NZ_MAX) return false;
    onboard_design *d = &s->staged;
    uint16_t n = ONBOARD_BLOCK_FLOATS(nz);
    if (proto_crc16((const uint8_t *)d->blk, (size_t)n * sizeof(float), 0xFFFFu) != crc) {
        return false;
    }
    for (uint16_t i = 0; i < n; i++) {
        if (!isfinite(d->blk[i])) return false;
    }
    d->nz = nz;
    float fs = tail(d, TAIL_FULL_SCALE), steps = tail(d, TAIL_N_STEPS), h = tail(d, TAIL_HYST);
    if (!(fs > 0.0f) || !(steps >= 1.0f && steps <= 100.0f) || !(h >= 0.0f) ||
        !(tail(d, TAIL_RAMP) > 0.0f) || !(tail(d, TAIL_HOLD) >= 0.0f)) {
        return false;
    }
    d->n_steps = (uint8_t)steps;
    d->inv_full_scale = 1.0f / fs;
    d->inv_n_steps = 1.0f / (float)d->n_steps;
    /* [Ad | Bd] row i: z columns 0..nz-1, then y, alpha, v_a. */
    for (uint8_t i = 0; i < nz; i++) {
        d->mask_ab[i] = (uint16_t)(row_mask(&d->blk[(uint16_t)i * nz], nz) |
                                   (row_mask(&d->blk[O_BD(nz) + 3u * i], 3) << nz));
    }
    for (uint8_t k = 0; k < 2; k++) {
        d->mask_cd[k] = (uint16_t)(row_mask(&d->blk[O_CD(nz) + (uint16_t)k * nz], nz) |
                                   (row_mask(&d->blk[O_DD(nz) + 3u * k], 2) << nz));
    }
    s->swap_pending = 1;
    return true;
}

void onboard_restart(onboard_state *s) {
    s->restart_pending = 1;
    s->u_nmm = 0.0f;
}

void onboard_start(onboard_state *s) {
    s->restart_pending = 2;
    s->u_nmm = 0.0f;
    s->xi_hat_nmm = 0.0f;
    s->fb_step = 0;
    s->phase = ONBOARD_TRACK;
    s->hold_ticks = 0;
}

void onboard_setpoint(onboard_state *s, float alpha_nmm) {
    if (!isfinite(alpha_nmm)) return;
    s->alpha_host_nmm = alpha_nmm;
    if (s->phase != ONBOARD_OFF) {
        s->phase = ONBOARD_TRACK;
        s->hold_ticks = 0;
    }
}

void onboard_link_silent(onboard_state *s) {
    if (s->phase == ONBOARD_TRACK) {
        s->phase = ONBOARD_HOLD;
        s->hold_ticks = 0;
    }
}

/* sum over the set bits j of mask of row[j] * v[j] (j < n), then of tail[j - n] * w[j - n] */
static float masked_dot(uint16_t mask, const float *row, const float *v, uint8_t n,
                        const float *row_w, const float *w, uint8_t nw) {
    float acc = 0.0f;
    for (uint8_t j = 0; j < n; j++, mask >>= 1) {
        if (mask & 1u) acc += row[j] * v[j];
    }
    for (uint8_t j = 0; j < nw; j++, mask >>= 1) {
        if (mask & 1u) acc += row_w[j] * w[j];
    }
    return acc;
}

float onboard_imc_step(const onboard_design *d, float *z, float y, float alpha, float u_limit,
                       float *xi_hat) {
    uint8_t nz = d->nz;
    const float *b = d->blk;
    if (!isfinite(y) || !isfinite(alpha) || nz == 0) {
        /* as _imc_core: hold z, no torque, no estimate */
        *xi_hat = 0.0f;
        return 0.0f;
    }
    float w[3] = {y, alpha, 0.0f};
    /* outputs first: v_cmd has no feed-through from v_a (its column of Dd is skipped) */
    float xi = masked_dot(d->mask_cd[0], &b[O_CD(nz)], z, nz, &b[O_DD(nz)], w, 2);
    float v_cmd = masked_dot(d->mask_cd[1], &b[O_CD(nz) + nz], z, nz, &b[O_DD(nz) + 3], w, 2);
    float fx = b[O_F(nz)] * (b[O_CI(nz)] * y);
    float u = fx + v_cmd;
    if (u > u_limit) {
        u = u_limit;
    } else if (u < -u_limit) {
        u = -u_limit;
    }
    w[2] = u - fx; /* the v the actuator really gets */
    float z_next[ONBOARD_NZ_MAX];
    for (uint8_t i = 0; i < nz; i++) {
        z_next[i] = masked_dot(d->mask_ab[i], &b[(uint16_t)i * nz], z, nz, &b[O_BD(nz) + 3u * i],
                               w, 3);
    }
    memcpy(z, z_next, (size_t)nz * sizeof(float));
    *xi_hat = xi;
    return u;
}

void onboard_bumpless(const onboard_design *d, float *z, float y, float xi_hat, float u,
                      float alpha) {
    uint8_t nz = d->nz;
    const float *b = d->blk;
    const float *P = &b[O_P(nz)];
    const float *T = &b[O_T(nz)];
    float v_target = u - b[O_F(nz)] * (b[O_CI(nz)] * y);
    float in[4] = {xi_hat, v_target, y, alpha};
    float w[3] = {y, 0.0f, 0.0f};
    for (uint8_t k = 0; k < 2; k++) {
        float acc = 0.0f;
        for (uint8_t j = 0; j < 4; j++) acc += P[4u * k + j] * in[j];
        w[1 + k] = acc;
    }
    for (uint8_t i = 0; i < nz; i++) {
        z[i] = T[3u * i] * w[0] + T[3u * i + 1] * w[1] + T[3u * i + 2] * w[2];
    }
}

uint8_t onboard_feedback(const onboard_design *d, uint8_t step, float xi_hat, uint8_t max_step) {
    float level = isfinite(xi_hat) ? fabsf(xi_hat) * d->inv_full_scale : 0.0f;
    if (level > 1.0f) level = 1.0f;
    uint8_t n = d->n_steps;
    float h = tail(d, TAIL_HYST);
    uint8_t k = step;
    while (k < n && level > ((float)k + 0.5f) * d->inv_n_steps + h) k++;
    while (k > 0 && level < ((float)k - 0.5f) * d->inv_n_steps - h) k--;
    return k > max_step ? max_step : k;
}

/* The set point this tick after the link-loss hold and ramp. */
static float onboard_alpha(onboard_state *s, float dt_s) {
    const onboard_design *d = &s->live;
    float release = tail(d, TAIL_RELEASE);
    switch (s->phase) {
    case ONBOARD_HOLD:
        s->hold_ticks++;
        if ((float)s->hold_ticks * dt_s >= tail(d, TAIL_HOLD)) s->phase = ONBOARD_RAMP;
        return s->alpha_host_nmm;
    case ONBOARD_RAMP: {
        float step = tail(d, TAIL_RAMP) * dt_s;
        float a = s->alpha_nmm;
        if (release > a + step) {
            a += step;
        } else if (release < a - step) {
            a -= step;
        } else {
            a = release;
            s->phase = ONBOARD_OFF;
        }
        return a;
    }
    case ONBOARD_OFF:
        return release;
    default:
        return s->alpha_host_nmm;
    }
}

float onboard_step(onboard_state *s, float y_rad, float u_limit_nmm, float dt_s,
                   uint8_t feedback_levels) {
    if (s->swap_pending) {
        /* a tick boundary: swap the checked design in, continuing xi_hat and the torque */
        s->swap_pending = 0;
        uint8_t had_design = s->live.nz != 0;
        memcpy(&s->live, &s->staged, sizeof s->live);
        if (!had_design) s->u_nmm = 0.0f;
        if (!s->restart_pending) s->restart_pending = 1;
    }
    if (s->live.nz == 0 || !isfinite(y_rad)) {
        s->u_nmm = 0.0f;
        return 0.0f;
    }
    float alpha = onboard_alpha(s, dt_s);
    if (s->restart_pending == 2 && y_rad == 0.0f) {
        s->restart_pending = 0;
        memset(s->z, 0, sizeof s->z);
    } else if (s->restart_pending) {
        s->restart_pending = 0;
        onboard_bumpless(&s->live, s->z, y_rad, s->xi_hat_nmm, s->u_nmm, alpha);
    }
    float xi;
    float u = onboard_imc_step(&s->live, s->z, y_rad, alpha, u_limit_nmm, &xi);
    s->xi_hat_nmm = xi;
    s->u_nmm = u;
    s->alpha_nmm = alpha;
    s->fb_step = onboard_feedback(&s->live, s->fb_step, xi,
                                  (uint8_t)(feedback_levels ? feedback_levels - 1u : 0u));
    return u;
}
