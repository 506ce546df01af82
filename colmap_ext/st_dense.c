#include "colmap_ext/st_dense.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "core/st_fs.h"

/* COLMAP writes the header with `<<` of size_t values and '&' separators. */
int st_dense_write_array(const char *path, int64_t width, int64_t height, int channels, const float *data) {
  if (width <= 0 || height <= 0 || channels <= 0)
    return st_error_set(ST_ERR_ARG, "%s: bad array size %lldx%lldx%d", path, (long long)width, (long long)height,
                        channels);
  st_afile *f;
  int rc = st_afile_open(&f, path);
  if (rc) return rc;
  FILE *fp = st_afile_fp(f);
  fprintf(fp, "%lld&%lld&%d&", (long long)width, (long long)height, channels);
  size_t n = (size_t)width * (size_t)height * (size_t)channels;
  /* The format is little-endian float32, which is the host layout on every
   * platform seathru builds for (x86-64, aarch64). */
  if (fwrite(data, sizeof(float), n, fp) != n) {
    st_afile_abort(f);
    return st_error_set(ST_ERR_IO, "%s: write failed", path);
  }
  return st_afile_commit(f);
}

static int parse_dim(const uint8_t **p, const uint8_t *end, int64_t *out) {
  int64_t v = 0;
  int digits = 0;
  while (*p < end && **p >= '0' && **p <= '9') {
    if (v > (INT64_C(1) << 40)) return -1;
    v = v * 10 + (**p - '0');
    (*p)++;
    digits++;
  }
  if (!digits || *p >= end || **p != '&') return -1;
  (*p)++;
  *out = v;
  return 0;
}

int st_dense_parse_array(const uint8_t *buf, size_t len, const char *what, float **data, int64_t *width,
                         int64_t *height, int *channels) {
  *data = NULL;
  const uint8_t *p = buf, *end = buf + len;
  int64_t w, h, c;
  if (parse_dim(&p, end, &w) || parse_dim(&p, end, &h) || parse_dim(&p, end, &c))
    return st_error_set(ST_ERR_FORMAT, "%s: not a COLMAP array (expected header \"W&H&C&\")", what);
  if (w <= 0 || h <= 0 || c <= 0 || c > 64 || w > 1000000 || h > 1000000)
    return st_error_set(ST_ERR_FORMAT, "%s: implausible array size %lldx%lldx%lld", what, (long long)w, (long long)h,
                        (long long)c);
  size_t n = (size_t)w * (size_t)h * (size_t)c;
  size_t have = (size_t)(end - p);
  if (have != n * sizeof(float))
    return st_error_set(ST_ERR_FORMAT, "%s: header says %lldx%lldx%lld floats (%zu bytes) but %zu bytes follow", what,
                        (long long)w, (long long)h, (long long)c, n * sizeof(float), have);
  float *d = malloc(n * sizeof(float));
  if (!d) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", what);
  memcpy(d, p, n * sizeof(float));
  *data = d;
  *width = w;
  *height = h;
  *channels = (int)c;
  return ST_OK;
}

int st_dense_read_array(const char *path, float **data, int64_t *width, int64_t *height, int *channels) {
  uint8_t *buf;
  size_t len;
  int rc = st_read_file(path, &buf, &len);
  if (rc) return rc;
  rc = st_dense_parse_array(buf, len, path, data, width, height, channels);
  free(buf);
  return rc;
}

struct st_dense_writer {
  char final_dir[4096];
  char tmp_dir[4200];
  const st_model *model;
  uint8_t *added; /* per model image */
};

static int mkdir_for_file(const char *path) {
  char dir[8192];
  snprintf(dir, sizeof dir, "%s", path);
  char *slash = strrchr(dir, '/');
  if (!slash) return ST_OK;
  *slash = 0;
  return st_mkdirs(dir);
}

int st_dense_begin(st_dense_writer **out, const char *out_dir, const st_model *model) {
  *out = NULL;
  for (size_t i = 0; i < model->num_cameras; i++) {
    int id = model->cameras[i].model_id;
    if (id != ST_CAM_PINHOLE && id != ST_CAM_SIMPLE_PINHOLE)
      return st_error_set(ST_ERR_ARG, "%s: camera %u is %s; a dense workspace needs pinhole cameras (undistort first)",
                          out_dir, model->cameras[i].camera_id, st_camera_model_name(id));
  }
  st_dense_writer *w = calloc(1, sizeof *w);
  if (!w) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", out_dir);
  w->added = calloc(model->num_images ? model->num_images : 1, 1);
  if (!w->added) {
    free(w);
    return st_error_set(ST_ERR_NOMEM, "%s: out of memory", out_dir);
  }
  snprintf(w->final_dir, sizeof w->final_dir, "%s", out_dir);
  w->model = model;
  int rc = st_adir_open(out_dir, w->tmp_dir, sizeof w->tmp_dir);
  char p[4400];
  const char *sub[] = {"images", "sparse", "stereo/depth_maps", "stereo/normal_maps", "stereo/consistency_graphs"};
  for (size_t i = 0; rc == ST_OK && i < sizeof sub / sizeof *sub; i++) {
    snprintf(p, sizeof p, "%s/%s", w->tmp_dir, sub[i]);
    rc = st_mkdirs(p);
  }
  if (rc == ST_OK) {
    snprintf(p, sizeof p, "%s/sparse", w->tmp_dir);
    rc = st_model_write(model, p, ST_MODEL_BIN);
  }
  if (rc) {
    st_dense_abort(w);
    return rc;
  }
  *out = w;
  return ST_OK;
}

int st_dense_image_path(const st_dense_writer *w, size_t index, char *path, size_t cap) {
  if (index >= w->model->num_images) return st_error_set(ST_ERR_ARG, "dense workspace: image index %zu out of range", index);
  int n = snprintf(path, cap, "%s/images/%s", w->tmp_dir, w->model->images[index].name);
  if (n < 0 || (size_t)n >= cap) return st_error_set(ST_ERR_ARG, "dense workspace: path too long");
  return mkdir_for_file(path);
}

int st_dense_normals_from_depth(const st_camera *cam, const float *depth, float *normals) {
  const int64_t W = (int64_t)cam->width, H = (int64_t)cam->height;
  const size_t np = (size_t)W * (size_t)H;
  /* Back-projected points, so the normal is the cross product of the two
   * central-difference tangents of the surface itself. */
  double *pts = malloc(np * 3 * sizeof(double));
  if (!pts) return st_error_set(ST_ERR_NOMEM, "normals: out of memory");
  for (int64_t y = 0; y < H; y++)
    for (int64_t x = 0; x < W; x++) {
      size_t i = (size_t)(y * W + x);
      double uv[2] = {(double)x + 0.5, (double)y + 0.5}, d[3] = {0, 0, 1};
      float z = depth[i];
      if (z > 0 && st_camera_unproject(cam, uv, d) == ST_OK && d[2] > 0) {
        for (int k = 0; k < 3; k++) pts[3 * i + k] = d[k] * (double)z / d[2];
      } else {
        pts[3 * i] = pts[3 * i + 1] = pts[3 * i + 2] = NAN;
      }
    }
  for (int64_t y = 0; y < H; y++)
    for (int64_t x = 0; x < W; x++) {
      size_t i = (size_t)(y * W + x);
      double n[3] = {0, 0, 0};
      int64_t x0 = x > 0 ? x - 1 : x, x1 = x < W - 1 ? x + 1 : x;
      int64_t y0 = y > 0 ? y - 1 : y, y1 = y < H - 1 ? y + 1 : y;
      const double *a = pts + 3 * (y * W + x0), *b = pts + 3 * (y * W + x1);
      const double *c = pts + 3 * (y0 * W + x), *d = pts + 3 * (y1 * W + x);
      if (depth[i] > 0 && x0 != x1 && y0 != y1 && !isnan(a[0]) && !isnan(b[0]) && !isnan(c[0]) && !isnan(d[0])) {
        double tx[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
        double ty[3] = {d[0] - c[0], d[1] - c[1], d[2] - c[2]};
        n[0] = tx[1] * ty[2] - tx[2] * ty[1];
        n[1] = tx[2] * ty[0] - tx[0] * ty[2];
        n[2] = tx[0] * ty[1] - tx[1] * ty[0];
        double len = sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
        if (len > 0) {
          const double *p = pts + 3 * i;
          double s = (n[0] * p[0] + n[1] * p[1] + n[2] * p[2]) > 0 ? -1.0 / len : 1.0 / len;
          for (int k = 0; k < 3; k++) n[k] *= s;
        }
      }
      for (int k = 0; k < 3; k++) normals[(size_t)k * np + i] = (float)n[k];
    }
  free(pts);
  return ST_OK;
}

int st_dense_add_maps(st_dense_writer *w, size_t index, const float *depth, const float *normals) {
  if (index >= w->model->num_images) return st_error_set(ST_ERR_ARG, "dense workspace: image index %zu out of range", index);
  const st_image_rec *im = &w->model->images[index];
  const st_camera *cam = st_model_find_camera(w->model, im->camera_id);
  if (!cam) return st_error_set(ST_ERR_ARG, "dense workspace: image %s has no camera", im->name);
  const int64_t W = (int64_t)cam->width, H = (int64_t)cam->height;
  float *own = NULL;
  if (!normals) {
    own = malloc((size_t)W * (size_t)H * 3 * sizeof(float));
    if (!own) return st_error_set(ST_ERR_NOMEM, "dense workspace: out of memory");
    int rc = st_dense_normals_from_depth(cam, depth, own);
    if (rc) {
      free(own);
      return rc;
    }
    normals = own;
  }
  static const char *kinds[] = {"geometric", "photometric"};
  char path[4600];
  int rc = ST_OK;
  for (int k = 0; k < 2 && rc == ST_OK; k++) {
    snprintf(path, sizeof path, "%s/stereo/depth_maps/%s.%s.bin", w->tmp_dir, im->name, kinds[k]);
    rc = mkdir_for_file(path);
    if (!rc) rc = st_dense_write_array(path, W, H, 1, depth);
    snprintf(path, sizeof path, "%s/stereo/normal_maps/%s.%s.bin", w->tmp_dir, im->name, kinds[k]);
    if (!rc) rc = mkdir_for_file(path);
    if (!rc) rc = st_dense_write_array(path, W, H, 3, normals);
  }
  free(own);
  if (!rc) w->added[index] = 1;
  return rc;
}

int st_dense_commit(st_dense_writer *w) {
  /* fusion.cfg lists the images to fuse; patch-match.cfg lets a later
   * `colmap patch_match_stereo` pick its own source images. */
  size_t cap = 64, len = 0, plen = 0, pcap = 64;
  for (size_t i = 0; i < w->model->num_images; i++) cap += strlen(w->model->images[i].name) + 2;
  pcap = cap * 2 + 32 * w->model->num_images;
  char *fusion = malloc(cap), *pm = malloc(pcap);
  int rc = ST_OK;
  if (!fusion || !pm) rc = st_error_set(ST_ERR_NOMEM, "dense workspace: out of memory");
  size_t nadded = 0;
  for (size_t i = 0; rc == ST_OK && i < w->model->num_images; i++) {
    if (!w->added[i]) continue;
    nadded++;
    len += (size_t)snprintf(fusion + len, cap - len, "%s\n", w->model->images[i].name);
    plen += (size_t)snprintf(pm + plen, pcap - plen, "%s\n__auto__, 20\n", w->model->images[i].name);
  }
  if (rc == ST_OK && nadded == 0) rc = st_error_set(ST_ERR_STATE, "%s: no depth maps were added", w->final_dir);
  char path[4400];
  if (rc == ST_OK) {
    snprintf(path, sizeof path, "%s/stereo/fusion.cfg", w->tmp_dir);
    rc = st_write_file_atomic(path, fusion, len);
  }
  if (rc == ST_OK) {
    snprintf(path, sizeof path, "%s/stereo/patch-match.cfg", w->tmp_dir);
    rc = st_write_file_atomic(path, pm, plen);
  }
  free(fusion);
  free(pm);
  if (rc == ST_OK) rc = st_adir_commit(w->tmp_dir, w->final_dir);
  if (rc) st_adir_abort(w->tmp_dir);
  free(w->added);
  free(w);
  return rc;
}

void st_dense_abort(st_dense_writer *w) {
  if (!w) return;
  st_adir_abort(w->tmp_dir);
  free(w->added);
  free(w);
}
