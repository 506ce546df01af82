/* Undistorted PINHOLE camera and remap tables (see st_undistort.h). */
#include "colmap_ext/st_undistort.h"

#include <math.h>
#include <stdlib.h>

#include "core/st_error.h"

void st_undistort_opts_default(st_undistort_opts *o) {
  o->blank_pixels = 0;
  o->min_scale = 0.2;
  o->max_scale = 2.0;
}

/* Undistorted pixel position of distorted pixel uv in the pinhole camera with
 * intrinsics (fx, fy, cx, cy); returns 0 if the ray misses the image plane. */
static int border_point(const st_camera *cam, double fx, double fy, double cx, double cy, double u, double v,
                        double out[2]) {
  const double uv[2] = {u, v};
  double d[3];
  st_error_clear();
  if (st_camera_unproject(cam, uv, d) || !(d[2] > 1e-9)) return 0;
  out[0] = fx * d[0] / d[2] + cx;
  out[1] = fy * d[1] / d[2] + cy;
  return 1;
}

int st_undistort_camera(const st_camera *cam, const st_undistort_opts *opts, st_camera *out) {
  int rc = st_camera_validate(cam, "undistort");
  if (rc) return rc;
  st_undistort_opts def;
  if (!opts) st_undistort_opts_default(&def), opts = &def;
  if (!(opts->blank_pixels >= 0 && opts->blank_pixels <= 1) || !(opts->min_scale > 0) ||
      !(opts->max_scale >= opts->min_scale) || !isfinite(opts->max_scale))
    return st_error_set(ST_ERR_ARG, "undistort: options blank_pixels %g (0..1), scale range [%g, %g] invalid",
                        opts->blank_pixels, opts->min_scale, opts->max_scale);
  double fx, fy, cx, cy;
  st_camera_intrinsics(cam, &fx, &fy, &cx, &cy);
  const double w = (double)cam->width, h = (double)cam->height;
  if (cam->model_id == ST_CAM_SIMPLE_PINHOLE || cam->model_id == ST_CAM_PINHOLE) {
    /* COLMAP 3.8 passes pinhole cameras through unchanged (the border rule
     * would crop a pixel through its half-pixel asymmetry). */
    st_camera o = {0};
    o.camera_id = cam->camera_id, o.model_id = ST_CAM_PINHOLE, o.width = cam->width, o.height = cam->height;
    o.params[0] = fx, o.params[1] = fy, o.params[2] = cx, o.params[3] = cy;
    *out = o;
    return ST_OK;
  }
  if (!(cx > 0 && cx < w && cy > 0 && cy < h))
    return st_error_set(ST_ERR_RANGE, "undistort: camera %u: principal point (%g, %g) outside the %gx%g image",
                        cam->camera_id, cx, cy, w, h);
  /* Innermost (tight) and outermost (loose) undistorted extent per border;
   * missing rays count as infinitely far out. */
  double left_in = -INFINITY, left_out = INFINITY, right_in = INFINITY, right_out = -INFINITY;
  double top_in = -INFINITY, top_out = INFINITY, bot_in = INFINITY, bot_out = -INFINITY;
  double p[2];
  /* Border pixel centres, as COLMAP samples them. */
  for (uint64_t j = 0; j < cam->height; j++) {
    const double v = (double)j + 0.5;
    if (border_point(cam, fx, fy, cx, cy, 0.5, v, p)) left_in = fmax(left_in, p[0]), left_out = fmin(left_out, p[0]);
    else left_out = -INFINITY;
    if (border_point(cam, fx, fy, cx, cy, w - 0.5, v, p))
      right_in = fmin(right_in, p[0]), right_out = fmax(right_out, p[0]);
    else right_out = INFINITY;
  }
  for (uint64_t i = 0; i < cam->width; i++) {
    const double u = (double)i + 0.5;
    if (border_point(cam, fx, fy, cx, cy, u, 0.5, p)) top_in = fmax(top_in, p[1]), top_out = fmin(top_out, p[1]);
    else top_out = -INFINITY;
    if (border_point(cam, fx, fy, cx, cy, u, h - 0.5, p)) bot_in = fmin(bot_in, p[1]), bot_out = fmax(bot_out, p[1]);
    else bot_out = INFINITY;
  }
  if (!(left_in < cx && right_in > cx && top_in < cy && bot_in > cy))
    return st_error_set(ST_ERR_RANGE, "undistort: camera %u (%s): image borders do not unproject around the principal point",
                        cam->camera_id, st_camera_model_name(cam->model_id));
  /* Ratio of old to new half-extent on each side, with COLMAP's exact
   * (slightly asymmetric: cx on the left, w - 0.5 - cx on the right)
   * formulas so the cameras match `colmap image_undistorter` to the bit; the
   * tight rule takes the side that shrinks most. */
  const double sx_tight = fmax(cx / (cx - left_in), (w - 0.5 - cx) / (right_in - cx));
  const double sy_tight = fmax(cy / (cy - top_in), (h - 0.5 - cy) / (bot_in - cy));
  const double sx_loose = fmin(cx / (cx - left_out), (w - 0.5 - cx) / (right_out - cx));
  const double sy_loose = fmin(cy / (cy - top_out), (h - 0.5 - cy) / (bot_out - cy));
  /* Scale of the new image relative to the old one: 1 / (shrink ratio). */
  const double b = opts->blank_pixels;
  double scale_x = 1.0 / (sx_loose * b + sx_tight * (1 - b));
  double scale_y = 1.0 / (sy_loose * b + sy_tight * (1 - b));
  if (!isfinite(scale_x) || !(scale_x > 0)) scale_x = opts->max_scale;
  if (!isfinite(scale_y) || !(scale_y > 0)) scale_y = opts->max_scale;
  scale_x = fmin(fmax(scale_x, opts->min_scale), opts->max_scale);
  scale_y = fmin(fmax(scale_y, opts->min_scale), opts->max_scale);
  if (!(scale_x * w <= 1e6 && scale_y * h <= 1e6))
    return st_error_set(ST_ERR_RANGE, "undistort: camera %u: undistorted size %gx%g exceeds 1000000", cam->camera_id,
                        scale_x * w, scale_y * h);
  st_camera o = {0};
  o.camera_id = cam->camera_id;
  o.model_id = ST_CAM_PINHOLE;
  o.width = (uint64_t)fmax(1.0, scale_x * w); /* truncation, as COLMAP */
  o.height = (uint64_t)fmax(1.0, scale_y * h);
  o.params[0] = fx;
  o.params[1] = fy;
  o.params[2] = cx * (double)o.width / w;
  o.params[3] = cy * (double)o.height / h;
  *out = o;
  return ST_OK;
}

int st_undistort_maps(const st_camera *src, const st_camera *dst, float *map_u, float *map_v) {
  int rc = st_camera_validate(src, "undistort source");
  if (!rc) rc = st_camera_validate(dst, "undistort target");
  if (rc) return rc;
  const size_t w = (size_t)dst->width, h = (size_t)dst->height;
  /* Rows are independent; the per-thread error message is not touched on
   * failure because unproject/project failures just mean "no source pixel". */
#pragma omp parallel for schedule(static) if (w * h > 65536)
  for (size_t j = 0; j < h; j++) {
    for (size_t i = 0; i < w; i++) {
      const double uv[2] = {(double)i + 0.5, (double)j + 0.5};
      double d[3], s[2];
      float mu = NAN, mv = NAN;
      if (st_camera_unproject(dst, uv, d) == ST_OK && st_camera_project(src, d, s) == ST_OK)
        mu = (float)s[0], mv = (float)s[1];
      map_u[j * w + i] = mu;
      map_v[j * w + i] = mv;
    }
  }
  st_error_clear();
  return ST_OK;
}
