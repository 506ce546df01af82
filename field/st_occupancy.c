/* st_occ_update: the occupancy update on a real st_field.  Kept apart from
 * st_sampler.c so that the marcher and the grid link without the network
 * (tests, tools), this file being the only one that calls st_field_density. */
#include "core/st_error.h"
#include "field/st_sampler.h"

typedef struct {
  const st_field *f;
  st_field_ws *ws;
  size_t chunk; /* largest call the workspace accepted */
} field_ctx;

static int field_density(void *ctx, size_t n, const float *gx, const float *gy, const float *gz, float *sigma) {
  field_ctx *fc = ctx;
  for (size_t a = 0; a < n;) {
    size_t m = n - a < fc->chunk ? n - a : fc->chunk;
    int rc = st_field_density(fc->f, fc->ws, m, gx + a, gy + a, gz + a, sigma + a);
    /* The workspace size is opaque here: a workspace smaller than the
     * update batch answers ST_ERR_ARG, and we retry in halves (once; the
     * chunk that worked is kept for the rest of the update). */
    if (rc == ST_ERR_ARG && m > 1) {
      st_error_clear();
      fc->chunk = m / 2;
      continue;
    }
    if (rc) return rc;
    a += m;
  }
  return ST_OK;
}

int st_occ_update(st_occupancy *o, const st_field *f, st_field_ws *ws, st_rng *rng, float decay, float threshold) {
  if (!o || !f || !ws) return st_error_set(ST_ERR_ARG, "occupancy update: NULL grid, field or workspace");
  field_ctx fc = {f, ws, st_occ_batch(o)};
  /* instant-ngp: every cell while the field is young, then half of them at
   * random plus all occupied ones (which keep their cells honest). */
  double fraction = st_occ_update_count(o) < ST_OCC_FULL_UPDATES ? 1.0 : 0.5;
  return st_occ_update_fn(o, field_density, &fc, rng, decay, threshold, fraction);
}
