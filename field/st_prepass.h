/* Early ray termination by staged marching.  Marching a ray to its far
 * bound and evaluating the density of every sample before cutting it where
 * the object transmittance falls below t_min spends most network
 * evaluations behind the first opaque surface (session 5's roofline: nine
 * pre-pass samples per kept one).  Instead every ray is marched a few
 * samples at a time (rounds of `stage` samples, growing by half up to 256), the
 * density runs on that round only, and only the rays still transparent are
 * marched on.  The kept samples and their hash-grid features are returned,
 * so each kept sample is encoded exactly once and nothing behind the cut is
 * evaluated. */
#ifndef ST_PREPASS_H
#define ST_PREPASS_H

#include <stddef.h>

#include "core/st_rng.h"
#include "field/st_field.h"
#include "field/st_sampler.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct st_prepass st_prepass;

/* Samples a ray in the first round (later rounds grow by half, up to 256). */
#define ST_PREPASS_STAGE 16

/* Scratch for one caller (trainer, one render); buffers grow on use. */
int st_prepass_create(st_prepass **out);
void st_prepass_free(st_prepass *p);

/* Marches n rays (normalised frame, as st_march_rays takes them) in rounds
 * and writes to `out` each ray's samples up to and including the one after
 * which its object optical depth exceeds -log(t_min) (st_samples_truncate's
 * rule), ray indices 0..n-1, at most mc->max_samples_per_ray a ray.  With
 * mc->jitter each round restarts the run with a random first step, so round
 * boundaries move between iterations (the partition of the ray stays
 * gap-free); without it the samples equal one uninterrupted march.  rng:
 * one draw per round (st_march_rays).  The kept samples' features are
 * st_prepass_features(p) ([st_field_enc_dim][out->nsamples]) until the next
 * call; their densities st_prepass_sigma(p).  *marched (may be NULL) gets the
 * samples whose density was evaluated. */
int st_prepass_march(st_prepass *p, const st_field *f, st_field_ws *ws, const st_occupancy *occ,
                     const st_march_config *mc, int stage, size_t n, const float *ox, const float *oy,
                     const float *oz, const float *dx, const float *dy, const float *dz, const float *near,
                     const float *far, float t_min, st_rng *rng, st_samples *out, size_t *marched);
const float *st_prepass_features(const st_prepass *p);
const float *st_prepass_sigma(const st_prepass *p);

#ifdef __cplusplus
}
#endif
#endif
