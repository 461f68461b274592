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

/* Append the nonzero entries of row[0..n) to the program, largest exponent first (equal
 * exponents by operand), each with the shift of the running sum before it is added; the
 * row's final shift is its shift minus its last exponent. False if an entry is not exact. */
static bool compile_row(onboard_design *d, uint16_t *at, uint8_t r, const float *row, uint8_t n,
                        int8_t shift) {
    int16_t m[ONBOARD_NZ_MAX + 3u];
    uint8_t e[ONBOARD_NZ_MAX + 3u], j_of[ONBOARD_NZ_MAX + 3u];
    uint8_t count = 0;
    for (uint8_t j = 0; j < n; j++) {
        if (row[j] == 0.0f) continue;
        int16_t mj;
        uint8_t ej;
        if (!decompose(row[j], &mj, &ej)) return false;
        /* insertion by (falling exponent, rising operand) */
        uint8_t k = count++;
        while (k > 0 && e[k - 1] < ej) {
            m[k] = m[k - 1];
            e[k] = e[k - 1];
            j_of[k] = j_of[k - 1];
            k--;
        }
        m[k] = mj;
        e[k] = ej;
        j_of[k] = j;
    }
    if (!d) return true; /* checking only */
    for (uint8_t k = 0; k < count; k++) {
        onboard_op *o = &d->op[*at + k];
        o->m = m[k];
        o->dj = (uint8_t)(((k ? e[k - 1] - e[k] : 0) << 4) | j_of[k]);
    }
    *at = (uint16_t)(*at + count);
    d->row[r].n = count;
    d->row[r].post = (int8_t)(shift - (count ? e[count - 1] : 0));
    return true;
}

static bool compile_all(onboard_design *d, const float *k, uint8_t nz) {
    uint16_t at = 0;
    uint8_t ns = (uint8_t)(nz + 3u);
    const float *sh = &k[O_SHIFT(nz)];
    for (uint8_t r = 0; r < ns; r++) {
        if (!compile_row(d, &at, r, &k[O_S + (uint16_t)r * ns], ns, (int8_t)sh[r])) return false;
        if (d && r == R_FX) d->dz_at = (uint8_t)at;
    }
    for (uint8_t r = 0; r < 2; r++) {
        uint8_t rr = (uint8_t)(R_P(nz) + r);
        if (!compile_row(d, &at, rr, &k[O_P(nz) + 4u * r], 4, (int8_t)sh[rr])) return false;
    }
    for (uint8_t r = 0; r < nz; r++) {
        uint8_t rr = (uint8_t)(R_T(nz) + r);
        if (!compile_row(d, &at, rr, &k[O_T(nz) + 3u * r], 3, (int8_t)sh[rr])) return false;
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
    float period_s = (float)s->tick_us * 1e-6f * ticks;
    dp->y_per_count = k[0] * s->rad_per_count;
    /* y = counts * y_per_count in integers when it fits (2^16 y_per_count < 2^31) */
    float yq = dp->y_per_count * 65536.0f;
    dp->y_q16 = (yq >= 1.0f && yq < 2147483520.0f) ? lroundf(yq) : 0;
    dp->y_counts_max = dp->y_q16 ? (int32_t)((float)ONBOARD_V_MAX / dp->y_per_count) : 0;
    dp->n_steps = (uint8_t)steps;
    dp->fb_full_scale = lroundf(t[TAIL_FULL_SCALE] * 1000.0f);
    dp->fb_half_step_q8 = lroundf(t[TAIL_FULL_SCALE] * 1000.0f * 256.0f / (2.0f * steps));
    dp->fb_hyst = lroundf(t[TAIL_HYST] * t[TAIL_FULL_SCALE] * 1000.0f);
    dp->release_mnmm = lroundf(t[TAIL_RELEASE] * 1000.0f);
    dp->ramp_mnmm_per_step = lroundf(t[TAIL_RAMP] * period_s * 1000.0f);
    if (dp->ramp_mnmm_per_step < 1) dp->ramp_mnmm_per_step = 1;
    dp->hold_steps = (uint32_t)ceilf(t[TAIL_HOLD] / period_s - 1e-3f);
    dp->ticks_per_step = (uint8_t)ticks;
    dp->period_us = s->tick_us * (uint32_t)dp->ticks_per_step;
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

/* round(a q / 2^16) (halves up) for q > 0 when the result fits in int32: the partial products
 * summed mod 2^32 (the true value fits, so the wrap-arounds cancel). The same as
 * ((int64_t)a * q + 2^15) >> 16, without the 64-bit multiply and shift (~270 cycles). With a
 * = ah 2^16 + al and q = qh 2^16 + ql (ah read unsigned, then q 2^16 taken off for a < 0):
 *   ah qh 2^16 + ah ql + al qh + floor((al ql + 2^15) / 2^16). */
#if defined(__AVR_HAVE_MUL__)
/* On the AVR's multiplier: 15 8 x 8 products, ~75 cycles (avr-gcc's C for the same sum
 * called __umulhisi3 and spilled its temporaries: ~260). */
static inline __attribute__((always_inline)) int32_t mul_q16(int32_t a, int32_t q) {
    int32_t r;
    uint8_t z, t;
    __asm__("clr  %[z]\n\t"
            "clr  %C[r]\n\t"
            "clr  %D[r]\n\t"
            /* al ql: byte 1 in t, bytes 2, 3 in r.A, r.B (byte 0 never carries) */
            "mul  %A[a], %A[q]\n\t"
            "mov  %[t], r1\n\t"
            "mul  %B[a], %B[q]\n\t"
            "movw %A[r], r0\n\t"
            "mul  %A[a], %B[q]\n\t"
            "add  %[t], r0\n\t"
            "adc  %A[r], r1\n\t"
            "adc  %B[r], %[z]\n\t"
            "mul  %B[a], %A[q]\n\t"
            "add  %[t], r0\n\t"
            "adc  %A[r], r1\n\t"
            "adc  %B[r], %[z]\n\t"
            /* + 2^15: the carry out of byte 1 is t's bit 7 after the sum */
            "lsl  %[t]\n\t"
            "adc  %A[r], %[z]\n\t"
            "adc  %B[r], %[z]\n\t"
            "adc  %C[r], %[z]\n\t"
            /* + ah ql */
            "mul  %C[a], %A[q]\n\t"
            "add  %A[r], r0\n\t"
            "adc  %B[r], r1\n\t"
            "adc  %C[r], %[z]\n\t"
            "adc  %D[r], %[z]\n\t"
            "mul  %C[a], %B[q]\n\t"
            "add  %B[r], r0\n\t"
            "adc  %C[r], r1\n\t"
            "adc  %D[r], %[z]\n\t"
            "mul  %D[a], %A[q]\n\t"
            "add  %B[r], r0\n\t"
            "adc  %C[r], r1\n\t"
            "adc  %D[r], %[z]\n\t"
            "mul  %D[a], %B[q]\n\t"
            "add  %C[r], r0\n\t"
            "adc  %D[r], r1\n\t"
            /* + al qh */
            "mul  %A[a], %C[q]\n\t"
            "add  %A[r], r0\n\t"
            "adc  %B[r], r1\n\t"
            "adc  %C[r], %[z]\n\t"
            "adc  %D[r], %[z]\n\t"
            "mul  %A[a], %D[q]\n\t"
            "add  %B[r], r0\n\t"
            "adc  %C[r], r1\n\t"
            "adc  %D[r], %[z]\n\t"
            "mul  %B[a], %C[q]\n\t"
            "add  %B[r], r0\n\t"
            "adc  %C[r], r1\n\t"
            "adc  %D[r], %[z]\n\t"
            "mul  %B[a], %D[q]\n\t"
            "add  %C[r], r0\n\t"
            "adc  %D[r], r1\n\t"
            /* + ah qh 2^16, mod 2^32 */
            "mul  %C[a], %C[q]\n\t"
            "add  %C[r], r0\n\t"
            "adc  %D[r], r1\n\t"
            "mul  %C[a], %D[q]\n\t"
            "add  %D[r], r0\n\t"
            "mul  %D[a], %C[q]\n\t"
            "add  %D[r], r0\n\t"
            /* a < 0: ah was read as ah + 2^16, take q 2^16 off */
            "sbrs %D[a], 7\n\t"
            "rjmp 1f\n\t"
            "sub  %C[r], %A[q]\n\t"
            "sbc  %D[r], %B[q]\n"
            "1:\n\t"
            "clr  __zero_reg__"
            : [r] "=&r"(r), [z] "=&r"(z), [t] "=&r"(t)
            : [a] "r"(a), [q] "r"(q));
    return r;
}
#else
static int32_t mul_q16(int32_t a, int32_t q) {
    uint16_t ah = (uint16_t)((uint32_t)a >> 16), qh = (uint16_t)((uint32_t)q >> 16);
    uint16_t al = (uint16_t)a, ql = (uint16_t)q;
    uint32_t r = (uint32_t)(uint16_t)((uint32_t)ah * qh) << 16;
    r += (uint32_t)ah * ql;
    r += (uint32_t)al * qh;
    r += ((uint32_t)al * ql + 0x8000UL) >> 16;
    if (a < 0) r -= (uint32_t)q << 16;
    return (int32_t)r;
}
#endif

/* Rows of a design, Horner-fashion over each row's terms by falling exponent e_1 >= e_2 >= ..:
 *   acc = 0; for each term k: acc = floor(acc / 2^(e_(k-1) - e_k)) + floor(v_j m_k / 2^16)
 * in 40 bits or more (a term is below 2^30 in magnitude and a row has at most nz + 3 of
 * them: no overflow), then shifted by the row's post: right (floor) then saturated at
 * +-INT32_MAX if post < 0, saturated then left (saturating) if post > 0. Each bit of shift is
 * done once per row, not once per term (the AVR shifts a 32-bit value one bit at a time).
 *
 * rows: out[i] = row r0 + i for i < n (their terms start at op[at]). */
#if defined(__AVR_HAVE_MUL__)
typedef struct {
    const onboard_op *op;
    const onboard_row *row;
    const int32_t *v;
    int32_t *out;
    uint8_t rows;
} rows_job;

typedef struct {
    const onboard_op *op; /* the design's first term */
    const onboard_row *row;
    int32_t *v;   /* z with y, alpha, v_a after the states */
    int32_t *out; /* ONBOARD_NZ_MAX + 3 results */
    uint8_t nz;
    int32_t u_limit;
    uint8_t clamped; /* out: a state was clamped at +-ONBOARD_Z_MAX */
} step_job;

/* The AVR's arithmetic in assembly (avr-gcc's ABI: the job in r24:r25; r2-r17, r28, r29
 * saved; r1 zero on return). One row loop (.Lrows, a local subroutine) and two entries:
 *   onboard_rows_avr: rows of a design (the bumpless restart's single rows);
 *   onboard_step_avr: the whole controller step (below), so the C around it is a few stores:
 *     the three output rows; u = clamp(fx + v_cmd, +-u_limit) and v_a = sat(u - fx), both
 *     from exact 40-bit sums; the nz state rows; z_i = clamp(z_i + dz_i, +-2^29), exact.
 * Per term of a row: the operand's 4 bytes, the running sum's shift, the exact 32 x 16
 * product's upper 32 bits from 8 hardware multiplies, a 40-bit add.
 *   a0..a4 r2..r6 (the sum), z r8 (zero), c r9 (byte 1 of the product), n r10, rows r11,
 *   out r12:r13, vbase r14:r15, m r16:r17, v r18..r21, t r22..r25, X v, Y rows, Z op;
 *   onboard_step_avr keeps nz in r7. */
void onboard_rows_avr(rows_job *job);
void onboard_step_avr(step_job *job);
__asm__(
    ".section .text.onboard_rows_avr,\"ax\",@progbits\n"
    ".global onboard_rows_avr\n"
    ".type onboard_rows_avr, @function\n"
    ".global onboard_step_avr\n"
    ".type onboard_step_avr, @function\n"
    ".Lpush:\n" /* save r2-r17, r28, r29 under the caller's return address */
    "  pop r0\n  pop r1\n"
    "  push r2\n  push r3\n  push r4\n  push r5\n  push r6\n  push r7\n  push r8\n"
    "  push r9\n  push r10\n  push r11\n  push r12\n  push r13\n  push r14\n  push r15\n"
    "  push r16\n  push r17\n  push r28\n  push r29\n"
    "  push r1\n  push r0\n"
    "  clr r8\n"
    "  ret\n"
    ".Lpop:\n" /* restore them from under the caller's return address; r1 zero */
    "  pop r27\n  pop r26\n"
    "  pop r29\n  pop r28\n  pop r17\n  pop r16\n  pop r15\n  pop r14\n  pop r13\n"
    "  pop r12\n  pop r11\n  pop r10\n  pop r9\n  pop r8\n  pop r7\n  pop r6\n  pop r5\n"
    "  pop r4\n  pop r3\n  pop r2\n"
    "  push r26\n  push r27\n"
    "  clr r1\n"
    "  ret\n"
    "onboard_rows_avr:\n"
    "  rcall .Lpush\n"
    "  movw r26, r24\n"
    "  ld r30, X+\n  ld r31, X+\n" /* Z = op */
    "  ld r28, X+\n  ld r29, X+\n" /* Y = the rows' (n, post) */
    "  ld r14, X+\n  ld r15, X+\n" /* vbase */
    "  ld r12, X+\n  ld r13, X+\n" /* out */
    "  ld r11, X\n"                /* rows */
    "  tst r11\n  breq 1f\n"
    "  rcall .Lrow\n"
    "1:\n"
    "  rcall .Lpop\n"
    "  ret\n"
    "onboard_step_avr:\n"
    "  rcall .Lpush\n"
    "  push r24\n  push r25\n" /* the job, for .clamped */
    "  movw r26, r24\n"
    "  ld r30, X+\n  ld r31, X+\n" /* Z = op: the output rows', then the state rows' terms */
    "  ld r28, X+\n  ld r29, X+\n" /* Y = rows */
    "  ld r14, X+\n  ld r15, X+\n" /* vbase = z: [z_0 .. z_nz-1, y, alpha, v_a (0)] */
    "  ld r12, X+\n  ld r13, X+\n" /* out: xi_hat, v_cmd, fx, then dz_0 .. */
    "  ld r7, X+\n"                /* nz */
    "  ld r18, X+\n  ld r19, X+\n  ld r20, X+\n  ld r21, X\n" /* u_limit (>= 0) */
    "  push r18\n  push r19\n  push r20\n  push r21\n"
    "  ldi r16, 3\n  mov r11, r16\n"
    "  rcall .Lrow\n" /* xi_hat, v_cmd, fx */
    "  pop r21\n  pop r20\n  pop r19\n  pop r18\n"
    "  movw r26, r12\n  sbiw r26, 8\n" /* X = &out[1] */
    "  ld r22, X+\n  ld r23, X+\n  ld r24, X+\n  ld r25, X+\n" /* v_cmd */
    "  ld r2, X+\n  ld r3, X+\n  ld r4, X+\n  ld r5, X+\n"     /* fx; X = &out[3] */
    /* s = v_cmd + fx in 40 bits (r22..r25, r9) */
    "  mov r9, r25\n  lsl r9\n  sbc r9, r9\n"
    "  mov r0, r5\n  lsl r0\n  sbc r0, r0\n"
    "  add r22, r2\n  adc r23, r3\n  adc r24, r4\n  adc r25, r5\n  adc r9, r0\n"
    /* u = s > L ? L : s < -L ? -L : s (L = u_limit in r18..r21) */
    "  mov r10, r18\n  sub r10, r22\n  mov r11, r19\n  sbc r11, r23\n"
    "  mov r16, r20\n  sbc r16, r24\n  mov r17, r21\n  sbc r17, r25\n"
    "  mov r6, r8\n  sbc r6, r9\n"
    "  brpl 1f\n"
    "  movw r22, r18\n  movw r24, r20\n  rjmp 2f\n"
    "1:\n"
    "  mov r10, r22\n  add r10, r18\n  mov r11, r23\n  adc r11, r19\n"
    "  mov r16, r24\n  adc r16, r20\n  mov r17, r25\n  adc r17, r21\n"
    "  mov r6, r9\n  adc r6, r8\n"
    "  brpl 2f\n"
    "  clr r22\n  clr r23\n  movw r24, r22\n"
    "  sub r22, r18\n  sbc r23, r19\n  sbc r24, r20\n  sbc r25, r21\n"
    "2:\n"
    "  sbiw r26, 8\n" /* u into out[1] (v_cmd is spent) */
    "  st X+, r22\n  st X+, r23\n  st X+, r24\n  st X+, r25\n"
    /* v_a = u - fx in 40 bits (r10, r11, r16, r17, r6), saturated at +-INT32_MAX */
    "  mov r0, r5\n  lsl r0\n  sbc r0, r0\n"
    "  movw r10, r22\n  movw r16, r24\n"
    "  mov r6, r25\n  lsl r6\n  sbc r6, r6\n"
    "  sub r10, r2\n  sbc r11, r3\n  sbc r16, r4\n  sbc r17, r5\n  sbc r6, r0\n"
    "  mov r0, r17\n  lsl r0\n  sbc r0, r0\n"
    "  cp r0, r6\n  breq 3f\n"
    "  sbrs r6, 7\n  rjmp 4f\n"
    "  ldi r16, 0x01\n  mov r10, r16\n  clr r11\n  clr r16\n  ldi r17, 0x80\n  rjmp 3f\n"
    "4:\n"
    "  ldi r16, 0xFF\n  mov r10, r16\n  mov r11, r16\n  ldi r17, 0x7F\n"
    "3:\n"
    /* vbase[nz + 2] = v_a */
    "  movw r26, r14\n  mov r0, r7\n  lsl r0\n  lsl r0\n  add r26, r0\n  adc r27, r8\n"
    "  adiw r26, 8\n"
    "  st X+, r10\n  st X+, r11\n  st X+, r16\n  st X+, r17\n"
    /* the state rows, into out[3 ..] (r12:r13 is there) */
    "  mov r11, r7\n"
    "  rcall .Lrow\n"
    /* z_i = clamp(z_i + dz_i, +-2^29); r17 = 1 if any was clamped */
    "  clr r17\n"
    "  movw r26, r14\n"
    "  movw r30, r12\n  mov r0, r7\n  lsl r0\n  lsl r0\n  sub r30, r0\n  sbc r31, r8\n"
    "5:\n"
    "  ld r2, X+\n  ld r3, X+\n  ld r4, X+\n  ld r5, X\n  sbiw r26, 3\n"
    "  ld r22, Z+\n  ld r23, Z+\n  ld r24, Z+\n  ld r25, Z+\n"
    "  mov r6, r5\n  lsl r6\n  sbc r6, r6\n"
    "  mov r0, r25\n  lsl r0\n  sbc r0, r0\n"
    "  add r2, r22\n  adc r3, r23\n  adc r4, r24\n  adc r5, r25\n  adc r6, r0\n"
    "  ldi r22, 0\n  ldi r23, 0\n  ldi r24, 0\n  ldi r25, 0x20\n  ldi r16, 0\n"
    "  sub r22, r2\n  sbc r23, r3\n  sbc r24, r4\n  sbc r25, r5\n  sbc r16, r6\n"
    "  brpl 6f\n"
    "  mov r2, r8\n  mov r3, r8\n  mov r4, r8\n  ldi r16, 0x20\n  mov r5, r16\n"
    "  ldi r17, 1\n  rjmp 7f\n"
    "6:\n"
    "  ldi r22, 0\n  ldi r23, 0\n  ldi r24, 0\n  ldi r25, 0x20\n  ldi r16, 0\n"
    "  add r22, r2\n  adc r23, r3\n  adc r24, r4\n  adc r25, r5\n  adc r16, r6\n"
    "  brpl 7f\n"
    "  mov r2, r8\n  mov r3, r8\n  mov r4, r8\n  ldi r16, 0xE0\n  mov r5, r16\n"
    "  ldi r17, 1\n"
    "7:\n"
    "  st X+, r2\n  st X+, r3\n  st X+, r4\n  st X+, r5\n"
    "  dec r7\n  brne 5b\n"
    "  pop r27\n  pop r26\n"
    "  adiw r26, 13\n  st X, r17\n" /* job->clamped */
    "  rcall .Lpop\n"
    "  ret\n"
    /* .Lrow: r11 (>= 1) rows from Z (terms) and Y (rows), operands at vbase, results to out
     * (advanced); r8 zero. Clobbers r0, r1 (the multiplier), r2-r6, r9, r10, r16-r27. */
    ".Lrow:\n"
    "  clr r2\n  clr r3\n  clr r4\n  clr r5\n  clr r6\n"
    "  ld r10, Y+\n"
    "  tst r10\n  brne .Lterm\n  rjmp .Lstore\n"
    ".Lterm:\n"
    "  ld r16, Z+\n  ld r17, Z+\n  ld r22, Z+\n" /* m, dj */
    "  mov r23, r22\n  andi r22, 0x0F\n  lsl r22\n  lsl r22\n"
    "  movw r26, r14\n  add r26, r22\n  adc r27, r8\n"
    "  ld r18, X+\n  ld r19, X+\n  ld r20, X+\n  ld r21, X\n"
    "  swap r23\n  andi r23, 0x0F\n  breq .Lmul\n"
    "  cpi r23, 8\n  brlo .Lbits\n"
    "  mov r2, r3\n  mov r3, r4\n  mov r4, r5\n  mov r5, r6\n"
    "  lsl r6\n  sbc r6, r6\n"
    "  subi r23, 8\n  breq .Lmul\n"
    ".Lbits:\n"
    "  asr r6\n  ror r5\n  ror r4\n  ror r3\n  ror r2\n"
    "  dec r23\n  brne .Lbits\n"
    ".Lmul:\n"
    /* t:c = floor(v m / 2^8) (bytes 1..5 of the 48-bit product), byte 0 dropped */
    "  mul r19, r16\n  mov r9, r0\n  mov r22, r1\n"          /* v1 m0  uu, bytes 1-2 */
    "  mul r18, r16\n  add r9, r1\n  adc r22, r8\n"          /* v0 m0  uu, bytes 0-1 */
    "  mulsu r17, r18\n  sbc r23, r23\n  mov r24, r23\n  mov r25, r23\n" /* m1 v0 su 1-2 */
    "  add r9, r0\n  adc r22, r1\n  adc r23, r8\n  adc r24, r8\n  adc r25, r8\n"
    "  mulsu r17, r19\n  sbc r24, r8\n  sbc r25, r8\n"       /* m1 v1  su, bytes 2-3 */
    "  add r22, r0\n  adc r23, r1\n  adc r24, r8\n  adc r25, r8\n"
    "  mul r20, r16\n"                                       /* v2 m0  uu, bytes 2-3 */
    "  add r22, r0\n  adc r23, r1\n  adc r24, r8\n  adc r25, r8\n"
    "  mulsu r17, r20\n  sbc r25, r8\n"                      /* m1 v2  su, bytes 3-4 */
    "  add r23, r0\n  adc r24, r1\n  adc r25, r8\n"
    "  mulsu r21, r16\n  sbc r25, r8\n"                      /* v3 m0  su, bytes 3-4 */
    "  add r23, r0\n  adc r24, r1\n  adc r25, r8\n"
    "  muls r21, r17\n"                                      /* v3 m1  ss, bytes 4-5 */
    "  add r24, r0\n  adc r25, r1\n"
    /* a += t (sign-extended to 40 bits) */
    "  mov r0, r25\n  lsl r0\n  sbc r0, r0\n"
    "  add r2, r22\n  adc r3, r23\n  adc r4, r24\n  adc r5, r25\n  adc r6, r0\n"
    "  dec r10\n  breq .Lstore\n  rjmp .Lterm\n"
    ".Lstore:\n"
    /* a right post shift (floor) on the 40-bit sum */
    "  ld r22, Y+\n"
    "  tst r22\n  brpl .Lsat\n"
    "  neg r22\n"
    ".Lpbyte:\n"
    "  cpi r22, 8\n  brlo .Lpbits\n"
    "  mov r2, r3\n  mov r3, r4\n  mov r4, r5\n  mov r5, r6\n"
    "  lsl r6\n  sbc r6, r6\n"
    "  subi r22, 8\n  rjmp .Lpbyte\n"
    ".Lpbits:\n"
    "  tst r22\n  breq .Lsat\n"
    ".Lpbit:\n"
    "  asr r6\n  ror r5\n  ror r4\n  ror r3\n  ror r2\n"
    "  dec r22\n  brne .Lpbit\n"
    ".Lsat:\n"
    /* saturate the 40-bit sum at +-INT32_MAX */
    "  mov r0, r5\n  lsl r0\n  sbc r0, r0\n"
    "  cp r0, r6\n  brne .Lover\n"
    /* a left post shift (r22 > 0 here; 0 after a right one), saturating */
    "  tst r22\n  breq .Lmin\n"
    "  mov r6, r5\n" /* the sign, for .Lover */
    ".Lleft:\n"
    "  mov r0, r5\n  lsl r0\n  eor r0, r5\n  brmi .Lover\n" /* bits 31 and 30 differ */
    "  lsl r2\n  rol r3\n  rol r4\n  rol r5\n"
    "  dec r22\n  brne .Lleft\n"
    ".Lmin:\n"
    /* INT32_MIN is -INT32_MAX (the bounds are symmetric) */
    "  mov r0, r2\n  or r0, r3\n  or r0, r4\n  brne .Lfits\n"
    "  ldi r22, 0x80\n  cpse r5, r22\n  rjmp .Lfits\n"
    "  inc r2\n  rjmp .Lfits\n"
    ".Lover:\n"
    "  ldi r22, 0xFF\n  mov r2, r22\n  mov r3, r22\n  mov r4, r22\n  ldi r22, 0x7F\n  mov r5, r22\n"
    "  sbrs r6, 7\n  rjmp .Lfits\n"
    "  ldi r22, 0x01\n  mov r2, r22\n  clr r3\n  clr r4\n  ldi r22, 0x80\n  mov r5, r22\n"
    ".Lfits:\n"
    "  movw r26, r12\n"
    "  st X+, r2\n  st X+, r3\n  st X+, r4\n  st X+, r5\n"
    "  movw r12, r26\n"
    "  dec r11\n  breq .Lret\n  rjmp .Lrow\n"
    ".Lret:\n"
    "  ret\n"
    ".size onboard_rows_avr, .-onboard_rows_avr\n"
    ".text\n");

static void rows(const onboard_design *d, uint16_t at, uint8_t r0, uint8_t n,
                     const int32_t *v, int32_t *out) {
    rows_job job = {&d->op[at], &d->row[r0], v, out, n};
    onboard_rows_avr(&job);
}
#else
static void rows(const onboard_design *d, uint16_t at, uint8_t r0, uint8_t n,
                     const int32_t *v, int32_t *out) {
    const onboard_op *op = &d->op[at];
    for (uint8_t r = 0; r < n; r++) {
        int64_t acc = 0;
        for (uint8_t k = d->row[r0 + r].n; k; k--, op++) {
            acc >>= (op->dj >> 4); /* arithmetic (floor), as gcc does for a signed value */
            acc += ((int64_t)v[op->dj & 0x0Fu] * op->m) >> 16;
        }
        int8_t post = d->row[r0 + r].post;
        if (post < 0) acc >>= (uint8_t)-post; /* at most 46 */
        int32_t a = acc > INT32_MAX ? INT32_MAX : acc < -INT32_MAX ? -INT32_MAX : (int32_t)acc;
        if (post > 0) {
            int32_t lim = INT32_MAX >> post;
            a = a > lim ? INT32_MAX : a < -lim ? -INT32_MAX : (int32_t)((uint32_t)a << post);
        }
        out[r] = a;
    }
}
#endif

/* The first term of row r. */
static uint16_t row_at(const onboard_design *d, uint8_t r) {
    uint16_t at = 0;
    for (uint8_t i = 0; i < r; i++) at = (uint16_t)(at + d->row[i].n);
    return at;
}

static int32_t row(const onboard_design *d, uint8_t r, const int32_t *v) {
    int32_t out;
    rows(d, row_at(d, r), r, 1, v, &out);
    return out;
}

/* (inlined into the tick's onboard_step; onboard_imc_step below is its callable face) */
static inline __attribute__((always_inline)) int32_t imc_step(const onboard_design *d, int32_t *z,
                                                             int32_t y, int32_t alpha,
                                                             int32_t u_limit, int32_t *xi,
                                                             uint8_t *clamped) {
    uint8_t nz = d->nz;
    *clamped = 0;
    if (nz == 0) {
        *xi = 0;
        return 0;
    }
    /* z holds the operands after the states: [z_0 .. z_nz-1, y, alpha, v_a] */
    z[nz] = y;
    z[nz + 1] = alpha;
    z[nz + 2] = 0; /* v_cmd has no feed-through from v_a (its column is zero) */
    int32_t out[ONBOARD_NZ_MAX + 3u];
#if defined(__AVR_HAVE_MUL__)
    step_job job = {d->op, d->row, z, out, nz, u_limit, 0};
    onboard_step_avr(&job); /* the same arithmetic as below, in one pass */
    *xi = out[0];
    *clamped = job.clamped;
    return out[1];
#else
    rows(d, 0, R_XI, 3, z, out); /* xi_hat, v_cmd, F x */
    int32_t fx = out[2];
    /* Saturating sums, then the clamp: the torque never leaves the limit, whatever the state. */
    int32_t u = clamp32(sat_add(fx, out[1]), u_limit);
    *xi = out[0];
    z[nz + 2] = sat_add(u, fx == INT32_MIN ? INT32_MAX : -fx); /* the v the actuator gets */
    rows(d, d->dz_at, R_DZ, nz, z, out);
    for (uint8_t i = 0; i < nz; i++) {
        int32_t v = sat_add(z[i], out[i]);
        if (v > ONBOARD_Z_MAX || v < -ONBOARD_Z_MAX) *clamped = 1;
        z[i] = clamp32(v, ONBOARD_Z_MAX);
    }
    return u;
#endif
}

int32_t onboard_imc_step(const onboard_design *d, int32_t *z, int32_t y, int32_t alpha,
                         int32_t u_limit, int32_t *xi, uint8_t *clamped) {
    return imc_step(d, z, y, alpha, u_limit, xi, clamped);
}

__attribute__((noinline)) void onboard_bumpless(const onboard_design *d, int32_t *z, int32_t y,
                                               int32_t xi, int32_t u, int32_t alpha) {
    uint8_t nz = d->nz;
    int32_t v[ONBOARD_NZ_MAX + 3u];
    memset(v, 0, sizeof v);
    v[nz] = y;
    int32_t fx = row(d, R_FX, v);
    int32_t in[4] = {clamp32(xi, ONBOARD_ALPHA_MAX), sat_add(clamp32(u, ONBOARD_U_MAX), -clamp32(fx, INT32_MAX)), y, alpha};
    int32_t w[3] = {y, 0, 0};
    w[1] = clamp32(row(d, (uint8_t)R_P(nz), in), ONBOARD_W_MAX);
    w[2] = clamp32(row(d, (uint8_t)(R_P(nz) + 1u), in), ONBOARD_W_MAX);
    for (uint8_t i = 0; i < nz; i++) {
        z[i] = clamp32(row(d, (uint8_t)(R_T(nz) + i), w), ONBOARD_Z_MAX);
    }
}

/* |xi_hat| thresholds (mN.mm) that move the step up from k and down from k:
 * ((k +- 1/2) / n +- h) full_scale, from the Q8 numerator of the upper one, (2 k + 1)
 * half_step (the lower one's is 2 half_step less). */
static void feedback_cache(onboard_design *d, uint8_t k, int32_t up_q8) {
    d->fb_up_q8 = up_q8;
    d->fb_up = (up_q8 >> 8) + d->fb_hyst;
    d->fb_down = ((up_q8 - 2 * d->fb_half_step_q8) >> 8) - d->fb_hyst;
    d->fb_k = k;
}

/* Rare (a new design, a restart): out of line, so onboard_feedback's common path stays small. */
static __attribute__((noinline)) void feedback_thresholds(onboard_design *d, uint8_t k) {
    feedback_cache(d, k, (int32_t)(2u * k + 1u) * d->fb_half_step_q8);
}

/* The step moves (out of line: at most a few ticks in a grasp): the numerator by 2 half_step
 * a step, no multiply; the comparisons as a - hyst > up_q8 >> 8 and a + hyst < down_q8 >> 8. */
static __attribute__((noinline)) uint8_t feedback_move(onboard_design *d, uint8_t k, int32_t a) {
    int32_t s = 2 * d->fb_half_step_q8;
    int32_t up = d->fb_up_q8;
    int32_t hyst = d->fb_hyst;
    uint8_t n = d->n_steps;
    while (k < n && a - hyst > (up >> 8)) {
        up += s;
        k++;
    }
    while (k > 0 && a + hyst < ((up - s) >> 8)) {
        up -= s;
        k--;
    }
    feedback_cache(d, k, up);
    return k;
}

uint8_t onboard_feedback(onboard_design *d, uint8_t step, int32_t xi_mnmm, uint8_t max_step) {
    int32_t a = xi_mnmm < 0 ? -xi_mnmm : xi_mnmm;
    if (a > d->fb_full_scale || a < 0) a = d->fb_full_scale;
    if (d->fb_k != step) feedback_thresholds(d, step);
    if (a > d->fb_up || a < d->fb_down) step = feedback_move(d, step, a);
    return step > max_step ? max_step : step;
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

/* y from an encoder too coarse for the integer path, in float (out of line: rare). */
static __attribute__((noinline)) int32_t y_float(onboard_state *s, int32_t counts) {
    float yf = (float)counts * s->live.y_per_count;
    const float ylim = (float)ONBOARD_V_MAX;
    s->saturated = !(yf < ylim && yf > -ylim);
    return s->saturated ? (yf > 0.0f ? ONBOARD_V_MAX : -ONBOARD_V_MAX) : lroundf(yf);
}

/* The tick's parts. The rare ones (the float y, the restart) are out of line, so the common
 * path's 32-bit values stay in registers (avr-gcc spilled them to the stack when one function
 * held them all). */

/* Due when the clock reaches the next step (half a tick early counts: ticks jitter). A step
 * every tick is always due (the main loop calls once a tick): the clock paces longer periods. */
static inline __attribute__((always_inline)) bool step_due(onboard_state *s, uint32_t now_us) {
    if (s->live.ticks_per_step == 1u) return true;
    uint32_t half = s->tick_us / 2u;
    if (s->stepped && (int32_t)(now_us + half - s->next_step_us) < 0) return false;
    uint32_t period_us = s->live.period_us;
    uint32_t next = s->stepped ? s->next_step_us + period_us : now_us + period_us;
    if ((int32_t)(now_us + half - next) >= 0) next = now_us + period_us; /* fell behind */
    s->next_step_us = next;
    s->stepped = 1;
    return true;
}

/* y from the encoder count (design units); sets s->saturated when it saturates. */
static inline __attribute__((always_inline)) int32_t y_of(onboard_state *s, int32_t counts) {
    if (!s->live.y_q16) return y_float(s, counts);
    /* integers: round(counts y_per_count) to 2^-16 of a count's y */
    int32_t cmax = s->live.y_counts_max;
    s->saturated = counts > cmax || counts < -cmax;
    if (s->saturated) return counts > 0 ? ONBOARD_V_MAX : -ONBOARD_V_MAX;
    return mul_q16(counts, s->live.y_q16);
}

/* A restart asked for by onboard_start (the zero state at y == 0) or a new design or
 * ENABLE (bumpless from the running estimate and torque). */
static __attribute__((noinline)) void restart(onboard_state *s, int32_t counts, int32_t y,
                                              int32_t alpha) {
    if (s->restart_pending == 2 && counts == 0) {
        memset(s->z, 0, sizeof s->z);
    } else {
        onboard_bumpless(&s->live, s->z, y, s->xi_mnmm, s->u_mnmm, alpha);
    }
    s->restart_pending = 0;
}

int32_t onboard_step(onboard_state *s, uint32_t now_us, int32_t counts, int32_t u_limit_mnmm,
                     uint8_t feedback_levels) {
    if (s->live.nz == 0) {
        s->u_mnmm = 0;
        return 0;
    }
    if (!step_due(s, now_us)) return clamp32(s->u_mnmm, u_limit_mnmm); /* hold the torque */
    int32_t y = y_of(s, counts);
    int32_t alpha = onboard_alpha(s);
    if (s->restart_pending) restart(s, counts, y, alpha);
    uint8_t clamped;
    int32_t u = imc_step(&s->live, s->z, y, alpha, u_limit_mnmm, &s->xi_mnmm, &clamped);
    s->saturated |= clamped;
    s->u_mnmm = u;
    s->alpha_mnmm = alpha;
    s->fb_step = onboard_feedback(&s->live, s->fb_step, s->xi_mnmm,
                                  (uint8_t)(feedback_levels ? feedback_levels - 1u : 0u));
    return u;
}
