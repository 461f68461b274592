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

enum { TAIL_FULL_SCALE = 0, TAIL_N_STEPS, TAIL_HYST, TAIL_RELEASE, TAIL_RAMP, TAIL_HOLD, TAIL_TICKS };

static float tail(const onboard_block *b, uint8_t nz, uint8_t i) { return b->blk[O_TAIL(nz) + i]; }

void onboard_init(onboard_state *s) { memset(s, 0, sizeof *s); }

bool onboard_stage(onboard_state *s, uint8_t off, const uint8_t *bytes, uint8_t n) {
    s->swap_pending = 0;
    if ((uint16_t)off + n > ONBOARD_BLOCK_MAX) return false;
    memcpy(&s->staged.blk[off], bytes, (size_t)n * sizeof(float));
    return true;
}

bool onboard_commit(onboard_state *s, uint8_t nz, uint16_t crc) {
    s->swap_pending = 0;
    if (nz < 1 || nz > ONBOARD_NZ_MAX) return false;
    onboard_block *d = &s->staged;
    uint16_t n = ONBOARD_BLOCK_FLOATS(nz);
    if (proto_crc16((const uint8_t *)d->blk, (size_t)n * sizeof(float), 0xFFFFu) != crc) {
        return false;
    }
    for (uint16_t i = 0; i < n; i++) {
        if (!isfinite(d->blk[i])) return false;
    }
    float steps = tail(d, nz, TAIL_N_STEPS), ticks = tail(d, nz, TAIL_TICKS);
    if (!(tail(d, nz, TAIL_FULL_SCALE) > 0.0f) || !(steps >= 1.0f && steps <= 100.0f) ||
        !(tail(d, nz, TAIL_HYST) >= 0.0f) || !(tail(d, nz, TAIL_RAMP) > 0.0f) ||
        !(tail(d, nz, TAIL_HOLD) >= 0.0f) || !(ticks >= 1.0f && ticks <= 10.0f) ||
        ticks != (float)(uint8_t)ticks) {
        return false;
    }
    d->nz = nz;
    s->swap_pending = 1;
    return true;
}

/* Append the nonzero entries of row[0..n) (operands first_op..) to the program. */
static uint8_t compile_row(onboard_design *d, uint8_t *at, const float *row, uint8_t n,
                           uint8_t first_op) {
    uint8_t count = 0;
    for (uint8_t j = 0; j < n; j++) {
        if (row[j] == 0.0f) continue;
        d->coef[*at] = row[j];
        d->op[*at] = (uint8_t)((first_op + j) | (row[j] == 1.0f ? 0x80u : 0u));
        (*at)++;
        count++;
    }
    return count;
}

/* The checked block b becomes the running design d (at a tick boundary). */
static void compile(onboard_design *d, const onboard_block *b) {
    uint8_t nz = b->nz;
    const float *k = b->blk;
    uint8_t at = 0;
    for (uint8_t r = 0; r < 2; r++) { /* xi_hat, v_cmd: Cd row, then Dd's y and alpha */
        d->n_ops[r] = (uint8_t)(compile_row(d, &at, &k[O_CD(nz) + (uint16_t)r * nz], nz, 0) +
                                compile_row(d, &at, &k[O_DD(nz) + 3u * r], 2, nz));
    }
    for (uint8_t i = 0; i < nz; i++) { /* z_i+: Ad row, then Bd's y, alpha, v_a */
        d->n_ops[2 + i] = (uint8_t)(compile_row(d, &at, &k[(uint16_t)i * nz], nz, 0) +
                                    compile_row(d, &at, &k[O_BD(nz) + 3u * i], 3, nz));
    }
    d->f = k[O_F(nz)];
    d->c_inv = k[O_CI(nz)];
    d->fc = d->f * d->c_inv;
    memcpy(d->T, &k[O_T(nz)], 3u * nz * sizeof(float));
    memcpy(d->P, &k[O_P(nz)], 8u * sizeof(float));
    d->full_scale = tail(b, nz, TAIL_FULL_SCALE);
    d->n_steps = (uint8_t)tail(b, nz, TAIL_N_STEPS);
    d->inv_n_steps = 1.0f / (float)d->n_steps;
    d->hysteresis = tail(b, nz, TAIL_HYST);
    d->release_nmm = tail(b, nz, TAIL_RELEASE);
    d->ramp_nmm_per_s = tail(b, nz, TAIL_RAMP);
    d->hold_s = tail(b, nz, TAIL_HOLD);
    d->ticks_per_step = (uint8_t)tail(b, nz, TAIL_TICKS);
    d->fb_k = 0xFFu; /* thresholds not cached yet */
    d->nz = nz;
}

void onboard_restart(onboard_state *s) {
    s->stepped = 0;
    s->restart_pending = 1;
    s->u_nmm = 0.0f;
}

void onboard_start(onboard_state *s) {
    s->stepped = 0;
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

/* One row of the program: sum of coef[j] * v[op[j]] over its n entries (n may be 0). */
static inline __attribute__((always_inline)) float row_sum(const float *coef, const uint8_t *op,
                                                           uint8_t n, const float *v) {
    float acc = 0.0f;
    for (uint8_t j = 0; j < n; j++) {
        uint8_t o = op[j];
        float term = (o & 0x80u) ? v[o & 0x7Fu] : coef[j] * v[o];
        acc = j ? acc + term : term; /* the first term needs no add */
    }
    return acc;
}

float onboard_imc_step(const onboard_design *d, float *z, float y, float alpha, float u_limit,
                       float *xi_hat) {
    uint8_t nz = d->nz;
    if (!isfinite(y) || !isfinite(alpha) || nz == 0) {
        /* as _imc_core: hold z, no torque, no estimate */
        *xi_hat = 0.0f;
        return 0.0f;
    }
    float v[ONBOARD_NZ_MAX + 3u];
    memcpy(v, z, (size_t)nz * sizeof(float));
    v[nz] = y;
    v[nz + 1] = alpha;
    const float *coef = d->coef;
    const uint8_t *op = d->op;
    /* outputs first: v_cmd has no feed-through from v_a (its column of Dd is skipped) */
    uint8_t n = d->n_ops[0];
    float xi = row_sum(coef, op, n, v);
    coef += n;
    op += n;
    n = d->n_ops[1];
    float v_cmd = row_sum(coef, op, n, v);
    coef += n;
    op += n;
    float fx = d->fc * y;
    float u = fx + v_cmd;
    if (u > u_limit) {
        u = u_limit;
    } else if (u < -u_limit) {
        u = -u_limit;
    }
    v[nz + 2] = u - fx; /* the v the actuator really gets */
    for (uint8_t i = 0; i < nz; i++) {
        n = d->n_ops[2 + i];
        z[i] = row_sum(coef, op, n, v);
        coef += n;
        op += n;
    }
    *xi_hat = xi;
    return u;
}

void onboard_bumpless(const onboard_design *d, float *z, float y, float xi_hat, float u,
                      float alpha) {
    const float *P = d->P;
    const float *T = d->T;
    float v_target = u - d->f * (d->c_inv * y);
    float in[4] = {xi_hat, v_target, y, alpha};
    float w[3] = {y, 0.0f, 0.0f};
    for (uint8_t k = 0; k < 2; k++) {
        float acc = 0.0f;
        for (uint8_t j = 0; j < 4; j++) acc += P[4u * k + j] * in[j];
        w[1 + k] = acc;
    }
    for (uint8_t i = 0; i < d->nz; i++) {
        z[i] = T[3u * i] * w[0] + T[3u * i + 1] * w[1] + T[3u * i + 2] * w[2];
    }
}

/* |xi_hat| thresholds (N.mm) that move the step up from k and down from k. */
static void feedback_thresholds(onboard_design *d, uint8_t k) {
    float fk = (float)k;
    d->fb_up = ((fk + 0.5f) * d->inv_n_steps + d->hysteresis) * d->full_scale;
    d->fb_down = ((fk - 0.5f) * d->inv_n_steps - d->hysteresis) * d->full_scale;
    d->fb_k = k;
}

uint8_t onboard_feedback(onboard_design *d, uint8_t step, float xi_hat, uint8_t max_step) {
    /* level = min(|xi_hat| / full_scale, 1) against (k +- 1/2)/n +- h, in N.mm */
    float a = isfinite(xi_hat) ? fabsf(xi_hat) : 0.0f;
    if (a > d->full_scale) a = d->full_scale;
    uint8_t n = d->n_steps;
    uint8_t k = step;
    if (d->fb_k != k) feedback_thresholds(d, k);
    while (k < n && a > d->fb_up) feedback_thresholds(d, ++k);
    while (k > 0 && a < d->fb_down) feedback_thresholds(d, --k);
    return k > max_step ? max_step : k;
}

/* The set point this tick after the link-loss hold and ramp. */
static float onboard_alpha(onboard_state *s, float dt_s) {
    const onboard_design *d = &s->live;
    float release = d->release_nmm;
    switch (s->phase) {
    case ONBOARD_HOLD:
        s->hold_ticks++;
        if ((float)s->hold_ticks * dt_s >= d->hold_s) s->phase = ONBOARD_RAMP;
        return s->alpha_host_nmm;
    case ONBOARD_RAMP: {
        float step = d->ramp_nmm_per_s * dt_s;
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

float onboard_step(onboard_state *s, uint32_t now_us, float y_rad, float u_limit_nmm,
                   float dt_s, uint8_t feedback_levels) {
    if (s->swap_pending) {
        /* a tick boundary: swap the checked design in, continuing xi_hat and the torque */
        s->swap_pending = 0;
        uint8_t had_design = s->live.nz != 0;
        compile(&s->live, &s->staged);
        s->stepped = 0; /* the new design steps at this tick */
        if (!had_design) s->u_nmm = 0.0f;
        if (!s->restart_pending) s->restart_pending = 1;
    }
    if (s->live.nz == 0 || !isfinite(y_rad)) {
        s->u_nmm = 0.0f;
        return 0.0f;
    }
    /* Due when the clock reaches the next step (half a tick early counts: ticks jitter). */
    if (!s->tick_us) s->tick_us = (uint32_t)(dt_s * 1e6f + 0.5f);
    uint32_t tick_us = s->tick_us;
    uint32_t period_us = tick_us * s->live.ticks_per_step;
    if (s->stepped && (int32_t)(now_us + tick_us / 2u - s->next_step_us) < 0) {
        /* between controller steps: hold the torque (within this tick's limit) */
        float u = s->u_nmm;
        return u > u_limit_nmm ? u_limit_nmm : u < -u_limit_nmm ? -u_limit_nmm : u;
    }
    s->next_step_us = s->stepped ? s->next_step_us + period_us : now_us + period_us;
    if ((int32_t)(now_us + tick_us / 2u - s->next_step_us) >= 0) {
        s->next_step_us = now_us + period_us; /* fell a whole period behind: resynchronise */
    }
    s->stepped = 1;
    dt_s = (float)period_us * 1e-6f;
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
