/* Scene bounds: per-image near/far depths and the similarity that maps
 * COLMAP's frame into the field's normalised frame.
 *
 * Near/far (as LLFF's poses_bounds.npy): the z-depths, in the image's camera
 * frame, of the SfM points its 2D points reference (z > 0 only); near =
 * near_factor * P(near_pct), far = far_factor * P(far_pct), percentiles by
 * linear interpolation between order statistics (numpy's default).  Defaults
 * P0.1 / P99.9 with factors 0.9 / 1.1, the slack keeping the closest and
 * farthest observed surfaces inside [near, far].
 * Fallback for an image with fewer than min_points such depths: the depths
 * of ALL SfM points in front of that camera; if still too few, the smallest
 * near and largest far of the images that had their own (source GLOBAL).
 *
 * Normalisation: x_norm = scale * R * (x - center), R = identity here (the
 * field is axis agnostic).  The region of interest is the per-axis
 * [box_lo_pct, box_hi_pct] percentile box of the SfM points (default 1..99,
 * which drops stray far points), grown to hold every camera centre; center is
 * its midpoint and scale = 1 / (box_margin * largest half-extent), so the box
 * fits [-1, 1]^3 and touches it on its longest axis when box_margin = 1.
 * The field contracts everything outside the cube. */
#ifndef ST_BOUNDS_H
#define ST_BOUNDS_H

#include <stddef.h>
#include <stdint.h>

#include "colmap_ext/st_model.h"

#ifdef __cplusplus
extern "C" {
#endif

typedef struct {
  double scale;     /* normalised units per COLMAP unit */
  double center[3]; /* COLMAP frame */
  double R[9];      /* row-major rotation COLMAP -> normalised axes */
} st_scene_norm;

typedef struct {
  double near_pct, far_pct;       /* 0.1, 99.9 */
  double near_factor, far_factor; /* 0.9, 1.1 */
  size_t min_points;              /* 16 */
  double box_lo_pct, box_hi_pct;  /* 1, 99 */
  double box_margin;              /* 1.0: >= 1, the box's share of the cube is 1 / box_margin */
} st_bounds_opts;

typedef enum {
  ST_BOUNDS_OWN = 0,        /* from the image's own observations */
  ST_BOUNDS_ALL_POINTS = 1, /* all SfM points in front of the camera */
  ST_BOUNDS_GLOBAL = 2      /* extremes over the other images */
} st_bounds_source;

typedef struct {
  uint32_t image_id;
  double near, far;           /* COLMAP units, z-depth in the camera frame */
  double near_norm, far_norm; /* the same in normalised units (scale * near) */
  size_t num_depths;          /* depths the percentiles came from (0 for GLOBAL) */
  int source;                 /* st_bounds_source */
} st_image_bounds;

void st_bounds_opts_default(st_bounds_opts *o);

/* Percentile pct (0..100) of v[0..n-1] with linear interpolation; sorts v in
 * place.  NaN for n == 0. */
double st_percentile(double *v, size_t n, double pct);

/* Near/far for every image, out[i] for m->images[i] (near_norm/far_norm are
 * set equal to near/far; st_bounds_normalize rescales them).  opts NULL:
 * defaults.  ST_ERR_RANGE if no image sees any point. */
int st_bounds_images(const st_model *m, const st_bounds_opts *opts, st_image_bounds *out);

/* SfM points by id: a table sorted by point3D_id (free() it) and its lookup
 * (NULL when the id is not in the model). */
typedef struct {
  uint64_t id;
  size_t idx; /* into m->points */
} st_point_id_index;
int st_point_index_build(const st_model *m, st_point_id_index **out);
const st_point3d *st_point_index_find(const st_model *m, const st_point_id_index *tab, uint64_t id);
/* z-depth of world point x in the camera frame of (R world-to-camera, row-major; t). */
double st_cam_depth(const double R[9], const double t[3], const double x[3]);

/* The normalisation of a model; box_lo/box_hi (may be NULL) receive the
 * region of interest in COLMAP coordinates. */
int st_norm_from_model(const st_model *m, const st_bounds_opts *opts, st_scene_norm *norm, double box_lo[3],
                       double box_hi[3]);
/* near_norm = scale * near, far_norm = scale * far. */
void st_bounds_normalize(const st_scene_norm *n, st_image_bounds *b, size_t count);

/* Where a view's rays start (normalised distance along the ray): its
 * near_norm, at most 0.5 (a quarter of the normalised box), 0.01 when b is
 * NULL or has no usable near.  A z-depth is <= the distance along any ray
 * of the view, so the start is safe for every pixel.  Training
 * (st_dataset) and `seathru depth` both start there, so a product never
 * sees a stretch of ray the field was not trained on. */
float st_bounds_march_near(const st_image_bounds *b);

void st_norm_identity(st_scene_norm *n);
/* y = s R (x - c) */
void st_norm_apply_point(const st_scene_norm *n, const double x[3], double y[3]);
/* x = R^T y / s + c */
void st_norm_invert_point(const st_scene_norm *n, const double y[3], double x[3]);
/* Directions rotate only (unit length kept): y = R d, and d = R^T y. */
void st_norm_apply_dir(const st_scene_norm *n, const double d[3], double y[3]);
void st_norm_invert_dir(const st_scene_norm *n, const double y[3], double d[3]);
/* Checks scale > 0 and finite, R orthonormal to 1e-9, all finite. */
int st_norm_validate(const st_scene_norm *n, const char *what);

#ifdef __cplusplus
}
#endif
#endif
