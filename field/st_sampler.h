/* Sampling without samples in open water: an occupancy grid over the object
 * density in the contracted grid frame, and a ray marcher that emits sample
 * intervals only inside occupied cells.  Everything it skips is handled in
 * closed form by the renderer (st_render.h), so a ray through open water
 * costs no network evaluation. */
#ifndef ST_SAMPLER_H
#define ST_SAMPLER_H

#include <stddef.h>
#include <stdint.h>

#include "core/st_rng.h"
#include "field/st_field.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct st_occupancy st_occupancy;

/* resolution^3 cells over the grid frame [0,1]^3 (which holds the whole
 * contracted space).  resolution in [8, 1024].  A fresh grid is fully
 * occupied until the first update or st_occ_rebuild_bits. */
int st_occ_create(st_occupancy **out, int resolution);
void st_occ_free(st_occupancy *o);
int st_occ_resolution(const st_occupancy *o);
/* instant-ngp style update: density at a jittered point in every cell (or a
 * random subset), EMA max with `decay`, occupied where sigma * step_size >
 * threshold.  Cells marked never-visible stay empty. */
int st_occ_update(st_occupancy *o, const st_field *f, st_field_ws *ws, st_rng *rng, float decay, float threshold);
/* Marks cells that no training camera sees as permanently empty (restricts
 * the field to what the cameras saw). */
void st_occ_mark_visible(st_occupancy *o, const uint8_t *visible /* resolution^3, 1 = seen */);
int st_occ_is_occupied(const st_occupancy *o, float gx, float gy, float gz);
double st_occ_fraction(const st_occupancy *o);
/* Raw access for checkpoints: density EMA per cell and the bitfield. */
size_t st_occ_num_cells(const st_occupancy *o);
float *st_occ_density(st_occupancy *o);
void st_occ_rebuild_bits(st_occupancy *o, float threshold);
/* instant-ngp clamps the threshold to the mean optical thickness so a nearly
 * empty young field keeps its denser cells (on by default).  Underwater this
 * also keeps a thin fog of object density alive forever, which then stands
 * in for the medium; the trainer turns the clamp off after its warm-up so
 * cells thinner than the absolute threshold are pruned and the medium must
 * explain the water. */
void st_occ_set_mean_clamp(st_occupancy *o, int on);
/* Switches on, until st_occ_unforce, the empty cells (not hidden ones)
 * holding the given grid-frame points, with their coarse blocks; points
 * outside [0,1]^3 are ignored.  st_occ_unforce restores exactly the state
 * before (an update or rebuild in between makes it a no-op).  Why: the SfM
 * depth loss acts through samples, and a ray whose SfM point lies in a cell
 * the young field had emptied has none there (docs/training.md,
 * session 16). */
int st_occ_force_cells(st_occupancy *o, size_t n, const float *gx, const float *gy, const float *gz);
void st_occ_unforce(st_occupancy *o);

/* ---- Added by the sampler implementation (G1) ---------------------------
 * Lower-level update with a density callback over grid-frame points, so the
 * update rule is testable without a network; st_occ_update is this with
 * st_field_density.  fraction >= 1: every visible cell is sampled; else each
 * visible cell with probability `fraction` plus every occupied one (cells not
 * sampled only decay).  The callback gets at most st_occ_batch() points. */
typedef int (*st_occ_density_fn)(void *ctx, size_t n, const float *gx, const float *gy, const float *gz,
                                 float *sigma);
int st_occ_update_fn(st_occupancy *o, st_occ_density_fn fn, void *ctx, st_rng *rng, float decay, float threshold,
                     double fraction);
/* Points per density call (default 65536; st_occ_update needs a workspace
 * that holds this many samples). */
void st_occ_set_batch(st_occupancy *o, size_t n);
size_t st_occ_batch(const st_occupancy *o);
/* Smallest marching step (normalised units) used for the optical thickness
 * of inner-box cells; keep equal to st_march_config.dt_min (default as in
 * st_march_config_default). */
void st_occ_set_min_step(st_occupancy *o, float dt_min);
/* Typical marching step (normalised units) in cell `cell`: dt_min inside the
 * unit box, half a cell in contracted space times the radial stretch m^2 in
 * the shell.  Occupied means density * step > min(threshold, mean). */
float st_occ_cell_step(const st_occupancy *o, size_t cell);
/* Threshold actually used by the last bit rebuild (after the mean clamp). */
float st_occ_last_threshold(const st_occupancy *o);
/* Number of st_occ_update calls so far; the first ST_OCC_FULL_UPDATES sample
 * every cell, later ones a random half plus the occupied cells. */
#define ST_OCC_FULL_UPDATES 16
int st_occ_update_count(const st_occupancy *o);
/* Occupancy of cell (ix, iy, iz); 0 outside the grid. */
int st_occ_cell_occupied(const st_occupancy *o, int ix, int iy, int iz);
/* Grid-frame point of a normalised point (double precision version of
 * st_field_contract, used by the marcher). */
void st_occ_contract(double x, double y, double z, double g[3]);
/* --------------------------------------------------------------------------- */

typedef struct {
  float dt_min;          /* smallest step (normalised units), e.g. sqrt(3)/1024 * 2 */
  float cone_angle;      /* step grows as t * cone_angle in contracted space */
  int max_samples_per_ray;
  int jitter;            /* random offset of the first step (training) */
} st_march_config;
void st_march_config_default(st_march_config *c);

/* Sample intervals, SoA, grown by the marcher as needed (owned buffers). */
typedef struct {
  size_t nrays, nsamples, cap_rays, cap_samples;
  int64_t *ray_start;     /* nrays + 1 */
  float *t0, *t1;         /* interval in ray distance */
  float *gx, *gy, *gz;    /* contracted grid coordinates of the interval midpoint */
  uint32_t *ray_index;    /* ray of each sample */
} st_samples;

void st_samples_init(st_samples *s);
void st_samples_free(st_samples *s);

/* Marches nrays rays (normalised frame) from near[i] to far[i] (far may be
 * INFINITY: the march stops where contracted space ends). */
/* Details (docs/sampling.md): in the unit box dt = clamp(t * cone_angle,
 * dt_min, one cell); in the shell t * cone_angle is clamped to between half
 * and one grid cell of contracted space.  The outermost cell layer is never
 * sampled (it stands for infinity); t stops at 1e4.  Every interval lies in
 * occupied cells, contiguous inside a run of occupied cells; with jitter the
 * first interval of each run is u * dt, u in (0,1].  One draw from rng per
 * call seeds a stream per ray: the result is independent of the thread
 * count.  A non-finite ray gives ST_ERR_RANGE naming it. */
int st_march_rays(const st_occupancy *o, const st_march_config *c, size_t nrays, const float *ox, const float *oy,
                  const float *oz, const float *dx, const float *dy, const float *dz, const float *near,
                  const float *far, st_rng *rng, st_samples *out);

/* Drops, per ray, the samples after the object transmittance fell below
 * t_min (given sigma of every sample), compacting the arrays in place and
 * keeping `sigma` aligned. */
void st_samples_truncate(st_samples *s, float *sigma, float t_min);

/* Grows s's buffers to hold nrays rays and nsamples samples (contents kept;
 * nrays / nsamples unchanged), for writers other than the marcher. */
int st_samples_reserve(st_samples *s, size_t nrays, size_t nsamples);

/* Appends the first nrays rays of src to dst, adding ray_offset to their ray
 * indices (the trainer's chunked march). */
int st_samples_append(st_samples *dst, const st_samples *src, size_t nrays, uint32_t ray_offset);

#ifdef __cplusplus
}
#endif
#endif
