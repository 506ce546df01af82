/* Depth products on disk (colmap_ext/st_depth_export.h). */
#include "colmap_ext/st_depth_export.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "colmap_ext/st_dense.h"
#include "colmap_ext/st_image.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_json.h"

static int cmp_float(const void *a, const void *b) {
  float x = *(const float *)a, y = *(const float *)b;
  return (x > y) - (x < y);
}

int st_depth_range_of(const float *depth, size_t n, st_depth_range *r) {
  memset(r, 0, sizeof *r);
  r->total = n;
  float *v = malloc((n ? n : 1) * sizeof(float));
  if (!v) return st_error_set(ST_ERR_NOMEM, "depth range: out of memory");
  size_t k = 0;
  for (size_t i = 0; i < n; i++)
    if (depth[i] > 0 && isfinite(depth[i])) v[k++] = depth[i];
  r->valid = k;
  r->valid_fraction = n ? (double)k / (double)n : 0.0;
  if (k) {
    qsort(v, k, sizeof(float), cmp_float);
    r->min = v[0];
    r->max = v[k - 1];
    /* the middle order statistic, or the mean of the two middle ones */
    r->median = k % 2 ? (double)v[k / 2] : 0.5 * ((double)v[k / 2 - 1] + (double)v[k / 2]);
  }
  free(v);
  return ST_OK;
}

double st_depth_png16_step(double max_depth) { return max_depth > 0 && isfinite(max_depth) ? max_depth / 65535.0 : 1.0; }

void st_depth_png16_encode(const float *depth, size_t n, double step, float *out) {
  for (size_t i = 0; i < n; i++) {
    double z = depth[i];
    long code = 0;
    if (z > 0 && isfinite(z)) {
      double q = floor(z / step + 0.5);
      /* a valid depth never encodes as 0, which means "no depth" */
      code = q < 1 ? 1 : (q > 65535 ? 65535 : (long)q);
    }
    out[i] = (float)code / 65535.0f;
  }
}

typedef struct {
  size_t index;
  int width, height;
  st_depth_range r;
  double step, mean_confidence;
} view_summary;

struct st_depth_export {
  st_dense_writer *dw;
  const st_model *model;
  st_depth_export_opts opts;
  double unit_scale;
  char root[4600]; /* the temporary workspace */
  view_summary *views;
  size_t nviews;
};

/* "sub/img_01.png" -> "sub/img_01": the folder part is kept so two images
 * with the same file name in different folders do not collide. */
static void name_stem(const char *name, char *dst, size_t cap) {
  snprintf(dst, cap, "%s", name);
  char *slash = strrchr(dst, '/');
  char *dot = strrchr(dst, '.');
  if (dot && (!slash || dot > slash + 1)) *dot = '\0';
}

static int mkdir_parent(const char *path) {
  char d[4800];
  snprintf(d, sizeof d, "%s", path);
  char *s = strrchr(d, '/');
  if (!s) return ST_OK;
  *s = '\0';
  return st_mkdirs(d);
}

/* root/depth/STEM.SUFFIX; ST_ERR_ARG when it does not fit. */
static int depth_path(char *dst, size_t cap, const char *root, const char *stem, const char *suffix) {
  int n = snprintf(dst, cap, "%s/depth/%s%s", root, stem, suffix);
  if (n < 0 || (size_t)n >= cap) return st_error_set(ST_ERR_ARG, "depth export: path too long for %s", stem);
  return ST_OK;
}

static const char *units_of(const st_depth_export *x) { return x->opts.metric ? "metres" : "COLMAP model units"; }

int st_depth_export_begin(st_depth_export **out, const char *out_dir, const st_model *model,
                          const st_depth_export_opts *opts) {
  *out = NULL;
  if (opts->metric && !(opts->scale.known && opts->scale.metres_per_unit > 0))
    return st_error_set(ST_ERR_ARG, "%s: metric depth maps need a known metric scale", out_dir);
  if (model->num_images == 0) return st_error_set(ST_ERR_ARG, "%s: the model has no images", out_dir);
  st_depth_export *x = calloc(1, sizeof *x);
  if (x) x->views = calloc(model->num_images, sizeof *x->views);
  if (!x || !x->views) {
    if (x) free(x);
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", out_dir);
  }
  x->model = model;
  x->opts = *opts;
  x->unit_scale = opts->metric ? opts->scale.metres_per_unit : 1.0;
  int rc = st_dense_begin(&x->dw, out_dir, model);
  /* the dense workspace's temporary root, so depth/ is committed with it */
  if (!rc) rc = st_dense_image_path(x->dw, 0, x->root, sizeof x->root);
  if (rc) {
    st_depth_export_abort(x);
    return rc;
  }
  x->root[strlen(x->root) - strlen(model->images[0].name) - strlen("/images/")] = '\0';
  char p[4800];
  snprintf(p, sizeof p, "%s/depth", x->root);
  if ((rc = st_mkdirs(p))) {
    st_depth_export_abort(x);
    return rc;
  }
  *out = x;
  return ST_OK;
}

static int write_float_tiff(const char *path, int w, int h, int ch, float *data) {
  st_image img = {.width = w, .height = h, .channels = ch, .pixels = data};
  int rc = mkdir_parent(path);
  return rc ? rc : st_image_write_tiff_float(path, &img);
}

static int write_sidecar(const char *path, const char *name, double step, const char *units) {
  st_json_writer w;
  st_jw_init(&w, 1);
  st_jw_begin_object(&w);
  st_jw_kv_string(&w, "image", name);
  st_jw_kv_string(&w, "decode", "depth = png_value * png16_step; png_value 0 = no depth");
  st_jw_kv_number(&w, "png16_step", step);
  st_jw_kv_string(&w, "units", units);
  st_jw_kv_string(&w, "depth", "z-depth along the optical axis");
  st_jw_end_object(&w);
  int rc = st_jw_write_file(&w, path);
  st_jw_free(&w);
  return rc;
}

void st_depth_mvs_camera(const st_camera *pin, st_camera *out) {
  *out = *pin;
  /* u = f x + c + 0.5 puts the centre of pixel (col, row), u = col + 0.5,
   * on the ray x = (col - c) / f that COLMAP's MVS uses */
  if (pin->model_id == ST_CAM_SIMPLE_PINHOLE)
    out->params[1] += 0.5, out->params[2] += 0.5;
  else
    out->params[2] += 0.5, out->params[3] += 0.5;
}

int st_depth_export_add(st_depth_export *x, size_t index, const float *rgb, const float *depth,
                        const float *confidence, const float *mvs_depth) {
  if (index >= x->model->num_images) return st_error_set(ST_ERR_ARG, "depth export: image index %zu out of range", index);
  const st_image_rec *im = &x->model->images[index];
  const st_camera *pin = st_model_find_camera(x->model, im->camera_id);
  if (!pin) return st_error_set(ST_ERR_ARG, "depth export: image %s has no camera", im->name);
  const int W = (int)pin->width, H = (int)pin->height;
  const size_t np = (size_t)W * (size_t)H;
  char path[4800], stem[4200];
  name_stem(im->name, stem, sizeof stem);
  int rc = ST_OK;
  float *normals = malloc(3 * np * sizeof(float)), *tmp = malloc(3 * np * sizeof(float));
  float *d = malloc(np * sizeof(float)), *conf = malloc(np * sizeof(float)), *md = malloc(np * sizeof(float));
  if (!normals || !tmp || !d || !conf || !md) {
    rc = st_error_set(ST_ERR_NOMEM, "depth export: out of memory");
    goto done;
  }
  for (size_t p = 0; p < np; p++) {
    float z = depth[p];
    d[p] = z > 0 && isfinite(z) ? z : 0.0f;
    float c = confidence ? confidence[p] : 1.0f;
    conf[p] = d[p] > 0 ? (c > 0 ? (c < 1 ? c : 1) : 0) : 0.0f;
    float zm = mvs_depth ? mvs_depth[p] : z;
    md[p] = zm > 0 && isfinite(zm) ? zm : 0.0f;
  }
  if (rgb) {
    /* colour as the camera saw it (with the water), 8-bit sRGB, under the
     * image's own name so COLMAP finds it */
    for (size_t p = 0; p < np; p++)
      for (int c = 0; c < 3; c++) tmp[3 * p + (size_t)c] = rgb[(size_t)c * np + p];
    st_image col = {.width = W, .height = H, .channels = 3, .pixels = tmp};
    if ((rc = st_dense_image_path(x->dw, index, path, sizeof path)) || (rc = st_image_write_png8(path, &col)))
      goto done;
  }
  st_camera mvs;
  st_depth_mvs_camera(pin, &mvs);
  if ((rc = st_dense_normals_from_depth(mvs_depth ? &mvs : pin, md, normals))) goto done;
  if ((rc = st_dense_add_maps(x->dw, index, md, normals))) goto done;
  if ((rc = st_dense_normals_from_depth(pin, d, normals))) goto done;

  if (x->unit_scale != 1.0)
    for (size_t p = 0; p < np; p++) d[p] = (float)(d[p] * x->unit_scale);
  view_summary *s = &x->views[x->nviews];
  memset(s, 0, sizeof *s);
  s->index = index;
  s->width = W;
  s->height = H;
  if ((rc = st_depth_range_of(d, np, &s->r))) goto done;
  double cs = 0;
  for (size_t p = 0; p < np; p++) cs += conf[p];
  s->mean_confidence = np ? cs / (double)np : 0;
  if ((rc = depth_path(path, sizeof path, x->root, stem, ".tiff")) || (rc = write_float_tiff(path, W, H, 1, d))) goto done;
  if ((rc = depth_path(path, sizeof path, x->root, stem, ".confidence.tiff")) || (rc = write_float_tiff(path, W, H, 1, conf))) goto done;
  s->step = st_depth_png16_step(s->r.max);
  st_depth_png16_encode(d, np, s->step, tmp);
  st_image png = {.width = W, .height = H, .channels = 1, .pixels = tmp};
  if ((rc = depth_path(path, sizeof path, x->root, stem, ".png")) || (rc = st_image_write_png16(path, &png))) goto done;
  if ((rc = depth_path(path, sizeof path, x->root, stem, ".png.json")) || (rc = write_sidecar(path, im->name, s->step, units_of(x)))) goto done;
  for (size_t p = 0; p < np; p++)
    for (int c = 0; c < 3; c++) tmp[3 * p + (size_t)c] = normals[(size_t)c * np + p];
  st_image nimg = {.width = W, .height = H, .channels = 3, .pixels = tmp};
  if ((rc = depth_path(path, sizeof path, x->root, stem, ".normals.exr")) || (rc = st_image_write_exr(path, &nimg, 0))) goto done;
  x->nviews++;
done:
  free(normals);
  free(tmp);
  free(d);
  free(conf);
  free(md);
  if (rc) st_error_wrap(rc, "%s", im->name);
  return rc;
}

void st_depth_export_last(const st_depth_export *x, st_depth_export_stats *s) {
  memset(s, 0, sizeof *s);
  if (!x->nviews) return;
  const view_summary *v = &x->views[x->nviews - 1];
  s->min = v->r.min, s->max = v->r.max, s->median = v->r.median;
  s->valid_fraction = v->r.valid_fraction, s->png16_step = v->step;
}

static int write_ranges(const st_depth_export *x, const char *path) {
  const st_depth_export_opts *o = &x->opts;
  st_json_writer w;
  st_jw_init(&w, 1);
  st_jw_begin_object(&w);
  st_jw_kv_string(&w, "depth", "z-depth along the optical axis of the undistorted PINHOLE camera (D/sparse), 0 = no surface");
  st_jw_kv_string(&w, "units", units_of(x));
  st_jw_kv_number(&w, "opacity_threshold", o->opacity_threshold);
  st_jw_kv_number(&w, "kappa", o->kappa);
  st_jw_kv_string(&w, "confidence", "opacity / (1 + (spread / (kappa * depth))^2), 0 where depth = 0");
  st_jw_kv_string(&w, "png16", "depth = png_value * png16_step (per image); png_value 0 = no depth");
  st_jw_key(&w, "metric");
  if (o->scale.known) {
    st_jw_begin_object(&w);
    st_jw_kv_string(&w, "source", o->scale.source);
    st_jw_kv_number(&w, "metres_per_unit", o->scale.metres_per_unit);
    st_jw_kv_numbers(&w, "R", o->scale.R, 9);
    st_jw_kv_numbers(&w, "t", o->scale.t, 3);
    st_jw_kv_string(&w, "convention", "x_metric = metres_per_unit * R * x_model + t (camera centres, Umeyama)");
    st_jw_kv_number(&w, "rms_m", o->scale.rms_m);
    st_jw_kv_int(&w, "num_cameras", (int64_t)o->scale.num_cameras);
    st_jw_kv_bool(&w, "applied", o->metric);
    st_jw_end_object(&w);
  } else {
    st_jw_null(&w);
  }
  st_jw_key(&w, "images");
  st_jw_begin_array(&w);
  for (size_t i = 0; i < x->nviews; i++) {
    const view_summary *s = &x->views[i];
    char stem[4200];
    name_stem(x->model->images[s->index].name, stem, sizeof stem);
    st_jw_begin_object(&w);
    st_jw_kv_string(&w, "name", x->model->images[s->index].name);
    st_jw_kv_string(&w, "stem", stem);
    st_jw_kv_int(&w, "width", s->width);
    st_jw_kv_int(&w, "height", s->height);
    st_jw_kv_number(&w, "min", s->r.min);
    st_jw_kv_number(&w, "max", s->r.max);
    st_jw_kv_number(&w, "median", s->r.median);
    st_jw_kv_number(&w, "valid_fraction", s->r.valid_fraction);
    st_jw_kv_number(&w, "mean_confidence", s->mean_confidence);
    st_jw_kv_number(&w, "png16_step", s->step);
    st_jw_end_object(&w);
  }
  st_jw_end_array(&w);
  st_jw_end_object(&w);
  int rc = st_jw_write_file(&w, path);
  st_jw_free(&w);
  return rc;
}

int st_depth_export_commit(st_depth_export *x) {
  char path[4800];
  snprintf(path, sizeof path, "%s/depth/ranges.json", x->root);
  int rc = write_ranges(x, path);
  if (rc) {
    st_depth_export_abort(x);
    return rc;
  }
  rc = st_dense_commit(x->dw);
  free(x->views);
  free(x);
  return rc;
}

void st_depth_export_abort(st_depth_export *x) {
  if (!x) return;
  st_dense_abort(x->dw);
  free(x->views);
  free(x);
}
