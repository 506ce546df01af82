/* Depth products on disk (`seathru depth`, docs/depth.md): one output
 * directory D that is at once
 *   - a COLMAP dense workspace (colmap_ext/st_dense.h): images/NAME, sparse/,
 *     stereo/{depth,normal}_maps/NAME.{geometric,photometric}.bin, cfg files,
 *     so `colmap stereo_fusion` / `poisson_mesher` / `delaunay_mesher` run on it;
 *   - classical Sea-thru inputs in D/depth/: STEM.tiff (float32 z-depth),
 *     STEM.png (16-bit, depth = value * png16_step) with STEM.png.json holding
 *     png16_step, STEM.confidence.tiff, STEM.normals.exr (camera frame), and
 *     ranges.json (per image min/max/median valid depth, valid fraction).
 * STEM is the image name without its extension (folders kept).  Depth 0 means
 * no surface everywhere.  The whole directory appears atomically on commit;
 * abort (or any failed call followed by abort) leaves nothing. */
#ifndef ST_DEPTH_EXPORT_H
#define ST_DEPTH_EXPORT_H

#include <stddef.h>
#include <stdint.h>

#include "colmap_ext/st_model.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Range of the valid (> 0, finite) depths of a map. */
typedef struct {
  size_t valid, total;
  double min, max, median; /* 0 when nothing is valid */
  double valid_fraction;
} st_depth_range;
int st_depth_range_of(const float *depth, size_t n, st_depth_range *r);

/* 16-bit PNG encoding of a depth map: code = clamp(round(z / step), 1, 65535)
 * for valid z, 0 for invalid; decoded z = code * step.  step = max / 65535
 * (1 if the map is empty), so the error is at most step / 2.  `out` gets
 * code / 65535 (what st_image_write_png16 stores exactly as `code`). */
double st_depth_png16_step(double max_depth);
void st_depth_png16_encode(const float *depth, size_t n, double step, float *out);

typedef struct {
  int known;              /* 1 if the model's metric scale is known */
  double metres_per_unit; /* x_metric = metres_per_unit * R * x_model + t */
  double R[9], t[3];
  double rms_m;           /* camera-centre residual of the alignment */
  size_t num_cameras;
  char source[1024];      /* where it came from (e.g. W/sparse_gt/0) */
} st_depth_metric;

typedef struct {
  int metric;               /* 1: D/depth/ maps in metres (needs metric.known); the dense workspace stays in model units */
  st_depth_metric scale;    /* reported in ranges.json when known */
  double opacity_threshold; /* recorded in ranges.json */
  double kappa;             /* recorded in ranges.json */
} st_depth_export_opts;

typedef struct st_depth_export st_depth_export;

/* `model` must hold only PINHOLE / SIMPLE_PINHOLE cameras and outlive the
 * exporter. */
int st_depth_export_begin(st_depth_export **out, const char *out_dir, const st_model *model,
                          const st_depth_export_opts *opts);
/* One view of model image `index`: rgb [3][w*h] linear (may be NULL: then
 * images/NAME is not written and the caller must provide it), depth [w*h]
 * z-depth in model units (0 = none) of the ray through each pixel centre
 * (x + 0.5, y + 0.5), COLMAP's SfM convention, for D/depth/; confidence
 * [w*h] in [0,1] (NULL: 1 where depth > 0).
 * mvs_depth [w*h] is the same along the ray through (x, y): COLMAP's MVS
 * (patch_match_stereo, stereo_fusion) back-projects depth-map pixel (col,
 * row) with K^-1 (col, row, 1), half a pixel from the SfM centre, so maps
 * meant for fusion are sampled there (st_depth_mvs_camera); NULL: depth is
 * used for stereo/ too (half a pixel off on slanted surfaces).  Normals are
 * derived from each depth map with its own convention. */
int st_depth_export_add(st_depth_export *x, size_t index, const float *rgb, const float *depth,
                        const float *confidence, const float *mvs_depth);
/* The camera whose pixel centres are COLMAP MVS's sample points: the
 * principal point moved by +0.5 px (PINHOLE / SIMPLE_PINHOLE only). */
void st_depth_mvs_camera(const st_camera *pin, st_camera *out);

/* Writes ranges.json and the cfg files, renames D into place; frees x. */
int st_depth_export_commit(st_depth_export *x);
void st_depth_export_abort(st_depth_export *x);

/* Range numbers of the last added view (for progress lines). */
typedef struct {
  double min, max, median, valid_fraction, png16_step; /* in the D/depth/ units */
} st_depth_export_stats;
void st_depth_export_last(const st_depth_export *x, st_depth_export_stats *s);

#ifdef __cplusplus
}
#endif
#endif
