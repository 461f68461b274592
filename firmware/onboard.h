/* The Fig. 2 force controller on the microcontroller ("onboard" mode): fixed point, no float
 * in the controller step, no hardware.
 *
 * The same discrete controller as controller/core/imc.py (_imc_core) for one torque channel
 * and x = C^-1 y scalar (the hand: m = n = 1), state z (nz <= ONBOARD_NZ_MAX):
 *   [xi_hat, v_cmd] = Cd z + Dd [y, alpha, 0],  u = sat(F x + v_cmd),  v_a = u - F x,
 *   z+ = Ad z + Bd [y, alpha, v_a]
 * computed in integers (docs/serial-protocol.md, "The controller block"; the host chooses
 * every scale and quantises every coefficient, controller/devices/serial/onboard.py, and
 * emulates this arithmetic exactly):
 *
 *   operands  v = [z_0 .. z_nz-1, y, alpha, v_a], int32: z_i in the host's per-state scale,
 *             y in rad * y_per_rad (a power of two), alpha and v_a in mN.mm
 *   a row     its terms m_k 2^-e_k (m_k int16, e_k 0..15) largest exponent first, summed
 *             Horner-fashion in 40 bits: acc = floor(acc / 2^(e_(k-1) - e_k)) +
 *             floor(v_j m_k / 2^16); then shifted by post = s - e_last (right, floor, then
 *             saturated; or saturated, then left, saturating); s the row's shift
 *   rows      xi_hat (mN.mm), v_cmd (mN.mm), F x (mN.mm), then dz_i: z_i+ = sat(z_i + dz_i)
 *             (delta form: Ad - I, so a pole near 1 keeps its precision)
 *   torque    u = clamp(F x + v_cmd, +-limit) in mN.mm, v_a = u - F x
 *
 * A state saturates at +-ONBOARD_Z_MAX, y at +-ONBOARD_V_MAX, alpha at +-ONBOARD_ALPHA_MAX;
 * every row and sum saturates at +-INT32_MAX (never wraps: an overflowing row is pinned at
 * its bound), and the torque is clamped after the sum: whatever the state, |u| <= limit.
 *
 * The block, float32 words as sent (every matrix entry an exact m 2^-e, shifts integers):
 *   y_per_rad | S (nz+3 rows x nz+3, row-major: xi, v_cmd, F x, dz_0 ..) |
 *   P (2 x 4) | T (nz x 3) | shifts (nz+3 + 2 + nz) | fb_full_scale_nmm | fb_n_steps |
 *   fb_hysteresis | release_nmm | ramp_nmm_per_s | hold_s | ticks_per_step
 *
 * T and P restart the controller bumplessly (controller/runtime/bumpless.py, solved on the
 * host), in the same row arithmetic: [alpha*, v*] = P [xi_hat, u - F x, y, alpha] (mN.mm),
 * z = T [y, alpha*, v*]. A block is staged, checked and compiled at CTRL_COMMIT (in the main
 * loop, between two ticks: a tick boundary) and the controller restarts bumplessly at the
 * next tick.
 *
 * ticks_per_step (1..10): the controller steps every that many 1 kHz ticks of the clock
 * (the block is discretised at that period; the torque is held in between). The host's
 * default is 1: the controller steps every tick.
 *
 * Link loss: SETPOINT frames stop for watchdog_ms -> HOLD the last alpha for hold_s, then
 * RAMP alpha to +release_nmm at ramp_nmm_per_s, then OFF (the caller disables the driver).
 */
#ifndef MYOHAND_ONBOARD_H
#define MYOHAND_ONBOARD_H

#include <stdbool.h>
#include <stdint.h>

#define ONBOARD_NZ_MAX 6u
#define ONBOARD_N_TAIL 7u /* fb_full_scale, fb_n_steps, fb_hyst, release, ramp, hold, ticks */
#define ONBOARD_ROWS(nz) ((nz) + 3u + 2u + (nz)) /* step rows, P rows, T rows */
#define ONBOARD_BLOCK_FLOATS(nz) \
    (1u + ((nz) + 3u) * ((nz) + 3u) + 8u + 3u * (nz) + ONBOARD_ROWS(nz) + ONBOARD_N_TAIL)
#define ONBOARD_BLOCK_MAX ONBOARD_BLOCK_FLOATS(ONBOARD_NZ_MAX)
#define ONBOARD_ROWS_MAX ONBOARD_ROWS(ONBOARD_NZ_MAX)
#define ONBOARD_PROG_MAX ((ONBOARD_NZ_MAX + 3u) * (ONBOARD_NZ_MAX + 3u) + 8u + 3u * ONBOARD_NZ_MAX)

/* Saturation bounds (the host's overflow check uses the same numbers). */
#define ONBOARD_Z_MAX 536870912L     /* 2^29 */
#define ONBOARD_V_MAX 1073741824L    /* 2^30: y after conversion */
#define ONBOARD_ALPHA_MAX 2000000L   /* mN.mm */
#define ONBOARD_W_MAX 4194304L      /* 2^22: the bumpless restart's alpha* and v* (mN.mm) */
#define ONBOARD_U_MAX 600000L        /* mN.mm: the largest torque limit (HW_TORQUE_LIMIT_MNMM) */

enum onboard_phase { ONBOARD_TRACK = 0, ONBOARD_HOLD = 1, ONBOARD_RAMP = 2, ONBOARD_OFF = 3 };

/* A block as received (CTRL_DATA), checked and compiled by CTRL_COMMIT. */
typedef struct {
    float blk[ONBOARD_BLOCK_MAX];
} onboard_block;

/* One term of a row: the int16 mantissa, the operand, and the shift of the row's sum before
 * this term is added (rows are evaluated Horner-fashion, their terms by falling exponent). */
typedef struct {
    int16_t m;
    uint8_t dj; /* (d << 4) | j: acc >>= d, then acc += floor(v_j m / 2^16) */
} onboard_op;

/* A row: its number of terms and its final shift (the row's shift minus its last term's
 * exponent; > 0 left, saturating; < 0 right, floor). */
typedef struct {
    uint8_t n;
    int8_t post;
} onboard_row;

/* The running design: rows [xi, v_cmd, fx, dz_0.., P_0, P_1, T_0..] as lists of their
 * nonzero entries, largest exponent first. */
typedef struct {
    uint8_t nz;
    uint8_t dz_at; /* the first term of the dz rows */
    onboard_row row[ONBOARD_ROWS_MAX];
    onboard_op op[ONBOARD_PROG_MAX];
    float y_per_count; /* y_per_rad * rad per encoder count */
    int32_t y_q16;     /* y_per_count * 2^16, rounded (0: too coarse an encoder, float path) */
    int32_t y_counts_max; /* |counts| beyond this saturate y at ONBOARD_V_MAX */
    int32_t fb_full_scale, fb_half_step_q8, fb_hyst; /* mN.mm (half step: Q8) */
    int32_t release_mnmm, ramp_mnmm_per_step;
    uint32_t hold_steps;
    uint8_t n_steps;
    uint8_t ticks_per_step;
    uint32_t period_us; /* tick_us * ticks_per_step */
    /* feedback thresholds (|xi_hat|, mN.mm) around the step fb_k, cached, and the upper one's
     * Q8 numerator (2 fb_k + 1) fb_half_step_q8 (a step moves it by 2 fb_half_step_q8) */
    uint8_t fb_k;
    int32_t fb_up, fb_down;
    int32_t fb_up_q8;
} onboard_design;

typedef struct {
    onboard_design live;  /* the running design (valid when live.nz > 0); first member */
    onboard_block staged; /* being received */
    uint8_t restart_pending; /* 1 bumpless at the next step, 2 zero state if y == 0 */
    int32_t z[ONBOARD_NZ_MAX + 3u]; /* the states, then the last step's y, alpha, v_a */
    int32_t xi_mnmm;
    int32_t u_mnmm;           /* torque of the last step (applied) */
    int32_t alpha_mnmm;       /* set point used last step (after hold/ramp) */
    int32_t alpha_host_mnmm;  /* the host's last set point */
    uint8_t fb_step;
    uint8_t phase;
    uint8_t saturated;   /* a state or y hit its bound at the last step (diagnostics) */
    uint32_t hold_steps; /* controller steps spent in HOLD */
    uint8_t stepped;     /* next_step_us is valid */
    uint32_t tick_us;
    float rad_per_count;
    uint32_t next_step_us;
} onboard_state;

/* tick_us: the caller's tick; rad_per_count: the encoder's resolution. */
void onboard_init(onboard_state *s, uint32_t tick_us, float rad_per_count);

/* Write n floats (little-endian bytes) into the staged block at float offset off; false if
 * out of range. */
bool onboard_stage(onboard_state *s, uint8_t off, const uint8_t *bytes, uint8_t n);

/* Check the staged block of size nz against crc (CRC-16/CCITT-FALSE of its bytes, as sent)
 * and every entry (finite, exact fixed-point coefficients, shifts and tail in range); on
 * success compile it into the running design (between ticks) and restart bumplessly at the
 * next step. On failure nothing changes. */
bool onboard_commit(onboard_state *s, uint8_t nz, uint16_t crc);

/* Restart bumplessly at the next step from zero torque (after ENABLE). */
void onboard_restart(onboard_state *s);

/* Enter onboard mode: tracking; the next step starts from the zero state if y is exactly 0
 * (the hand at rest, as the host loop's first tick), else bumplessly from zero torque. */
void onboard_start(onboard_state *s);

/* The host's set point arrived (N.mm): back to TRACK. Non-finite: ignored. */
void onboard_setpoint(onboard_state *s, float alpha_nmm);

/* The link went silent (watchdog): start HOLD if tracking. */
void onboard_link_silent(onboard_state *s);

/* One tick at now_us: the encoder count, the torque limit (mN.mm, 0 while disabled: the
 * observer sees u = 0); returns the torque to apply (mN.mm, |u| <= u_limit): a new one every
 * ticks_per_step ticks of the clock (a tick processed late does not stretch the controller's
 * period), held (and re-limited) in between. Updates xi_hat, fb_step, phase. No design: 0. */
int32_t onboard_step(onboard_state *s, uint32_t now_us, int32_t counts, int32_t u_limit_mnmm,
                     uint8_t feedback_levels);

/* The pure controller step on a design (exposed for the host-side tests and the bench):
 * y in the design's y units, alpha in mN.mm, u_limit >= 0; returns u (mN.mm), writes *xi
 * (mN.mm) and *clamped (1: a state was clamped at +-ONBOARD_Z_MAX); updates z (room for
 * nz + 3 words: the step writes its operands y, alpha, v_a after the states).
 */
int32_t onboard_imc_step(const onboard_design *d, int32_t *z, int32_t y, int32_t alpha,
                         int32_t u_limit, int32_t *xi, uint8_t *clamped);

/* z from the design's bumpless map for (y, xi_hat, u, alpha) (design units, mN.mm). */
void onboard_bumpless(const onboard_design *d, int32_t *z, int32_t y, int32_t xi, int32_t u,
                      int32_t alpha);

/* The feedback step (controller/core/feedback.py) with the map of d (caches thresholds). */
uint8_t onboard_feedback(onboard_design *d, uint8_t step, int32_t xi_mnmm, uint8_t max_step);

#endif
