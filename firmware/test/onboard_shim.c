/* ctypes face of onboard.c for the host tests (tests/devices/serial/test_onboard.py): the
 * state lives in a buffer of onboard_shim_size() bytes owned by Python. */
#include <stddef.h>

#include "../onboard.h"

size_t onboard_shim_size(void) { return sizeof(onboard_state); }
double onboard_shim_xi_hat(const onboard_state *s) { return s->xi_mnmm / 1000.0; }
double onboard_shim_alpha(const onboard_state *s) { return s->alpha_mnmm / 1000.0; }
unsigned onboard_shim_fb_step(const onboard_state *s) { return s->fb_step; }
unsigned onboard_shim_phase(const onboard_state *s) { return s->phase; }
unsigned onboard_shim_nz(const onboard_state *s) { return s->live.nz; }
unsigned onboard_shim_saturated(const onboard_state *s) { return s->saturated; }
long onboard_shim_z(const onboard_state *s, unsigned i) { return (long)s->z[i]; }
void onboard_shim_set_z(onboard_state *s, unsigned i, long v) { s->z[i] = (int32_t)v; }
long onboard_shim_xi_mnmm(const onboard_state *s) { return (long)s->xi_mnmm; }
