/* The onboard Fig. 2 force controller in fixed point (see onboard.h and
 * docs/serial-protocol.md, "Onboard mode"). */
/* The controller step is the hot path of the onboard tick: -O2 here (inlined rows, no
 * register spills to the stack), -Os elsewhere. */
#pragma GCC optimize("O2")

#include "onboard.h"

#include <math.h>
#include <string.h>

#include "protocol.h"

/* Offsets of the parts of a block of size nz. */
#define O_S 1u
#define O_P(nz) (O_S + ((nz) + 3u) * ((nz) + 3u))
#define O_T(nz) (O_P(nz) + 8u)
#define O_SHIFT(nz) (O_T(nz) + 3u * (nz))
#define O_TAIL(nz) (O_SHIFT(nz) + ONBOARD_ROWS(nz))

/* Rows of the compiled program. */
#define R_XI 0u
#define R_VCMD 1u
#define R_FX 2u
#define R_DZ 3u
#define R_P(nz) (3u + (nz))
#define R_T(nz) (5u + (nz))

enum { TAIL_FULL_SCALE = 0, TAIL_N_STEPS, TAIL_HYST, TAIL_RELEASE, TAIL_RAMP, TAIL_HOLD, TAIL_TICKS };

#define SHIFT_MIN (-31)
#define SHIFT_MAX 15

void onboard_init(onboard_state *s, uint32_t tick_us, float rad_per_count) {
    memset(s, 0, sizeof *s);
    s->tick_us = tick_us ? tick_us : 1000u;
    s->rad_per_count = rad_per_count;
}

bool onboard_stage(onboard_state *s, uint8_t off, const uint8_t *bytes, uint8_t n) {
    if ((uint16_t)off + n > ONBOARD_BLOCK_MAX) return false;
    memcpy(&s->staged.blk[off], bytes, (size_t)n * sizeof(float));
    return true;
}

/* k == m 2^-e exactly with |m| <= 32767 and 0 <= e <= 15 (k != 0)? */
static bool decompose(float k, int16_t *m, uint8_t *e) {
    uint32_t bits;
    memcpy(&bits, &k, sizeof bits);
    int16_t ex = (int16_t)((bits >> 23) & 0xFFu);
    if (ex == 0 || ex == 0xFF) return false; /* zero is skipped by the caller; no subnormals */
    uint32_t mant = (bits & 0x7FFFFFUL) | 0x800000UL;
    int16_t p = (int16_t)(ex - 150); /* |k| = mant 2^p */
    while (!(mant & 1u)) {
        mant >>= 1;
        p++;
    }
    if (p >= 0) {
        if (p > 15 || (mant << p) > 32767UL) return false;
        mant <<= p;
        p = 0;
    } else if (p < -15 || mant > 32767UL) {
        return false;
    }
    *m = (int16_t)((bits & 0x80000000UL) ? -(int16_t)mant : (int16_t)mant);
    *e = (uint8_t)(-p);
    return true;
}

static bool integral_in(float v, float lo, float hi) {
    return v >= lo && v <= hi && v == (float)(int16_t)v;
}

/* Append the nonzero entries of row[0..n) to the program; false if one is not exact. */
static bool compile_row(onboard_design *d, uint16_t *at, uint8_t r, const float *row, uint8_t n) {
    uint8_t count = 0;
    for (uint8_t j = 0; j < n; j++) {
        if (row[j] == 0.0f) continue;
        int16_t m;
        uint8_t e;
        if (!decompose(row[j], &m, &e)) return false;
        if (!d) continue; /* checking only */
        d->m[*at] = m;
        d->op[*at] = (uint8_t)((e << 4) | j);
        (*at)++;
        count++;
    }
    if (d) d->n_ops[r] = count;
    return true;
}

static bool compile_all(onboard_design *d, const float *k, uint8_t nz) {
    uint16_t at = 0;
    uint8_t ns = (uint8_t)(nz + 3u);
    for (uint8_t r = 0; r < ns; r++) {
        if (!compile_row(d, &at, r, &k[O_S + (uint16_t)r * ns], ns)) return false;
    }
    for (uint8_t r = 0; r < 2; r++) {
        if (!compile_row(d, &at, (uint8_t)(R_P(nz) + r), &k[O_P(nz) + 4u * r], 4)) return false;
    }
    for (uint8_t r = 0; r < nz; r++) {
        if (!compile_row(d, &at, (uint8_t)(R_T(nz) + r), &k[O_T(nz) + 3u * r], 3)) return false;
    }
    return true;
}

bool onboard_commit(onboard_state *s, uint8_t nz, uint16_t crc) {
    if (nz < 1 || nz > ONBOARD_NZ_MAX) return false;
    const float *k = s->staged.blk;
    uint16_t n = ONBOARD_BLOCK_FLOATS(nz);
    if (proto_crc16((const uint8_t *)k, (size_t)n * sizeof(float), 0xFFFFu) != crc) return false;
    for (uint16_t i = 0; i < n; i++) {
        if (!isfinite(k[i])) return false;
    }
    const float *t = &k[O_TAIL(nz)];
    float steps = t[TAIL_N_STEPS], ticks = t[TAIL_TICKS];
    if (!(k[0] > 0.0f) || !(t[TAIL_FULL_SCALE] > 0.0f && t[TAIL_FULL_SCALE] < 4000.0f) ||
        !integral_in(steps, 1.0f, 100.0f) || !(t[TAIL_HYST] >= 0.0f && t[TAIL_HYST] < 1.0f) ||
        !(fabsf(t[TAIL_RELEASE]) <= 1e4f) || !(t[TAIL_RAMP] > 0.0f && t[TAIL_RAMP] < 1e6f) ||
        !(t[TAIL_HOLD] >= 0.0f && t[TAIL_HOLD] < 1e5f) || !integral_in(ticks, 1.0f, 10.0f)) {
        return false;
    }
    for (uint8_t r = 0; r < ONBOARD_ROWS(nz); r++) {
        if (!integral_in(k[O_SHIFT(nz) + r], (float)SHIFT_MIN, (float)SHIFT_MAX)) return false;
    }
    /* Every coefficient checked first (a pass that writes nothing), so a refused block leaves
     * the running design untouched; then compiled into it. */
    if (!compile_all(NULL, k, nz)) return false;
    uint8_t had_design = s->live.nz != 0;
    onboard_design *dp = &s->live;
    (void)compile_all(dp, k, nz);
    for (uint8_t r = 0; r < ONBOARD_ROWS(nz); r++) dp->shift[r] = (int8_t)k[O_SHIFT(nz) + r];
    float period_s = (float)s->tick_us * 1e-6f * ticks;
    dp->y_per_count = k[0] * s->rad_per_count;
    dp->n_steps = (uint8_t)steps;
    dp->fb_full_scale = lroundf(t[TAIL_FULL_SCALE] * 1000.0f);
    dp->fb_half_step_q8 = lroundf(t[TAIL_FULL_SCALE] * 1000.0f * 256.0f / (2.0f * steps));
    dp->fb_hyst = lroundf(t[TAIL_HYST] * t[TAIL_FULL_SCALE] * 1000.0f);
    dp->release_mnmm = lroundf(t[TAIL_RELEASE] * 1000.0f);
    dp->ramp_mnmm_per_step = lroundf(t[TAIL_RAMP] * period_s * 1000.0f);
    if (dp->ramp_mnmm_per_step < 1) dp->ramp_mnmm_per_step = 1;
    dp->hold_steps = (uint32_t)ceilf(t[TAIL_HOLD] / period_s - 1e-3f);
    dp->ticks_per_step = (uint8_t)ticks;
    dp->fb_k = 0xFFu; /* thresholds not cached yet */
    dp->nz = nz;
    /* Between two ticks of the main loop: the next step restarts from the running estimate
     * and torque with the new design. */
    s->stepped = 0; /* the new design steps at the next tick */
    if (!had_design) s->u_mnmm = 0;
    if (!s->restart_pending) s->restart_pending = 1;
    return true;
}

void onboard_restart(onboard_state *s) {
    s->stepped = 0;
    s->restart_pending = 1;
    s->u_mnmm = 0;
}

void onboard_start(onboard_state *s) {
    s->stepped = 0;
    s->restart_pending = 2;
    s->u_mnmm = 0;
    s->xi_mnmm = 0;
    s->xi_hat_nmm = 0.0f;
    s->fb_step = 0;
    s->phase = ONBOARD_TRACK;
    s->hold_steps = 0;
}

static int32_t clamp32(int32_t v, int32_t lim) { return v > lim ? lim : v < -lim ? -lim : v; }

void onboard_setpoint(onboard_state *s, float alpha_nmm) {
    if (!isfinite(alpha_nmm)) return;
    float a = alpha_nmm * 1000.0f;
    const float lim = (float)ONBOARD_ALPHA_MAX;
    s->alpha_host_mnmm = lroundf(a > lim ? lim : a < -lim ? -lim : a);
    s->alpha_host_nmm = (float)s->alpha_host_mnmm == a ? alpha_nmm : (float)s->alpha_host_mnmm / 1000.0f;
    if (s->phase != ONBOARD_OFF) {
        s->phase = ONBOARD_TRACK;
        s->hold_steps = 0;
    }
}

void onboard_link_silent(onboard_state *s) {
    if (s->phase == ONBOARD_TRACK) {
        s->phase = ONBOARD_HOLD;
        s->hold_steps = 0;
    }
}

/* a + b, saturated at +-INT32_MAX (never wraps). */
static inline __attribute__((always_inline)) int32_t sat_add(int32_t a, int32_t b) {
    int32_t r;
    if (__builtin_add_overflow(a, b, &r)) r = a < 0 ? -INT32_MAX : INT32_MAX;
    return r;
}

#if defined(__AVR_HAVE_MUL__)
/* 16 x 16 -> 32 on the AVR's hardware multiplier (Atmel AVR201's muls16x16_32 and its
 * unsigned x signed variant): avr-gcc -Os calls the 32 x 32 __mulsi3 for these instead. */
static inline __attribute__((always_inline)) int32_t mul_ss(int16_t a, int16_t b) {
    int32_t r;
    uint8_t zero;
    __asm__("clr   %[z]\n\t"
            "muls  %B[a], %B[b]\n\t"
            "movw  %C[r], r0\n\t"
            "mul   %A[a], %A[b]\n\t"
            "movw  %A[r], r0\n\t"
            "mulsu %B[a], %A[b]\n\t"
            "sbc   %D[r], %[z]\n\t"
            "add   %B[r], r0\n\t"
            "adc   %C[r], r1\n\t"
            "adc   %D[r], %[z]\n\t"
            "mulsu %B[b], %A[a]\n\t"
            "sbc   %D[r], %[z]\n\t"
            "add   %B[r], r0\n\t"
            "adc   %C[r], r1\n\t"
            "adc   %D[r], %[z]\n\t"
            "clr   __zero_reg__"
            : [r] "=&r"(r), [z] "=&r"(zero)
            : [a] "a"(a), [b] "a"(b));
    return r;
}

static inline __attribute__((always_inline)) int32_t mul_us(uint16_t a, int16_t b) {
    int32_t r;
    uint8_t zero;
    __asm__("clr   %[z]\n\t"
            "mulsu %B[b], %B[a]\n\t"
            "movw  %C[r], r0\n\t"
            "mul   %A[a], %A[b]\n\t"
            "movw  %A[r], r0\n\t"
            "mul   %B[a], %A[b]\n\t"
            "add   %B[r], r0\n\t"
            "adc   %C[r], r1\n\t"
            "adc   %D[r], %[z]\n\t"
            "mulsu %B[b], %A[a]\n\t"
            "sbc   %D[r], %[z]\n\t"
            "add   %B[r], r0\n\t"
            "adc   %C[r], r1\n\t"
            "adc   %D[r], %[z]\n\t"
            "clr   __zero_reg__"
            : [r] "=&r"(r), [z] "=&r"(zero)
            : [a] "a"(a), [b] "a"(b));
    return r;
}
#else
static inline int32_t mul_ss(int16_t a, int16_t b) { return (int32_t)a * b; }
static inline int32_t mul_us(uint16_t a, int16_t b) { return (int32_t)a * b; }
#endif

/* floor(a m / 2^16), exact, from two 16 x 16 -> 32 multiplies: a m = ah m 2^16 + al m. */
static inline __attribute__((always_inline)) int32_t mul_hi(int32_t a, int16_t m) {
    return mul_ss((int16_t)(a >> 16), m) + (mul_us((uint16_t)a, m) >> 16);
}

/* One row: sum_j floor(v[idx_j] m_j / 2^(16 + e_j)), then the row's shift (saturating). */
static int32_t row_eval(const onboard_design *d, uint16_t *at, uint8_t r, const int32_t *v) {
    const int16_t *m = &d->m[*at];
    const uint8_t *op = &d->op[*at];
    uint8_t n = d->n_ops[r];
    *at = (uint16_t)(*at + n);
    int32_t acc = 0;
    for (uint8_t j = 0; j < n; j++) {
        uint8_t o = op[j];
        int32_t t = mul_hi(v[o & 0x0Fu], m[j]);
        uint8_t e = (uint8_t)(o >> 4);
        if (e >= 8) { /* a byte at once, then the rest (avr-gcc shifts bit by bit) */
            t >>= 8;
            e = (uint8_t)(e - 8u);
        }
        acc = sat_add(acc, t >> e); /* a state at its bound saturates, never wraps */
    }
    int8_t sh = d->shift[r];
    if (sh > 0) {
        int32_t lim = INT32_MAX >> sh;
        acc = acc > lim ? INT32_MAX : acc < -lim ? -INT32_MAX : (int32_t)((uint32_t)acc << sh);
    } else if (sh < 0) {
        acc >>= (uint8_t)(-sh);
    }
    return acc;
}

int32_t onboard_imc_step(const onboard_design *d, int32_t *z, int32_t y, int32_t alpha,
                         int32_t u_limit, int32_t *xi) {
    uint8_t nz = d->nz;
    if (nz == 0) {
        *xi = 0;
        return 0;
    }
    int32_t v[ONBOARD_NZ_MAX + 3u];
    memcpy(v, z, (size_t)nz * sizeof(int32_t));
    v[nz] = y;
    v[nz + 1] = alpha;
    v[nz + 2] = 0; /* v_cmd has no feed-through from v_a (its column is zero) */
    uint16_t at = 0;
    int32_t x = row_eval(d, &at, R_XI, v);
    int32_t v_cmd = row_eval(d, &at, R_VCMD, v);
    int32_t fx = row_eval(d, &at, R_FX, v);
    /* Saturating sums, then the clamp: the torque never leaves the limit, whatever the state. */
    int32_t u = clamp32(sat_add(fx, v_cmd), u_limit);
    v[nz + 2] = sat_add(u, fx == INT32_MIN ? INT32_MAX : -fx); /* the v the actuator gets */
    for (uint8_t i = 0; i < nz; i++) {
        int32_t dz = row_eval(d, &at, (uint8_t)(R_DZ + i), v);
        z[i] = clamp32(sat_add(z[i], dz), ONBOARD_Z_MAX);
    }
    *xi = x;
    return u;
}

void onboard_bumpless(const onboard_design *d, int32_t *z, int32_t y, int32_t xi, int32_t u,
                      int32_t alpha) {
    uint8_t nz = d->nz;
    int32_t v[ONBOARD_NZ_MAX + 3u];
    memset(v, 0, sizeof v);
    v[nz] = y;
    uint16_t at = 0;
    for (uint8_t r = 0; r < R_FX; r++) at = (uint16_t)(at + d->n_ops[r]);
    int32_t fx = row_eval(d, &at, R_FX, v);
    for (uint8_t r = R_DZ; r < R_P(nz); r++) at = (uint16_t)(at + d->n_ops[r]);
    int32_t in[4] = {clamp32(xi, ONBOARD_ALPHA_MAX), sat_add(clamp32(u, ONBOARD_U_MAX), -clamp32(fx, INT32_MAX)), y, alpha};
    int32_t w[3] = {y, 0, 0};
    w[1] = clamp32(row_eval(d, &at, (uint8_t)R_P(nz), in), ONBOARD_W_MAX);
    w[2] = clamp32(row_eval(d, &at, (uint8_t)(R_P(nz) + 1u), in), ONBOARD_W_MAX);
    for (uint8_t i = 0; i < nz; i++) {
        z[i] = clamp32(row_eval(d, &at, (uint8_t)(R_T(nz) + i), w), ONBOARD_Z_MAX);
    }
}

/* |xi_hat| thresholds (mN.mm) that move the step up from k and down from k:
 * ((k +- 1/2) / n +- h) full_scale. */
static void feedback_thresholds(onboard_design *d, uint8_t k) {
    int32_t h = d->fb_half_step_q8;
    d->fb_up = (int32_t)(((int32_t)(2u * k + 1u) * h) >> 8) + d->fb_hyst;
    d->fb_down = (int32_t)(((int32_t)(2 * (int16_t)k - 1) * h) >> 8) - d->fb_hyst;
    d->fb_k = k;
}

uint8_t onboard_feedback(onboard_design *d, uint8_t step, int32_t xi_mnmm, uint8_t max_step) {
    int32_t a = xi_mnmm < 0 ? -xi_mnmm : xi_mnmm;
    if (a > d->fb_full_scale || a < 0) a = d->fb_full_scale;
    uint8_t n = d->n_steps;
    uint8_t k = step;
    if (d->fb_k != k) feedback_thresholds(d, k);
    while (k < n && a > d->fb_up) feedback_thresholds(d, ++k);
    while (k > 0 && a < d->fb_down) feedback_thresholds(d, --k);
    return k > max_step ? max_step : k;
}

/* The set point this step after the link-loss hold and ramp. */
static int32_t onboard_alpha(onboard_state *s) {
    const onboard_design *d = &s->live;
    int32_t release = d->release_mnmm;
    switch (s->phase) {
    case ONBOARD_HOLD:
        if (++s->hold_steps >= d->hold_steps) s->phase = ONBOARD_RAMP;
        return s->alpha_host_mnmm;
    case ONBOARD_RAMP: {
        int32_t step = d->ramp_mnmm_per_step;
        int32_t a = s->alpha_mnmm;
        if (release - a > step) {
            a += step;
        } else if (a - release > step) {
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
        return s->alpha_host_mnmm;
    }
}

int32_t onboard_step(onboard_state *s, uint32_t now_us, int32_t counts, int32_t u_limit_mnmm,
                     uint8_t feedback_levels) {
    if (s->live.nz == 0) {
        s->u_mnmm = 0;
        return 0;
    }
    /* Due when the clock reaches the next step (half a tick early counts: ticks jitter). */
    uint32_t tick_us = s->tick_us;
    uint32_t period_us = tick_us * s->live.ticks_per_step;
    if (s->stepped && (int32_t)(now_us + tick_us / 2u - s->next_step_us) < 0) {
        return clamp32(s->u_mnmm, u_limit_mnmm); /* between steps: hold the torque */
    }
    s->next_step_us = s->stepped ? s->next_step_us + period_us : now_us + period_us;
    if ((int32_t)(now_us + tick_us / 2u - s->next_step_us) >= 0) {
        s->next_step_us = now_us + period_us; /* fell a whole period behind: resynchronise */
    }
    s->stepped = 1;
    float yf = (float)counts * s->live.y_per_count;
    const float ylim = (float)ONBOARD_V_MAX;
    s->saturated = !(yf < ylim && yf > -ylim);
    int32_t y = s->saturated ? (yf > 0.0f ? ONBOARD_V_MAX : -ONBOARD_V_MAX) : lroundf(yf);
    int32_t alpha = onboard_alpha(s);
    if (s->restart_pending == 2 && counts == 0) {
        s->restart_pending = 0;
        memset(s->z, 0, sizeof s->z);
    } else if (s->restart_pending) {
        s->restart_pending = 0;
        onboard_bumpless(&s->live, s->z, y, s->xi_mnmm, s->u_mnmm, alpha);
    }
    int32_t xi;
    int32_t u = onboard_imc_step(&s->live, s->z, y, alpha, u_limit_mnmm, &xi);
    for (uint8_t i = 0; i < s->live.nz; i++) {
        if (s->z[i] == ONBOARD_Z_MAX || s->z[i] == -ONBOARD_Z_MAX) s->saturated = 1;
    }
    if (xi != s->xi_mnmm || s->xi_hat_nmm == 0.0f) s->xi_hat_nmm = (float)xi * 0.001f;
    if (alpha == s->alpha_host_mnmm) {
        s->alpha_nmm = s->alpha_host_nmm; /* the host's own float, as sent */
    } else if (alpha != s->alpha_mnmm || s->alpha_nmm == 0.0f) {
        s->alpha_nmm = (float)alpha / 1000.0f; /* hold and ramp: exact at whole N.mm */
    }
    s->xi_mnmm = xi;
    s->u_mnmm = u;
    s->alpha_mnmm = alpha;
    s->fb_step = onboard_feedback(&s->live, s->fb_step, xi,
                                  (uint8_t)(feedback_levels ? feedback_levels - 1u : 0u));
    return u;
}
