/* Depth products of a trained field: per-pixel z-depth, its spread and a
 * confidence, with the colour the camera saw, for any camera and pose
 * (`seathru depth`, docs/depth.md).
 *
 * Per ray (unit direction d, camera-frame z component cz, object weights
 * w_i = T_i (1 - e^{-tau_i}) of the sample intervals [t0_i, t1_i]):
 *   opacity O   = 1 - prod_i e^{-tau_i}     (object only; the water is not an object)
 *   depth   z   = t_med cz / scale, t_med where the accumulated weight reaches
 *                 0.5 (the renderer's exact crossing), valid iff O >= threshold
 *   spread  s_z = sqrt(sum_i w_i (m_i - mu)^2 / sum_i w_i) cz / scale,
 *                 m_i = (t0_i + t1_i) / 2, mu = sum_i w_i m_i / sum_i w_i
 *   confidence  = O / (1 + (s_z / (kappa z))^2) on valid pixels, else 0,
 * so a pixel whose surface is opaque and sharply located gets ~1, a
 * half-transparent one ~O, and one whose weight is smeared over kappa z in
 * depth gets half its opacity.  Open water (nothing hit, O < threshold) is
 * depth 0 -- never a far wall: the medium is not part of the object density.
 *
 * The pixels come from the view renderer (st_render_view, field/st_trainer.h:
 * depth, opacity and, through st_depth_ray_stats, the spread); this module
 * adds the confidence. */
#ifndef ST_DEPTH_H
#define ST_DEPTH_H

#include <stddef.h>
#include <stdint.h>

#include "colmap_ext/st_dataset.h"

/* Declared, not included (C11 allows the repeated typedef), so this header
 * does not pull in field/st_field.h's names (sim/st_sim.h has its own
 * st_medium_kind). */
typedef struct st_field st_field;
typedef struct st_occupancy st_occupancy;

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
  float opacity_threshold; /* 0.5: below it the depth is 0 (no surface) */
  float min_contrast;      /* 0 (off): below this water contrast the depth is 0 too (st_view_config) */
  float kappa;             /* 0.05: relative depth spread at which the confidence halves */
  float t_min;             /* 1e-4: early ray termination */
  size_t tile_rays;        /* 4096 */
  int medium_kind;         /* st_medium_kind of the field (field/st_field.h); ST_MEDIUM_NONE renders no water */
  int progress;            /* percentage line on stderr when it is a terminal */
} st_depth_config;

void st_depth_config_default(st_depth_config *c);

typedef struct {
  int width, height;
  float *rgb;        /* [3][w*h] linear, with the medium (what the camera saw) */
  float *depth;      /* [w*h] z-depth along the optical axis, COLMAP units, 0 = none */
  float *opacity;    /* [w*h] object opacity */
  float *spread;     /* [w*h] s_z, COLMAP units (0 where no weight) */
  float *confidence; /* [w*h] in [0,1], 0 where depth is 0 */
} st_depth_view;

void st_depth_view_free(st_depth_view *v);

/* Renders one view (camera + pose; near/far in normalised units as
 * st_dataset_near_far gives them; far may be INFINITY). */
int st_depth_render_view(const st_field *f, const st_occupancy *occ, const st_dataset_norm *norm,
                         const st_camera *cam, const st_image_rec *im, float near, float far,
                         const st_depth_config *c, st_depth_view *out);

/* The per-ray quantities of one ray from its intervals and densities (n
 * samples, t in any unit; outputs in the same unit): opacity, weighted
 * median distance (0 if the weight never reaches 0.5), weighted standard
 * deviation of the midpoints (0 if no weight).  Exposed for tests. */
void st_depth_ray_stats(size_t n, const float *t0, const float *t1, const float *sigma, double *opacity,
                        double *median, double *spread);

/* The confidence formula above. */
float st_depth_confidence(float opacity, float depth, float spread, float opacity_threshold, float kappa);

#ifdef __cplusplus
}
#endif
#endif
