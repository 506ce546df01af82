/* `seathru depth`: dense depth, normals and confidence from a trained field
 * for every registered image, as a COLMAP dense workspace (stereo_fusion,
 * poisson/delaunay meshers run on it unchanged) and as classical Sea-thru
 * depth maps (float TIFF, 16-bit PNG + scale, ranges JSON).  docs/depth.md. */
#include "colmap_ext/cli/cli_util.h"
#include "colmap_ext/st_bounds.h"
#include "colmap_ext/st_dataset.h"
#include "colmap_ext/st_depth_export.h"
#include "colmap_ext/st_model.h"
#include "colmap_ext/st_undistort.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "field/st_depth.h"
#include "field/st_render.h"
#include "field/st_trainer.h"
#include "sim/st_align.h"

#include <math.h>
#include <omp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

const char st_cmd_depth_help[] = "dense depth/normal/confidence maps from a trained field (COLMAP dense workspace, Sea-thru)";

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* The model with every camera replaced by COLMAP's undistorted PINHOLE
 * camera and the 2D points moved accordingly (as image_undistorter does), so
 * the dense workspace's sparse/ is what fusion expects. */
static int undistorted_model(const st_model *m, st_model *u) {
  int rc = st_model_copy(u, m);
  if (rc) return rc;
  for (size_t i = 0; i < u->num_cameras; i++)
    if ((rc = st_undistort_camera(&m->cameras[i], NULL, &u->cameras[i]))) {
      st_model_free(u);
      return st_error_wrap(rc, "undistorting camera %u", m->cameras[i].camera_id);
    }
  for (size_t i = 0; i < u->num_images; i++) {
    st_image_rec *im = &u->images[i];
    const st_camera *src = st_model_find_camera(m, im->camera_id);
    const st_camera *dst = st_model_find_camera(u, im->camera_id);
    if (!src || !dst) continue;
    for (uint64_t k = 0; k < im->num_points2D; k++) {
      double uv[2] = {im->xy[2 * k], im->xy[2 * k + 1]}, d[3], q[2];
      if (st_camera_unproject(src, uv, d) == ST_OK && d[2] > 0 && st_camera_project(dst, d, q) == ST_OK)
        im->xy[2 * k] = q[0], im->xy[2 * k + 1] = q[1];
    }
  }
  return ST_OK;
}

/* Similarity model -> W/sparse_gt/0 from the camera centres of the images
 * both models hold (by name); its scale is metres per model unit. */
static int metric_from_gt(const st_model *m, const char *workspace, st_depth_metric *mi) {
  memset(mi, 0, sizeof *mi);
  if (!workspace) return ST_OK;
  snprintf(mi->source, sizeof mi->source, "%s/sparse_gt/0", workspace);
  if (!st_is_dir(mi->source)) return ST_OK;
  st_model gt;
  int rc = st_model_read(&gt, mi->source, ST_MODEL_AUTO);
  if (rc) return st_error_wrap(rc, "reading the true cameras");
  double *src = malloc(6 * (m->num_images + 1) * sizeof(double));
  if (!src) {
    st_model_free(&gt);
    return st_error_set(ST_ERR_NOMEM, "depth: out of memory");
  }
  double *dst = src + 3 * (m->num_images + 1);
  size_t n = 0;
  for (size_t i = 0; i < m->num_images; i++) {
    int64_t j = st_model_find_image_by_name(&gt, m->images[i].name);
    if (j < 0) continue;
    st_image_center(&m->images[i], src + 3 * n);
    st_image_center(&gt.images[j], dst + 3 * n);
    n++;
  }
  st_similarity T;
  if (n >= 3 && st_align_similarity(src, dst, NULL, n, &T) == ST_OK && T.s > 0 && isfinite(T.s)) {
    mi->known = 1;
    mi->num_cameras = n;
    mi->metres_per_unit = T.s;
    memcpy(mi->R, T.R, sizeof T.R);
    memcpy(mi->t, T.t, sizeof T.t);
    mi->rms_m = T.rms;
  }
  st_error_clear(); /* too few or collinear centres: the scale is just unknown */
  free(src);
  st_model_free(&gt);
  return ST_OK;
}

int st_cmd_depth(int argc, char **argv) {
  const char *cmd = "depth";
  const char *model_path = NULL, *workspace = NULL, *output = NULL, *list_path = NULL, *input_path = NULL;
  int64_t num_threads = 0;
  double opacity_threshold = 0.5, kappa = 0.05, min_contrast = ST_MIN_WATER_CONTRAST_DEFAULT;
  int metric = 0, quiet = 0;
  st_option opts[] = {
      {"model_path", ST_OPT_STRING, &model_path, 1, "trained model M (field.ckpt, sparse/)", 0},
      {"workspace_path", ST_OPT_STRING, &workspace, 0, "COLMAP workspace W (W/sparse_gt/0 gives the metric scale)", 0},
      {"output_path", ST_OPT_STRING, &output, 1, "dense workspace D to create (replaced atomically)", 0},
      {"image_list_path", ST_OPT_STRING, &list_path, 0, "image names (one a line) to render (default all)", 0},
      {"input_path", ST_OPT_STRING, &input_path, 0, "COLMAP model of the poses to render (default M/sparse)", 0},
      {"num_threads", ST_OPT_INT, &num_threads, 0, "OpenMP threads (0 = all cores)", 0},
      {"opacity_threshold", ST_OPT_DOUBLE, &opacity_threshold, 0, "object opacity below which a pixel has no depth (0.5)", 0},
      {"confidence_kappa", ST_OPT_DOUBLE, &kappa, 0, "relative depth spread that halves the confidence (0.05)", 0},
      ST_CLI_OPT_WATER_CONTRAST(&min_contrast, ST_MIN_WATER_CONTRAST_DEFAULT),
      {"metric", ST_OPT_BOOL, &metric, 0, "D/depth/ maps in metres (needs W/sparse_gt/0) (0)", 0},
      {"quiet", ST_OPT_BOOL, &quiet, 0, "no progress output (0)", 0},
  };
  int prc = st_cli_parse(argc, argv, opts, sizeof opts / sizeof opts[0], cmd,
                         "Renders z-depth, normals and confidence of every registered image with a trained field into "
                         "a COLMAP dense workspace D (images/, sparse/, stereo/) and Sea-thru maps in D/depth/.");
  if (prc >= 0) return prc;
  if ((prc = st_cli_check_water_contrast(cmd, min_contrast)) >= 0) return prc;
  if (!(opacity_threshold > 0 && opacity_threshold < 1) || !(kappa > 0) || num_threads < 0) {
    st_error_set(ST_ERR_ARG, "--opacity_threshold must be in (0,1), --confidence_kappa > 0, --num_threads >= 0");
    return st_cli_fail(cmd) + 1;
  }
  if (num_threads > 0) omp_set_num_threads((int)num_threads);

  st_field *field = NULL;
  st_occupancy *occ = NULL;
  st_model_state state;
  st_model m, um;
  memset(&m, 0, sizeof m);
  memset(&um, 0, sizeof um);
  char **names = NULL;
  size_t nnames = 0, nsel = 0;
  size_t *sel = NULL;
  st_image_bounds *bounds = NULL;
  st_depth_export *dx = NULL;
  int rc;
  char path[4600];

  if ((rc = st_path_join(path, sizeof path, model_path, "field.ckpt"))) goto fail;
  if (!st_path_exists(path)) {
    rc = st_error_set(ST_ERR_IO, "%s: no trained field (run `seathru train --output_path %s` first)", path, model_path);
    goto fail;
  }
  if ((rc = st_trained_load(path, &field, &occ, &state))) goto fail;
  if ((rc = st_norm_validate(&state.norm, path))) goto fail;
  char sparse[4600];
  if (input_path)
    snprintf(sparse, sizeof sparse, "%s", input_path);
  else if ((rc = st_path_join(sparse, sizeof sparse, model_path, "sparse")))
    goto fail;
  if ((rc = st_model_read(&m, sparse, ST_MODEL_AUTO)) || (rc = st_model_validate(&m, sparse))) goto fail;
  if (m.num_images == 0) {
    rc = st_error_set(ST_ERR_ARG, "%s: the model has no images", sparse);
    goto fail;
  }
  if ((rc = undistorted_model(&m, &um))) goto fail;

  sel = malloc(m.num_images * sizeof *sel);
  if (!sel) {
    rc = st_error_set(ST_ERR_NOMEM, "depth: out of memory");
    goto fail;
  }
  if (list_path) {
    if ((rc = st_read_name_list(list_path, &names, &nnames))) goto fail;
    char *seen = calloc(m.num_images, 1);
    if (!seen) {
      rc = st_error_set(ST_ERR_NOMEM, "depth: out of memory");
      goto fail;
    }
    for (size_t i = 0; i < nnames; i++) {
      int64_t j = st_model_find_image_by_name(&m, names[i]);
      if (j < 0) {
        free(seen);
        rc = st_error_set(ST_ERR_ARG, "%s: image '%s' is not in the model %s", list_path, names[i], sparse);
        goto fail;
      }
      if (!seen[j]) sel[nsel++] = (size_t)j, seen[j] = 1;
    }
    free(seen);
    if (nsel == 0) {
      rc = st_error_set(ST_ERR_ARG, "%s: no image names", list_path);
      goto fail;
    }
  } else {
    for (size_t i = 0; i < m.num_images; i++) sel[nsel++] = i;
  }

  /* near as in training (st_bounds_march_near); far open (the medium runs
   * to infinity) */
  bounds = malloc(m.num_images * sizeof *bounds);
  if (!bounds) {
    rc = st_error_set(ST_ERR_NOMEM, "depth: out of memory");
    goto fail;
  }
  int have_bounds = st_bounds_images(&m, NULL, bounds) == ST_OK;
  if (have_bounds)
    st_bounds_normalize(&state.norm, bounds, m.num_images);
  else
    st_error_clear();

  st_depth_export_opts xo;
  memset(&xo, 0, sizeof xo);
  st_depth_metric *mi = &xo.scale;
  if ((rc = metric_from_gt(&m, workspace, mi))) goto fail;
  if (metric && !mi->known) {
    rc = st_error_set(ST_ERR_ARG, "--metric 1 needs the true cameras: no usable %s",
                      workspace ? mi->source : "--workspace_path W with W/sparse_gt/0");
    goto fail;
  }
  xo.metric = metric;
  xo.opacity_threshold = opacity_threshold;
  xo.kappa = kappa;
  if (!quiet) {
    fprintf(stderr, "seathru depth: %zu of %zu images, field at iteration %lld, medium %s", nsel, m.num_images,
            (long long)state.iteration, st_medium_kind_name(state.medium_kind));
    if (mi->known)
      fprintf(stderr, ", %.6g m per model unit (%zu cameras, rms %.3g m)", mi->metres_per_unit, mi->num_cameras,
              mi->rms_m);
    fprintf(stderr, "\n");
  }

  if ((rc = st_depth_export_begin(&dx, output, &um, &xo))) goto fail;

  st_depth_config dc;
  st_depth_config_default(&dc);
  dc.opacity_threshold = (float)opacity_threshold;
  dc.kappa = (float)kappa;
  dc.min_contrast = (float)min_contrast;
  dc.medium_kind = state.medium_kind;
  dc.progress = !quiet;
  dc.tile_rays = 1024;
  double t_all = now_s();
  for (size_t k = 0; k < nsel; k++) {
    size_t i = sel[k];
    const st_image_rec *im = &um.images[i];
    const st_camera *pin = st_model_find_camera(&um, im->camera_id);
    float near = st_bounds_march_near(have_bounds ? &bounds[i] : NULL);
    double t0 = now_s();
    st_depth_view v, vm;
    st_camera mvs;
    st_depth_mvs_camera(pin, &mvs);
    if ((rc = st_depth_render_view(field, occ, &state.norm, pin, im, near, INFINITY, &dc, &v))) goto fail;
    /* the same view along COLMAP MVS's rays for stereo/ (st_depth_export.h) */
    if ((rc = st_depth_render_view(field, occ, &state.norm, &mvs, im, near, INFINITY, &dc, &vm))) {
      st_depth_view_free(&v);
      goto fail;
    }
    rc = st_depth_export_add(dx, i, v.rgb, v.depth, v.confidence, vm.depth);
    st_depth_view_free(&v);
    st_depth_view_free(&vm);
    if (rc) goto fail;
    st_depth_export_stats xs;
    st_depth_export_last(dx, &xs);
    if (!quiet)
      fprintf(stderr, "seathru depth: [%zu/%zu] %s %dx%d: valid %.1f%%, depth %.4g..%.4g (median %.4g) %s, %.1f s\n",
              k + 1, nsel, im->name, (int)pin->width, (int)pin->height, 100.0 * xs.valid_fraction, xs.min, xs.max,
              xs.median, metric ? "m" : "units", now_s() - t0);
  }
  rc = st_depth_export_commit(dx);
  dx = NULL;
  if (rc) goto fail;
  printf("depth of %zu images in %.1f s -> %s (COLMAP dense workspace; Sea-thru maps in %s/depth)\n", nsel,
         now_s() - t_all, output, output);
  st_field_free(field);
  st_occ_free(occ);
  st_model_free(&m);
  st_model_free(&um);
  st_free_name_list(names, nnames);
  free(sel);
  free(bounds);
  return 0;
fail:
  st_cli_fail(cmd);
  st_depth_export_abort(dx);
  st_field_free(field);
  st_occ_free(occ);
  st_model_free(&m);
  st_model_free(&um);
  if (names) st_free_name_list(names, nnames);
  free(sel);
  free(bounds);
  return 1;
}
