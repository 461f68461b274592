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
 *   release_nmm | ramp_nmm_per_s | hold_s | ticks_per_step
 *
 * ticks_per_step (1..10): the controller steps every that many 1 kHz ticks (the block is
 * discretised at that period; the torque is held in between). On a 16 MHz ATmega328P one
 * float32 step costs ~11 000 cycles (firmware/README.md, "Cycle budget"), so 1 kHz leaves no
 * room for the encoder interrupts of a fast closing; 4 (250 Hz) is the host's default.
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
#define ONBOARD_N_TAIL 7u /* fb_full_scale, fb_n_steps, fb_hyst, release, ramp, hold, ticks */
#define ONBOARD_BLOCK_FLOATS(nz) ((nz) * (nz) + 3u * (nz) + 2u * (nz) + 6u + 2u + 3u * (nz) + 8u + ONBOARD_N_TAIL)
#define ONBOARD_BLOCK_MAX ONBOARD_BLOCK_FLOATS(ONBOARD_NZ_MAX)

enum onboard_phase { ONBOARD_TRACK = 0, ONBOARD_HOLD = 1, ONBOARD_RAMP = 2, ONBOARD_OFF = 3 };

/* A block as received (CTRL_DATA), checked by CTRL_COMMIT. */
typedef struct {
    uint8_t nz;
    float blk[ONBOARD_BLOCK_MAX];
} onboard_block;

/* The running design, compiled from a checked block at the tick it is swapped in: the step
 * is a list of multiply-adds over the nonzero entries only (exact zeros are skipped, and an
 * entry of exactly 1 is an add), rows [xi_hat, v_cmd, z_0 .. z_nz-1], each over the operands
 * v = [z_0 .. z_nz-1, y, alpha, v_a] (op & 0x7F indexes v; 0x80 marks a coefficient of 1). */
#define ONBOARD_PROG_MAX (ONBOARD_NZ_MAX * (ONBOARD_NZ_MAX + 3u) + 2u * (ONBOARD_NZ_MAX + 2u))
typedef struct {
    uint8_t nz;
    uint8_t n_ops[ONBOARD_NZ_MAX + 2u];
    uint8_t op[ONBOARD_PROG_MAX];
    float coef[ONBOARD_PROG_MAX];
    float f, c_inv, fc; /* F_eps, C^-1 and their product (u = fc y + v) */
    float T[3u * ONBOARD_NZ_MAX];
    float P[8];
    float full_scale, hysteresis, release_nmm, ramp_nmm_per_s, hold_s, inv_n_steps;
    uint8_t n_steps;
    uint8_t ticks_per_step;
    /* feedback thresholds (|xi_hat|, N.mm) around the step fb_k, cached */
    uint8_t fb_k;
    float fb_up, fb_down;
} onboard_design;

typedef struct {
    onboard_design live;  /* the running design (valid when live.nz > 0); first member */
    onboard_block staged; /* being received */
    uint8_t swap_pending; /* staged checked: swap in at the next tick */
    uint8_t restart_pending;
    float z[ONBOARD_NZ_MAX];
    float xi_hat_nmm;
    float u_nmm;       /* torque of the last tick (applied) */
    float alpha_nmm;   /* set point used last tick (after hold/ramp) */
    float alpha_host_nmm;
    uint8_t fb_step;
    uint8_t phase;
    uint32_t hold_ticks; /* controller steps spent in HOLD */
    uint8_t stepped;     /* next_step_us is valid */
    uint32_t tick_us;    /* dt_s in us, from the first call (no float work between steps) */
    uint32_t next_step_us;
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

/* One tick at now_us: y (rad), torque limit (N·mm, 0 while disabled: the observer sees
 * u = 0), tick dt_s; returns the torque to apply (N·mm): a new one every ticks_per_step
 * ticks of the clock (a tick processed late or lost under interrupt load does not stretch
 * the controller's period), held (and re-limited) in between. Updates xi_hat, fb_step, phase. A non-finite y
 * or no design gives 0 and leaves z unchanged. */
float onboard_step(onboard_state *s, uint32_t now_us, float y_rad, float u_limit_nmm,
                   float dt_s, uint8_t feedback_levels);

/* The pure controller step on a design (exposed for the host-side equivalence test):
 * returns u, writes *xi_hat; updates z. */
float onboard_imc_step(const onboard_design *d, float *z, float y, float alpha, float u_limit,
                       float *xi_hat);

/* z from the design's bumpless map for (y, xi_hat, u, alpha). */
void onboard_bumpless(const onboard_design *d, float *z, float y, float xi_hat, float u,
                      float alpha);

/* The feedback step (controller/core/feedback.py) with the map of d (caches thresholds). */
uint8_t onboard_feedback(onboard_design *d, uint8_t step, float xi_hat, uint8_t max_step);

#endif
