/* The Fig. 2 force controller on the microcontroller ("onboard" mode), float32, no hardware.
 *
 * The same discrete controller as controller/core/imc.py (_imc_core) for one torque channel
 * and x = C^-1 y scalar (the hand: m = n = 1): state z (nz <= ONBOARD_NZ_MAX),
 *   w = [y, alpha, v_a],  [xi_hat, v_cmd] = Cd z + Dd [y, alpha, 0]
 *   u = sat(F x + v_cmd),  v_a = u - F x,  z+ = Ad z + Bd w
 * where the matrices already hold the interval-mean torque and the first-order hold of y
 * (docs/architecture.md, "sampled-data controller"). The host computes every number
 * (`myohand design`, controller/devices/serial/onboard.py) and sends them as one block of
 * float32 (docs/serial-protocol.md, "Onboard mode"):
 *
 *   Ad (nz*nz, row-major) | Bd (nz*3) | Cd (2*nz) | Dd (2*3) | F | C_inv |
 *   T (nz*3) | P (2*4) | fb_full_scale_nmm | fb_n_steps | fb_hysteresis |
 *   release_nmm | ramp_nmm_per_s | hold_s
 *
 * T and P restart the controller bumplessly (controller/runtime/bumpless.py, solved on the
 * host): [alpha*, v*] = P [xi_hat, u - F x, y, alpha], z = T [y, alpha*, v*].
 * The block is staged, checked (CRC-16 of its bytes, finite, nz in range) and swapped in at
 * a tick boundary; the running design keeps running until then.
 *
 * Link loss: SETPOINT frames stop for watchdog_ms -> HOLD the last alpha for hold_s, then
 * RAMP alpha to +release_nmm at ramp_nmm_per_s, then OFF (the caller disables the driver).
 */
#ifndef MYOHAND_ONBOARD_H
#define MYOHAND_ONBOARD_H

#include <stdbool.h>
#include <stdint.h>

#define ONBOARD_NZ_MAX 6u
#define ONBOARD_N_TAIL 6u /* fb_full_scale, fb_n_steps, fb_hyst, release, ramp, hold */
#define ONBOARD_BLOCK_FLOATS(nz) ((nz) * (nz) + 3u * (nz) + 2u * (nz) + 6u + 2u + 3u * (nz) + 8u + ONBOARD_N_TAIL)
#define ONBOARD_BLOCK_MAX ONBOARD_BLOCK_FLOATS(ONBOARD_NZ_MAX)

enum onboard_phase { ONBOARD_TRACK = 0, ONBOARD_HOLD = 1, ONBOARD_RAMP = 2, ONBOARD_OFF = 3 };

/* One design: the packed block and where its parts start. */
typedef struct {
    uint8_t nz;
    /* derived when installed: nonzero columns of each row of [Ad | Bd] and [Cd | Dd] (the
     * step skips exact zeros: half of the hand's entries), 1/full_scale and 1/n_steps */
    uint16_t mask_ab[ONBOARD_NZ_MAX];
    uint16_t mask_cd[2];
    float inv_full_scale;
    float inv_n_steps;
    uint8_t n_steps;
    float blk[ONBOARD_BLOCK_MAX];
} onboard_design;

typedef struct {
    onboard_design live;   /* the running design (valid when live.nz > 0) */
    onboard_design staged; /* being received */
    uint8_t swap_pending;  /* staged checked: swap in at the next tick */
    uint8_t restart_pending;
    float z[ONBOARD_NZ_MAX];
    float xi_hat_nmm;
    float u_nmm;       /* torque of the last tick (applied) */
    float alpha_nmm;   /* set point used last tick (after hold/ramp) */
    float alpha_host_nmm;
    uint8_t fb_step;
    uint8_t phase;
    uint32_t hold_ticks; /* ticks spent in HOLD */
} onboard_state;

void onboard_init(onboard_state *s);

/* Write n floats (little-endian bytes) into the staged block at float offset off; false if
 * out of range. Clears any pending swap. */
bool onboard_stage(onboard_state *s, uint8_t off, const uint8_t *bytes, uint8_t n);

/* Check the staged block of size nz against crc (CRC-16/CCITT-FALSE of its bytes, as
 * sent); on success a swap happens at the next onboard_step. */
bool onboard_commit(onboard_state *s, uint8_t nz, uint16_t crc);

/* Restart bumplessly at the next step from zero torque (after ENABLE). */
void onboard_restart(onboard_state *s);

/* Enter onboard mode: tracking; the next step starts from the zero state if y is exactly 0
 * (the hand at rest, as the host loop's first tick), else bumplessly from zero torque. */
void onboard_start(onboard_state *s);

/* The host's set point arrived (N·mm): back to TRACK. */
void onboard_setpoint(onboard_state *s, float alpha_nmm);

/* The link went silent (watchdog): start HOLD if tracking. */
void onboard_link_silent(onboard_state *s);

/* One tick: y (rad), torque limit (N·mm, 0 while disabled: the observer sees u = 0), tick
 * dt_s; returns the torque to apply (N·mm). Updates xi_hat, fb_step, phase. A non-finite y
 * or no design gives 0 and leaves z unchanged. */
float onboard_step(onboard_state *s, float y_rad, float u_limit_nmm, float dt_s,
                   uint8_t feedback_levels);

/* The pure controller step on a design (exposed for the host-side equivalence test):
 * returns u, writes *xi_hat; updates z. */
float onboard_imc_step(const onboard_design *d, float *z, float y, float alpha, float u_limit,
                       float *xi_hat);

/* z from the design's bumpless map for (y, xi_hat, u, alpha). */
void onboard_bumpless(const onboard_design *d, float *z, float y, float xi_hat, float u,
                      float alpha);

/* The feedback step (controller/core/feedback.py) with n_steps and hysteresis of d. */
uint8_t onboard_feedback(const onboard_design *d, uint8_t step, float xi_hat, uint8_t max_step);

#endif
