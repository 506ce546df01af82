#include "colmap_ext/st_dataset.h"

#include "core/st_error.h"
#include "core/st_fs.h"

#include <ctype.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "colmap_ext/st_pixel_cache.h"
#include "colmap_ext/st_pixels.h"

#include <errno.h>
#include <sys/stat.h>

struct st_dataset {
  st_model model;
  st_dataset_norm norm;
  int encoding;
  size_t n_train, n_test;
  size_t *train_idx, *test_idx; /* model image indices */
  uint8_t *is_test;             /* per model image */
  uint64_t *pix_offset;         /* n_train + 1 cumulative pixel counts of the training views */
  st_pixels *pixels;            /* the loaded images held in memory */
  st_pixel_cache *cache;        /* training views on disk (cache image v = training view v), or NULL */
  int cache_reused;             /* the cache was a kept file, not built by this load */
  size_t rays_per_tile;         /* disk-backed batches: rays drawn inside each chosen tile */
  size_t *store_idx;            /* per model image: index in pixels, SIZE_MAX when not loaded */
  float *near, *far;            /* per model image */
  double scene_depth;           /* median over images of sqrt(near * far) of the SfM depths (normalised) */
  uint64_t signature;
  /* SfM observations in the training views (st_dataset_sample_sfm): view v,
   * model point index, pixel y * width + x holding the keypoint */
  size_t n_obs;
  uint32_t *obs_view, *obs_point, *obs_pixel;
};

void st_dataset_config_default(st_dataset_config *c) {
  memset(c, 0, sizeof *c);
  c->image_encoding = ST_ENC_AUTO;
  c->load_train = 1;
}

/* ---- name lists ---- */

void st_free_name_list(char **names, size_t n) {
  if (!names) return;
  for (size_t i = 0; i < n; i++) free(names[i]);
  free(names);
}

int st_read_name_list(const char *path, char ***names, size_t *n) {
  *names = NULL;
  *n = 0;
  uint8_t *buf;
  size_t len;
  int rc = st_read_file(path, &buf, &len);
  if (rc) return rc;
  char **out = NULL;
  size_t cnt = 0, cap = 0;
  char *p = (char *)buf, *end = (char *)buf + len;
  while (p < end) {
    char *nl = memchr(p, '\n', (size_t)(end - p));
    char *le = nl ? nl : end;
    char *a = p, *b = le;
    while (a < b && isspace((unsigned char)*a)) a++;
    while (b > a && isspace((unsigned char)b[-1])) b--;
    if (b > a && *a != '#') {
      if (cnt == cap) {
        cap = cap ? 2 * cap : 16;
        char **nn = realloc(out, cap * sizeof *nn);
        if (!nn) goto nomem;
        out = nn;
      }
      out[cnt] = malloc((size_t)(b - a) + 1);
      if (!out[cnt]) goto nomem;
      memcpy(out[cnt], a, (size_t)(b - a));
      out[cnt][b - a] = 0;
      cnt++;
    }
    p = nl ? nl + 1 : end;
  }
  free(buf);
  *names = out;
  *n = cnt;
  return ST_OK;
nomem:
  st_free_name_list(out, cnt);
  free(buf);
  return st_error_set(ST_ERR_NOMEM, "%s: out of memory", path);
}

/* ---- batches ---- */

void st_ray_batch_init(st_ray_batch *b) { memset(b, 0, sizeof *b); }

void st_ray_batch_free(st_ray_batch *b) {
  free(b->ox), free(b->oy), free(b->oz), free(b->dx), free(b->dy), free(b->dz);
  free(b->near), free(b->far), free(b->rgb), free(b->cam_z), free(b->image), free(b->pixel);
  memset(b, 0, sizeof *b);
}

int st_ray_batch_reserve(st_ray_batch *b, size_t n) {
  if (n <= b->cap) return ST_OK;
  st_ray_batch nb;
  memset(&nb, 0, sizeof nb);
  float **fs[] = {&nb.ox, &nb.oy, &nb.oz, &nb.dx, &nb.dy, &nb.dz, &nb.near, &nb.far, &nb.cam_z};
  int ok = 1;
  for (size_t i = 0; i < sizeof fs / sizeof fs[0]; i++) ok &= (*fs[i] = malloc(n * sizeof(float))) != NULL;
  ok &= (nb.rgb = malloc(3 * n * sizeof(float))) != NULL;
  ok &= (nb.image = malloc(n * sizeof(uint32_t))) != NULL;
  ok &= (nb.pixel = malloc(n * sizeof(uint32_t))) != NULL;
  if (!ok) {
    st_ray_batch_free(&nb);
    return st_error_set(ST_ERR_NOMEM, "ray batch of %zu rays: out of memory", n);
  }
  st_ray_batch_free(b);
  *b = nb;
  b->cap = n;
  return ST_OK;
}

/* A batch's per-ray arrays (everything that moves with a ray): 12 float
 * arrays (rgb as its three planes) and 2 uint32 arrays; one list, so a new
 * field cannot be forgotten by one of the functions that move rays. */
enum { BATCH_NF = 12, BATCH_NU = 2 };
static void batch_arrays(st_ray_batch *b, float *fs[BATCH_NF], uint32_t *us[BATCH_NU]) {
  float *f[BATCH_NF] = {b->ox,  b->oy,  b->oz,     b->dx,  b->dy,           b->dz,
                        b->near, b->far, b->cam_z, b->rgb, b->rgb + b->cap, b->rgb + 2 * b->cap};
  memcpy(fs, f, sizeof f);
  us[0] = b->image, us[1] = b->pixel;
}

/* Rays [from, n) in a random order (Fisher-Yates, deterministic in rng):
 * the batch is generated grouped by view or tile, and a consumer that keeps
 * a prefix (the trainer under its sample budget) must drop a random subset,
 * not the last views. */
int st_ray_batch_shuffle(st_ray_batch *b, st_rng *rng, size_t from) {
  if (from >= b->n) return ST_OK;
  const size_t m = b->n - from;
  if (m > UINT32_MAX) return st_error_set(ST_ERR_ARG, "ray batch shuffle: %zu rays", m);
  uint32_t *perm = malloc(m * sizeof *perm), *tmp = malloc(m * sizeof *tmp);
  if (!perm || !tmp) {
    free(perm), free(tmp);
    return st_error_set(ST_ERR_NOMEM, "ray batch shuffle of %zu rays: out of memory", m);
  }
  for (size_t i = 0; i < m; i++) perm[i] = (uint32_t)i;
  for (size_t i = m - 1; i > 0; i--) {
    size_t j = st_rng_below(rng, (uint32_t)(i + 1));
    uint32_t x = perm[i];
    perm[i] = perm[j], perm[j] = x;
  }
  /* floats and uint32 are both 4 bytes: one gather buffer for every array */
  float *fs[BATCH_NF];
  uint32_t *us[BATCH_NU];
  batch_arrays(b, fs, us);
  for (size_t a = 0; a < BATCH_NF; a++) {
    float *f = fs[a] + from, *t = (float *)(void *)tmp;
    for (size_t i = 0; i < m; i++) t[i] = f[perm[i]];
    memcpy(f, t, m * sizeof *f);
  }
  for (size_t a = 0; a < BATCH_NU; a++) {
    uint32_t *u = us[a] + from;
    for (size_t i = 0; i < m; i++) tmp[i] = u[perm[i]];
    memcpy(u, tmp, m * sizeof *u);
  }
  free(perm), free(tmp);
  return ST_OK;
}

/* ---- rays ---- */

/* Fills rays [k0, k0+n) of `out` for pixels (pix[i] row-major) of one view. */
static void view_rays(const st_camera *cam, const st_image_rec *im, const st_dataset_norm *norm, size_t n,
                      const uint32_t *pix, uint64_t pix0, float near, float far, st_ray_batch *out, size_t k0) {
  double R[9], C[3];
  st_quat_to_rotmat(im->qvec, R);
  st_image_center(im, C);
  double on[3];
  st_norm_apply_point(norm, C, on);
  float o[3] = {(float)on[0], (float)on[1], (float)on[2]};
  uint64_t w = cam->width;
  float *u = out->dx + k0, *v = out->dy + k0; /* reuse as scratch, overwritten below */
  for (size_t i = 0; i < n; i++) {
    uint64_t p = pix ? pix[i] : pix0 + i;
    u[i] = (float)(p % w) + 0.5f;
    v[i] = (float)(p / w) + 0.5f;
  }
  float *cx = out->ox + k0, *cy = out->oy + k0, *cz = out->cam_z + k0;
  st_camera_unproject_batch(cam, n, u, v, cx, cy, cz);
  for (size_t i = 0; i < n; i++) {
    double dc[3] = {cx[i], cy[i], cz[i]};
    double nn = sqrt(dc[0] * dc[0] + dc[1] * dc[1] + dc[2] * dc[2]);
    double dw[3] = {0, 0, 0};
    if (isfinite(nn) && nn > 0) {
      for (int k = 0; k < 3; k++) dc[k] /= nn;
      /* camera -> world: d_w = R^T d_c, then into the normalised axes */
      double dwc[3];
      for (int k = 0; k < 3; k++) dwc[k] = R[0 * 3 + k] * dc[0] + R[1 * 3 + k] * dc[1] + R[2 * 3 + k] * dc[2];
      st_norm_apply_dir(norm, dwc, dw);
    } else {
      dc[2] = 0;
    }
    out->dx[k0 + i] = (float)dw[0];
    out->dy[k0 + i] = (float)dw[1];
    out->dz[k0 + i] = (float)dw[2];
    out->cam_z[k0 + i] = (float)dc[2];
    out->ox[k0 + i] = o[0];
    out->oy[k0 + i] = o[1];
    out->oz[k0 + i] = o[2];
    out->near[k0 + i] = near;
    out->far[k0 + i] = far;
    out->pixel[k0 + i] = (uint32_t)(pix ? pix[i] : pix0 + i);
  }
}

int st_rays_for_view(const st_camera *cam, const st_image_rec *im, const st_dataset_norm *norm, uint64_t pix0,
                     size_t n, float near, float far, st_ray_batch *out) {
  if (pix0 + n > cam->width * cam->height)
    return st_error_set(ST_ERR_ARG, "image %s: pixels [%llu, %llu) outside %llux%llu", im->name,
                        (unsigned long long)pix0, (unsigned long long)(pix0 + n), (unsigned long long)cam->width,
                        (unsigned long long)cam->height);
  int rc = st_ray_batch_reserve(out, n);
  if (rc) return rc;
  view_rays(cam, im, norm, n, NULL, pix0, near, far, out, 0);
  for (size_t i = 0; i < n; i++) out->image[i] = 0;
  out->n = n;
  return ST_OK;
}

/* A tile a disk-backed batch draws: the uniform global pixel id that chose
 * it, and how many rays it gets. */
typedef struct {
  uint64_t id;
  uint32_t rays;
} tile_draw;

static int cmp_tile_draw(const void *a, const void *b) {
  uint64_t x = ((const tile_draw *)a)->id, y = ((const tile_draw *)b)->id;
  return x < y ? -1 : x > y;
}

static uint64_t draw_pixel_id(st_rng *rng, uint64_t total) {
  uint64_t r = ((uint64_t)st_rng_u32(rng) << 32) | st_rng_u32(rng);
  /* multiply-shift on 64 bits: (r * total) >> 64, bias < total / 2^64 */
  return (uint64_t)(((unsigned __int128)r * total) >> 64);
}

/* Disk-backed batches.  A tile is chosen by a uniform pixel id in a tile-
 * major numbering (st_pixel_tile_of_index), i.e. with probability
 * valid(t) / total, and its rays are uniform over its valid(t) pixels, so
 * every ray is uniform over all training pixels.  The remainder of n goes
 * to the last tile drawn, which is a random one (not the last in sorted
 * order, which would shortchange high ids).  Tiles are sorted by id, so
 * rays of one view are generated together and the file is read in order. */
static int sample_tiles(const st_dataset *d, st_rng *rng, size_t n, st_ray_batch *out) {
  const uint64_t total = d->pix_offset[d->n_train];
  const size_t per = d->rays_per_tile, nt = (n + per - 1) / per;
  tile_draw *td = malloc((nt ? nt : 1) * sizeof *td);
  uint32_t *pix = malloc((n ? n : 1) * 4 * sizeof *pix); /* pixel | x | y | view */
  if (!td || !pix) {
    free(td), free(pix);
    return st_error_set(ST_ERR_NOMEM, "ray batch: out of memory");
  }
  uint32_t *xs = pix + n, *ys = pix + 2 * n, *vs = pix + 3 * n;
  for (size_t j = 0; j < nt; j++) {
    td[j].id = draw_pixel_id(rng, total);
    td[j].rays = (uint32_t)(j + 1 < nt ? per : n - (nt - 1) * per);
  }
  qsort(td, nt, sizeof *td, cmp_tile_draw);
  int rc = ST_OK;
  size_t k = 0, v = 0;
  for (size_t j = 0; j < nt && !rc;) {
    while (td[j].id >= d->pix_offset[v + 1]) v++;
    size_t mi = d->train_idx[v];
    const st_image_rec *im = &d->model.images[mi];
    const st_camera *cam = st_model_find_camera(&d->model, im->camera_id);
    const size_t k0 = k;
    for (; j < nt && td[j].id < d->pix_offset[v + 1]; j++) {
      uint32_t x0, y0, tw, th;
      st_pixel_tile_of_index((int64_t)cam->width, (int64_t)cam->height, td[j].id - d->pix_offset[v], &x0, &y0, &tw,
                             &th);
      for (uint32_t r = 0; r < td[j].rays; r++, k++) {
        uint32_t q = st_rng_below(rng, tw * th);
        xs[k] = x0 + q % tw;
        ys[k] = y0 + q / tw;
        pix[k] = ys[k] * (uint32_t)cam->width + xs[k];
        out->image[k] = (uint32_t)mi;
      }
    }
    view_rays(cam, im, &d->norm, k - k0, pix + k0, 0, d->near[mi], d->far[mi], out, k0);
    /* the cache numbers training views as the dataset does: image v is view v */
    for (size_t i = k0; i < k; i++) vs[i] = (uint32_t)v;
    rc = st_pixel_cache_gather(d->cache, k - k0, vs + k0, xs + k0, ys + k0, out->rgb + k0, out->rgb + out->cap + k0,
                               out->rgb + 2 * out->cap + k0);
  }
  free(td);
  free(pix);
  if (rc) return rc;
  out->n = n;
  return ST_OK;
}

int st_dataset_sample_batch(const st_dataset *d, st_rng *rng, size_t n, st_ray_batch *out) {
  if (d->n_train == 0 || !d->pix_offset[d->n_train])
    return st_error_set(ST_ERR_STATE, "dataset: no training pixels");
  int rc = st_ray_batch_reserve(out, n);
  if (rc) return rc;
  if (d->cache) return (rc = sample_tiles(d, rng, n, out)) ? rc : st_ray_batch_shuffle(out, rng, 0);
  uint64_t total = d->pix_offset[d->n_train];
  /* Draw pixel ids in the global training-pixel index space (uniform over
   * pixels, so a larger image gets proportionally more rays), then sort them
   * by image so rays of one view are generated together. */
  uint64_t *ids = malloc(n * sizeof *ids);
  uint32_t *pix = malloc(n * sizeof *pix);
  if (!ids || !pix) {
    free(ids), free(pix);
    return st_error_set(ST_ERR_NOMEM, "ray batch: out of memory");
  }
  for (size_t i = 0; i < n; i++) {
    uint64_t r = ((uint64_t)st_rng_u32(rng) << 32) | st_rng_u32(rng);
    /* multiply-shift on 64 bits: (r * total) >> 64, bias < total / 2^64 */
    ids[i] = (uint64_t)(((unsigned __int128)r * total) >> 64);
  }
  /* counting by view keeps the draw order within a view (deterministic) */
  size_t k = 0;
  for (size_t v = 0; v < d->n_train; v++) {
    uint64_t lo = d->pix_offset[v], hi = d->pix_offset[v + 1];
    size_t k0 = k;
    for (size_t i = 0; i < n; i++)
      if (ids[i] >= lo && ids[i] < hi) pix[k++] = (uint32_t)(ids[i] - lo);
    if (k == k0) continue;
    size_t mi = d->train_idx[v];
    const st_image_rec *im = &d->model.images[mi];
    const st_camera *cam = st_model_find_camera(&d->model, im->camera_id);
    view_rays(cam, im, &d->norm, k - k0, pix + k0, 0, d->near[mi], d->far[mi], out, k0);
    for (size_t i = k0; i < k; i++) {
      out->image[i] = (uint32_t)mi;
      float rgb[3];
      int64_t w = (int64_t)cam->width;
      st_pixels_get(d->pixels, d->store_idx[mi], pix[i] % w, pix[i] / w, rgb);
      for (int c = 0; c < 3; c++) out->rgb[(size_t)c * out->cap + i] = rgb[c];
    }
  }
  free(ids);
  free(pix);
  out->n = n;
  return st_ray_batch_shuffle(out, rng, 0);
}

size_t st_dataset_num_sfm(const st_dataset *d) { return d->n_obs; }

int st_dataset_sample_sfm(const st_dataset *d, st_rng *rng, size_t n, st_ray_batch *out, float *target_t) {
  if (!d->n_obs) return st_error_set(ST_ERR_STATE, "dataset: no SfM observations in the training views");
  const size_t old = out->n;
  if (n > out->cap || old > out->cap - n)
    return st_error_set(ST_ERR_ARG, "SfM rays: %zu rays before %zu, the batch holds %zu", n, old, out->cap);
  /* the rays already there move up by n, intact: the SfM rays take the
   * front, which a consumer keeping a prefix (the trainer's sample budget)
   * always keeps, and none of the caller's rays is lost */
  float *fs[BATCH_NF];
  uint32_t *us[BATCH_NU];
  batch_arrays(out, fs, us);
  for (size_t a = 0; a < BATCH_NF; a++) memmove(fs[a] + n, fs[a], old * sizeof(float));
  for (size_t a = 0; a < BATCH_NU; a++) memmove(us[a] + n, us[a], old * sizeof(uint32_t));
  const st_model *m = &d->model;
  for (size_t i = 0; i < n; i++) {
    size_t k = st_rng_below(rng, (uint32_t)(d->n_obs < UINT32_MAX ? d->n_obs : UINT32_MAX));
    uint32_t v = d->obs_view[k], pix = d->obs_pixel[k];
    size_t mi = d->train_idx[v];
    const st_image_rec *im = &m->images[mi];
    const st_camera *cam = st_model_find_camera(m, im->camera_id);
    view_rays(cam, im, &d->norm, 1, &pix, 0, d->near[mi], d->far[mi], out, i);
    out->image[i] = (uint32_t)mi;
    uint32_t x = pix % (uint32_t)cam->width, y = pix / (uint32_t)cam->width;
    float rgb[3];
    int rc = d->cache ? st_pixel_cache_gather(d->cache, 1, &v, &x, &y, rgb, rgb + 1, rgb + 2)
                      : st_pixels_get(d->pixels, d->store_idx[mi], x, y, rgb);
    if (rc) return rc;
    for (int c = 0; c < 3; c++) out->rgb[(size_t)c * out->cap + i] = rgb[c];
    /* the point's z-depth from the current pose (refinement moves both), as
     * a distance along this pixel-centre ray, normalised */
    double R[9];
    st_quat_to_rotmat(im->qvec, R);
    double z = st_cam_depth(R, im->tvec, m->points[d->obs_point[k]].xyz);
    float cz = out->cam_z[i];
    target_t[i] = z > 0 && cz > 0 && isfinite(z) ? (float)(z * d->norm.scale / cz) : NAN;
  }
  out->n = old + n;
  return ST_OK;
}

/* ---- loading ---- */

static uint64_t fnv(uint64_t h, const void *p, size_t n) {
  const uint8_t *b = p;
  for (size_t i = 0; i < n; i++) h = (h ^ b[i]) * 1099511628211ULL;
  return h;
}

void st_dataset_free(st_dataset *d) {
  if (!d) return;
  st_pixels_free(d->pixels);
  st_pixel_cache_free(d->cache);
  free(d->store_idx);
  free(d->train_idx), free(d->test_idx), free(d->is_test), free(d->pix_offset), free(d->near), free(d->far);
  free(d->obs_view), free(d->obs_point), free(d->obs_pixel);
  st_model_free(&d->model);
  free(d);
}

static int cmp_name(const void *a, const void *b) {
  return strcmp(*(const char *const *)a, *(const char *const *)b);
}

/* Source file of model image i: the linear image or the one in image_path. */
static int source_path(const st_dataset_config *cfg, const char *image_path, const st_image_rec *im, char *path,
                       size_t cap) {
  if (cfg->linear_image_path) return st_image_resolve_linear(cfg->linear_image_path, im->name, path, cap);
  return st_path_join(path, cap, image_path, im->name);
}

static int pose_is_finite(const st_image_rec *im) {
  int ok = 1;
  for (int k = 0; k < 4; k++) ok &= isfinite(im->qvec[k]) != 0;
  for (int k = 0; k < 3; k++) ok &= isfinite(im->tvec[k]) != 0;
  return ok;
}

/* What training depends on (checkpoints and kept pixel caches carry it):
 * views in name order with their names, poses, cameras, test flags, and the
 * encoding. */
static uint64_t compute_signature(const st_dataset *d) {
  const st_model *m = &d->model;
  uint64_t h = 1469598103934665603ULL;
  for (size_t v = 0; v < m->num_images; v++) {
    size_t i = v < d->n_train ? d->train_idx[v] : d->test_idx[v - d->n_train];
    const st_image_rec *im = &m->images[i];
    const st_camera *cam = st_model_find_camera(m, im->camera_id);
    h = fnv(h, im->name, strlen(im->name) + 1);
    h = fnv(h, im->qvec, sizeof im->qvec);
    h = fnv(h, im->tvec, sizeof im->tvec);
    h = fnv(h, &cam->model_id, sizeof cam->model_id);
    h = fnv(h, &cam->width, sizeof cam->width);
    h = fnv(h, &cam->height, sizeof cam->height);
    h = fnv(h, cam->params, sizeof cam->params);
    uint8_t t = d->is_test[i];
    h = fnv(h, &t, 1);
  }
  return fnv(h, &d->encoding, sizeof d->encoding);
}

/* Key of a kept pixel cache: the signature plus each training source file's
 * path, size and modification time, so replaced images rebuild the cache. */
static int cache_key(const st_dataset *d, const st_dataset_config *cfg, const char *image_path, uint64_t *key) {
  uint64_t h = d->signature;
  char path[4096];
  for (size_t v = 0; v < d->n_train; v++) {
    const st_image_rec *im = &d->model.images[d->train_idx[v]];
    int rc = source_path(cfg, image_path, im, path, sizeof path);
    if (rc) return rc;
    struct stat st;
    if (stat(path, &st)) return st_error_set(ST_ERR_IO, "%s: cannot stat: %s", path, strerror(errno));
    int64_t stamp[3] = {(int64_t)st.st_size, (int64_t)st.st_mtim.tv_sec, (int64_t)st.st_mtim.tv_nsec};
    h = fnv(fnv(h, path, strlen(path) + 1), stamp, sizeof stamp);
  }
  *key = h;
  return ST_OK;
}

/* Decodes model image i (RGB, checked against its camera) into *img. */
static int decode_image(const st_dataset *d, const st_dataset_config *cfg, const char *image_path, size_t i,
                        st_image *img) {
  const st_model *m = &d->model;
  const st_image_rec *im = &m->images[i];
  const st_camera *cam = st_model_find_camera(m, im->camera_id);
  char path[4096];
  int rc = source_path(cfg, image_path, im, path, sizeof path);
  if (rc) return rc;
  memset(img, 0, sizeof *img);
  st_image_info info;
  /* the configured encoding, not d->encoding: under AUTO each file is
   * decoded by its own type, as it always was */
  if ((rc = st_image_load(path, (st_encoding)cfg->image_encoding, 3, img, &info))) return rc;
  if ((rc = st_image_check_size(path, img->width, img->height, cam))) {
    st_image_free(img);
    return rc;
  }
  return ST_OK;
}

/* Training views into the disk-backed tile cache, one image decoded at a
 * time (cache image v is training view v), unless a kept file matches. */
static int build_cache(st_dataset *d, const st_dataset_config *cfg, const char *image_path) {
  const st_model *m = &d->model;
  if (!cfg->pixel_cache_dir)
    return st_error_set(ST_ERR_ARG,
                        "dataset: %llu training pixels need %.2f GB as half RGB, over the %.2f GB cap: give a pixel "
                        "cache directory (--pixel_cache_path) or raise the cap (--max_pixel_memory_mb)",
                        (unsigned long long)d->pix_offset[d->n_train], (double)d->pix_offset[d->n_train] * 6 / 1e9,
                        (double)(cfg->max_pixel_bytes ? cfg->max_pixel_bytes : ST_DATASET_MAX_PIXEL_BYTES) / 1e9);
  int64_t *wh = malloc(2 * d->n_train * sizeof *wh);
  if (!wh) return st_error_set(ST_ERR_NOMEM, "dataset: out of memory");
  for (size_t v = 0; v < d->n_train; v++) {
    const st_camera *cam = st_model_find_camera(m, m->images[d->train_idx[v]].camera_id);
    wh[v] = (int64_t)cam->width;
    wh[d->n_train + v] = (int64_t)cam->height;
  }
  st_pixel_cache_config pc;
  memset(&pc, 0, sizeof pc);
  pc.dir = cfg->pixel_cache_dir;
  pc.keep = cfg->keep_pixel_cache;
  int rc = pc.keep ? cache_key(d, cfg, image_path, &pc.key) : ST_OK;
  if (!rc) rc = st_pixel_cache_open(&d->cache, &pc, d->n_train, wh, wh + d->n_train, &d->cache_reused);
  free(wh);
  for (size_t v = 0; !rc && !d->cache_reused && v < d->n_train; v++) {
    st_image img;
    if ((rc = decode_image(d, cfg, image_path, d->train_idx[v], &img))) break;
    rc = st_pixel_cache_put_image(d->cache, v, &img);
    st_image_free(&img);
    if (rc) rc = st_error_wrap(rc, "%s", m->images[d->train_idx[v]].name);
  }
  if (!rc && !d->cache_reused) rc = st_pixel_cache_finish(d->cache);
  return rc;
}

static int load_pixels(st_dataset *d, const st_dataset_config *cfg, const char *image_path) {
  const st_model *m = &d->model;
  size_t ni = m->num_images;
  int rc = ST_OK;
  d->encoding = cfg->image_encoding;
  /* files are checked before any is decoded, so a wrong size or a missing
   * image is reported at once, not after minutes of loading; the first one
   * also fixes an automatic encoding, which the signature needs */
  char path[4096];
  uint64_t train_px = 0;
  for (size_t i = 0; i < ni && !rc; i++) {
    if (!(d->is_test[i] ? cfg->load_test : cfg->load_train)) continue;
    const st_image_rec *im = &m->images[i];
    const st_camera *cam = st_model_find_camera(m, im->camera_id);
    if ((rc = source_path(cfg, image_path, im, path, sizeof path))) break;
    st_image_info info;
    if (!st_path_exists(path)) {
      rc = st_error_set(ST_ERR_IO, "%s: image file missing (image %u '%s' of the model)", path, im->image_id, im->name);
      break;
    }
    if ((rc = st_image_probe(path, &info))) break;
    if ((rc = st_image_check_size(path, info.width, info.height, cam))) break;
    if (d->encoding == ST_ENC_AUTO) d->encoding = info.decoded_as;
    if (!d->is_test[i]) train_px += cam->width * cam->height;
  }
  if (rc) return rc;
  if (d->encoding == ST_ENC_AUTO) d->encoding = cfg->linear_image_path ? ST_ENC_LINEAR : ST_ENC_SRGB;
  d->signature = compute_signature(d);

  uint64_t cap = cfg->max_pixel_bytes ? cfg->max_pixel_bytes : ST_DATASET_MAX_PIXEL_BYTES;
  int on_disk = cfg->load_train && train_px > cap / 6;
  if (on_disk && (rc = build_cache(d, cfg, image_path))) return rc;

  int64_t *ws = malloc(ni * sizeof *ws), *hs = malloc(ni * sizeof *hs);
  if (!ws || !hs) {
    free(ws), free(hs);
    return st_error_set(ST_ERR_NOMEM, "dataset: out of memory");
  }
  size_t nl = 0;
  for (size_t i = 0; i < ni; i++) {
    d->store_idx[i] = SIZE_MAX;
    int want = d->is_test[i] ? cfg->load_test : cfg->load_train && !on_disk;
    if (!want) continue;
    const st_camera *cam = st_model_find_camera(m, m->images[i].camera_id);
    ws[nl] = (int64_t)cam->width;
    hs[nl] = (int64_t)cam->height;
    d->store_idx[i] = nl++;
  }
  if (nl) rc = st_pixels_create(&d->pixels, nl, ws, hs);
  free(ws), free(hs);
  for (size_t i = 0; i < ni && !rc; i++) {
    if (d->store_idx[i] == SIZE_MAX) continue;
    st_image img;
    if ((rc = decode_image(d, cfg, image_path, i, &img))) break;
    rc = st_pixels_set_image(d->pixels, d->store_idx[i], &img);
    st_image_free(&img);
    if (rc && source_path(cfg, image_path, &m->images[i], path, sizeof path) == ST_OK)
      rc = st_error_wrap(rc, "%s", path);
  }
  return rc;
}

static int compute_bounds(st_dataset *d, const char *input_path) {
  const st_model *m = &d->model;
  size_t ni = m->num_images;
  int rc = st_norm_from_model(m, NULL, &d->norm, NULL, NULL);
  if (rc) {
    /* no usable points (e.g. an empty points3D file): the camera centres'
     * box alone, at least one unit wide */
    double lo[3] = {INFINITY, INFINITY, INFINITY}, hi[3] = {-INFINITY, -INFINITY, -INFINITY};
    for (size_t i = 0; i < ni; i++) {
      double c[3];
      st_image_center(&m->images[i], c);
      for (int k = 0; k < 3; k++) lo[k] = fmin(lo[k], c[k]), hi[k] = fmax(hi[k], c[k]);
    }
    st_norm_identity(&d->norm);
    double ext = 0;
    for (int k = 0; k < 3; k++) d->norm.center[k] = 0.5 * (lo[k] + hi[k]), ext = fmax(ext, 0.5 * (hi[k] - lo[k]));
    d->norm.scale = 1.0 / fmax(ext, 0.5);
    st_error_clear();
  }
  if ((rc = st_norm_validate(&d->norm, input_path))) return rc;
  st_image_bounds *b = malloc(ni * sizeof *b);
  if (!b) return st_error_set(ST_ERR_NOMEM, "dataset: out of memory");
  int have = st_bounds_images(m, NULL, b) == ST_OK;
  if (have) st_bounds_normalize(&d->norm, b, ni);
  else st_error_clear();
  /* typical viewing distance: the geometric mean of each image's SfM depth
   * range, median over images (1 normalised unit when there are no points) */
  d->scene_depth = 1.0;
  if (have) {
    double *gm = malloc(ni * sizeof *gm);
    size_t ng = 0;
    for (size_t i = 0; gm && i < ni; i++)
      if (isfinite(b[i].near_norm) && isfinite(b[i].far_norm) && b[i].near_norm > 0 && b[i].far_norm > 0)
        gm[ng++] = sqrt(b[i].near_norm * b[i].far_norm);
    if (ng) d->scene_depth = st_percentile(gm, ng, 50.0);
    free(gm);
  }
  for (size_t i = 0; i < ni; i++) {
    /* the medium integral runs to infinity so an open-water pixel renders
     * B_inf exactly (st_render.h) */
    d->near[i] = st_bounds_march_near(have ? &b[i] : NULL);
    d->far[i] = INFINITY;
  }
  free(b);
  return ST_OK;
}

/* The training views' SfM observations whose point is in the model and
 * whose keypoint lies inside the image (test views' are never used). */
static int collect_observations(st_dataset *d) {
  const st_model *m = &d->model;
  size_t cap = 0;
  for (size_t v = 0; v < d->n_train; v++) cap += (size_t)m->images[d->train_idx[v]].num_points2D;
  if (!cap || !m->num_points) return ST_OK;
  st_point_id_index *tab = NULL;
  int rc = st_point_index_build(m, &tab);
  if (rc) return rc;
  d->obs_view = malloc(cap * sizeof *d->obs_view);
  d->obs_point = malloc(cap * sizeof *d->obs_point);
  d->obs_pixel = malloc(cap * sizeof *d->obs_pixel);
  if (!d->obs_view || !d->obs_point || !d->obs_pixel) {
    free(tab);
    return st_error_set(ST_ERR_NOMEM, "dataset: %zu SfM observations", cap);
  }
  for (size_t v = 0; v < d->n_train; v++) {
    const st_image_rec *im = &m->images[d->train_idx[v]];
    const st_camera *cam = st_model_find_camera(m, im->camera_id);
    for (uint64_t k = 0; k < im->num_points2D; k++) {
      if (im->point3D_ids[k] == ST_INVALID_POINT3D_ID) continue;
      const st_point3d *p = st_point_index_find(m, tab, im->point3D_ids[k]);
      double x = im->xy[2 * k], y = im->xy[2 * k + 1];
      if (!p || !(x >= 0 && x < (double)cam->width && y >= 0 && y < (double)cam->height)) continue;
      d->obs_view[d->n_obs] = (uint32_t)v;
      d->obs_point[d->n_obs] = (uint32_t)(p - m->points);
      d->obs_pixel[d->n_obs] = (uint32_t)((uint64_t)y * cam->width + (uint64_t)x);
      d->n_obs++;
    }
  }
  free(tab);
  return ST_OK;
}

int st_dataset_load(st_dataset **out, const st_dataset_config *cfg) {
  *out = NULL;
  char image_path[4096], input_path[4096];
  if (cfg->image_path)
    snprintf(image_path, sizeof image_path, "%s", cfg->image_path);
  else if (!cfg->workspace_path || st_path_join(image_path, sizeof image_path, cfg->workspace_path, "images"))
    return st_error_set(ST_ERR_ARG, "dataset: need --workspace_path or --image_path");
  if (cfg->input_path)
    snprintf(input_path, sizeof input_path, "%s", cfg->input_path);
  else if (!cfg->workspace_path || st_path_join(input_path, sizeof input_path, cfg->workspace_path, "sparse/0"))
    return st_error_set(ST_ERR_ARG, "dataset: need --workspace_path or --input_path");

  st_dataset *d = calloc(1, sizeof *d);
  if (!d) return st_error_set(ST_ERR_NOMEM, "dataset: out of memory");
  int rc = st_model_read(&d->model, input_path, ST_MODEL_AUTO);
  if (rc) {
    free(d);
    return st_error_wrap(rc, "reading model %s", input_path);
  }
  const st_model *m = &d->model;
  size_t ni = m->num_images;
  if (ni == 0) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: model has no images", input_path);
    goto fail;
  }
  for (size_t i = 0; i < ni; i++) {
    const st_image_rec *im = &m->images[i];
    if (!pose_is_finite(im)) {
      rc = st_error_set(ST_ERR_RANGE, "%s: image %u (%s): pose is not finite", input_path, im->image_id, im->name);
      goto fail;
    }
    const st_camera *cam = st_model_find_camera(m, im->camera_id);
    if (!cam) {
      rc = st_error_set(ST_ERR_FORMAT, "%s: image %u (%s): camera %u not in the model", input_path, im->image_id,
                        im->name, im->camera_id);
      goto fail;
    }
    if ((rc = st_camera_validate(cam, input_path))) goto fail;
    if (cam->width * cam->height > UINT32_MAX) {
      rc = st_error_set(ST_ERR_RANGE, "%s: camera %u: %llux%llu pixels is too large", input_path, cam->camera_id,
                        (unsigned long long)cam->width, (unsigned long long)cam->height);
      goto fail;
    }
  }
  d->is_test = calloc(ni, 1);
  d->store_idx = malloc(ni * sizeof *d->store_idx);
  d->near = malloc(ni * sizeof *d->near);
  d->far = malloc(ni * sizeof *d->far);
  d->train_idx = malloc(ni * sizeof *d->train_idx);
  d->test_idx = malloc(ni * sizeof *d->test_idx);
  d->pix_offset = calloc(ni + 1, sizeof *d->pix_offset);
  if (!d->is_test || !d->store_idx || !d->near || !d->far || !d->train_idx || !d->test_idx || !d->pix_offset) {
    rc = st_error_set(ST_ERR_NOMEM, "dataset: out of memory");
    goto fail;
  }
  if (cfg->test_image_list_path) {
    char **names;
    size_t nn;
    if ((rc = st_read_name_list(cfg->test_image_list_path, &names, &nn))) goto fail;
    for (size_t k = 0; k < nn; k++) {
      int64_t idx = st_model_find_image_by_name(m, names[k]);
      if (idx < 0) {
        /* also accept a bare stem or a name without the model's subfolder */
        for (size_t i = 0; i < ni && idx < 0; i++) {
          char stem[1024], stem2[1024];
          st_path_stem(stem, sizeof stem, m->images[i].name);
          st_path_stem(stem2, sizeof stem2, names[k]);
          if (!strcmp(stem, stem2)) idx = (int64_t)i;
        }
      }
      if (idx < 0) {
        rc = st_error_set(ST_ERR_FORMAT, "%s: line %zu: '%s' is not an image of the model %s",
                          cfg->test_image_list_path, k + 1, names[k], input_path);
        st_free_name_list(names, nn);
        goto fail;
      }
      d->is_test[idx] = 1;
    }
    st_free_name_list(names, nn);
  }
  /* Views ordered by name so the pixel index space does not depend on the
   * model's record order. */
  {
    const char **order = malloc(ni * sizeof *order);
    if (!order) {
      rc = st_error_set(ST_ERR_NOMEM, "dataset: out of memory");
      goto fail;
    }
    for (size_t i = 0; i < ni; i++) order[i] = m->images[i].name;
    qsort(order, ni, sizeof *order, cmp_name);
    for (size_t k = 0; k < ni; k++) {
      size_t i = (size_t)st_model_find_image_by_name(m, order[k]);
      if (d->is_test[i])
        d->test_idx[d->n_test++] = i;
      else
        d->train_idx[d->n_train++] = i;
    }
    free(order);
  }
  if (d->n_train == 0) {
    rc = st_error_set(ST_ERR_ARG, "%s: every image is a test view; nothing to train on", input_path);
    goto fail;
  }

  for (size_t v = 0; v < d->n_train; v++) {
    const st_camera *cam = st_model_find_camera(m, m->images[d->train_idx[v]].camera_id);
    d->pix_offset[v + 1] = d->pix_offset[v] + cam->width * cam->height;
  }
  d->rays_per_tile = cfg->rays_per_tile > 0 ? (size_t)cfg->rays_per_tile : 16;
  if ((rc = load_pixels(d, cfg, image_path))) goto fail;
  if ((rc = compute_bounds(d, input_path))) goto fail;
  if ((rc = collect_observations(d))) goto fail;

  *out = d;
  return ST_OK;
fail:
  st_dataset_free(d);
  return rc;
}

const st_model *st_dataset_model(const st_dataset *d) { return &d->model; }
const st_dataset_norm *st_dataset_get_norm(const st_dataset *d) { return &d->norm; }
void st_dataset_set_norm(st_dataset *d, const st_dataset_norm *n) {
  /* near/far were computed in the old frame; they scale with it */
  double f = n->scale / d->norm.scale;
  for (size_t i = 0; i < d->model.num_images; i++) {
    d->near[i] = (float)(d->near[i] * f);
    d->far[i] = (float)(d->far[i] * f);
  }
  d->scene_depth *= f;
  d->norm = *n;
}
int st_dataset_set_poses(st_dataset *d, const st_model *m) {
  st_model *dm = &d->model;
  if (m->num_images != dm->num_images)
    return st_error_set(ST_ERR_ARG, "set poses: %zu images, the dataset has %zu", m->num_images, dm->num_images);
  for (size_t i = 0; i < m->num_images; i++) {
    const st_image_rec *a = &m->images[i], *b = &dm->images[i];
    if (strcmp(a->name, b->name) || a->camera_id != b->camera_id)
      return st_error_set(ST_ERR_ARG, "set poses: image %zu is %s (camera %u), the dataset's is %s (camera %u)", i,
                          a->name, (unsigned)a->camera_id, b->name, (unsigned)b->camera_id);
    double s = 0;
    for (int k = 0; k < 4; k++) s += a->qvec[k] * a->qvec[k];
    if (!pose_is_finite(a) || !(s > 0) || !isfinite(s))
      return st_error_set(ST_ERR_ARG, "set poses: %s has a non-finite or zero pose", a->name);
  }
  for (size_t i = 0; i < m->num_images; i++) {
    memcpy(dm->images[i].qvec, m->images[i].qvec, sizeof m->images[i].qvec);
    memcpy(dm->images[i].tvec, m->images[i].tvec, sizeof m->images[i].tvec);
  }
  if (m->num_points == dm->num_points)
    for (size_t i = 0; i < m->num_points; i++)
      if (isfinite(m->points[i].xyz[0] + m->points[i].xyz[1] + m->points[i].xyz[2]))
        memcpy(dm->points[i].xyz, m->points[i].xyz, sizeof m->points[i].xyz);
  return ST_OK;
}
int st_dataset_encoding(const st_dataset *d) { return d->encoding; }
size_t st_dataset_num_train(const st_dataset *d) { return d->n_train; }
size_t st_dataset_num_test(const st_dataset *d) { return d->n_test; }
size_t st_dataset_train_image(const st_dataset *d, size_t i) { return d->train_idx[i]; }
size_t st_dataset_test_image(const st_dataset *d, size_t i) { return d->test_idx[i]; }
int st_dataset_is_test(const st_dataset *d, size_t i) { return i < d->model.num_images && d->is_test[i]; }
uint64_t st_dataset_num_train_pixels(const st_dataset *d) { return d->pix_offset[d->n_train]; }
void st_dataset_near_far(const st_dataset *d, size_t i, float *near, float *far) {
  *near = d->near[i];
  *far = d->far[i];
}
uint64_t st_dataset_signature(const st_dataset *d) { return d->signature; }
double st_dataset_scene_depth(const st_dataset *d) { return d->scene_depth; }
const char *st_dataset_pixel_cache(const st_dataset *d, int *reused) {
  if (reused) *reused = d->cache ? d->cache_reused : 0;
  return d->cache ? st_pixel_cache_path(d->cache) : NULL;
}

size_t st_dataset_bytes_per_pixel(const st_dataset *d) {
  if (d->cache) return 6; /* half RGB in the tiles on disk; none of it held by the process */
  int64_t tot = d->pixels ? st_pixels_total(d->pixels) : 0;
  return tot > 0 ? st_pixels_bytes(d->pixels) / (size_t)tot : 0;
}

int st_dataset_image_pixels(const st_dataset *d, size_t i, float **out, int *w, int *h) {
  *out = NULL;
  /* a training view on disk: cache image v is training view v */
  size_t view = SIZE_MAX;
  for (size_t v = 0; d->cache && i < d->model.num_images && !d->is_test[i] && v < d->n_train; v++)
    if (d->train_idx[v] == i) view = v;
  if (i >= d->model.num_images || (d->store_idx[i] == SIZE_MAX && view == SIZE_MAX))
    return st_error_set(ST_ERR_STATE, "dataset: pixels of image %zu not loaded", i);
  const st_camera *cam = st_model_find_camera(&d->model, d->model.images[i].camera_id);
  size_t n = cam->width * cam->height;
  float *p = malloc(3 * n * sizeof *p);
  if (!p) return st_error_set(ST_ERR_NOMEM, "dataset: out of memory");
  st_image img;
  memset(&img, 0, sizeof img);
  int rc = view != SIZE_MAX ? st_pixel_cache_get_image(d->cache, view, &img)
                            : st_pixels_get_image(d->pixels, d->store_idx[i], &img);
  if (rc) {
    free(p);
    return rc;
  }
  for (size_t k = 0; k < n; k++)
    for (int c = 0; c < 3; c++) p[c * n + k] = img.pixels[3 * k + c];
  st_image_free(&img);
  *out = p;
  *w = (int)cam->width;
  *h = (int)cam->height;
  return ST_OK;
}

