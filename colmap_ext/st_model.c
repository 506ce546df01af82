/* COLMAP sparse model in memory: ownership, lookup, validation, pose helpers
 * and the directory-level reader/writer.  The per-file formats live in
 * st_model_bin.c and st_model_txt.c. */
#include "colmap_ext/st_model.h"
#include "colmap_ext/st_model_priv.h"
#include "core/st_error.h"
#include "core/st_fs.h"

#include <errno.h>
#include <inttypes.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <fcntl.h>
#include <stddef.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

/* ---------------------------------------------------------------- id map */

static uint64_t mix64(uint64_t x) { /* splitmix64 finaliser: ids are often dense */
  x ^= x >> 30;
  x *= 0xbf58476d1ce4e5b9ull;
  x ^= x >> 27;
  x *= 0x94d049bb133111ebull;
  return x ^ (x >> 31);
}

int st_model__idmap_init(st_model__idmap *m, size_t n) {
  size_t cap = 16;
  while (cap < 2 * n) {
    if (cap > SIZE_MAX / 4 / sizeof(uint64_t)) return st_error_set(ST_ERR_NOMEM, "id map: %zu ids is too many", n);
    cap *= 2;
  }
  m->keys = malloc(cap * sizeof *m->keys);
  m->vals = malloc(cap * sizeof *m->vals);
  m->mask = cap - 1;
  if (!m->keys || !m->vals) {
    st_model__idmap_free(m);
    return st_error_set(ST_ERR_NOMEM, "id map: out of memory for %zu ids", n);
  }
  memset(m->vals, 0xff, cap * sizeof *m->vals);
  return ST_OK;
}

size_t st_model__idmap_put(st_model__idmap *m, uint64_t key, size_t val) {
  for (size_t h = mix64(key) & m->mask;; h = (h + 1) & m->mask) {
    if (m->vals[h] == SIZE_MAX) {
      m->keys[h] = key;
      m->vals[h] = val;
      return SIZE_MAX;
    }
    if (m->keys[h] == key) return m->vals[h];
  }
}

size_t st_model__idmap_get(const st_model__idmap *m, uint64_t key) {
  for (size_t h = mix64(key) & m->mask;; h = (h + 1) & m->mask) {
    if (m->vals[h] == SIZE_MAX) return SIZE_MAX;
    if (m->keys[h] == key) return m->vals[h];
  }
}

void st_model__idmap_free(st_model__idmap *m) {
  free(m->keys);
  free(m->vals);
  m->keys = NULL;
  m->vals = NULL;
}

/* ------------------------------------------------------------- ownership */

void st_model_free_images(st_image_rec *images, size_t n) {
  if (!images) return;
  for (size_t i = 0; i < n; i++) {
    free(images[i].name);
    free(images[i].xy);
    free(images[i].point3D_ids);
  }
  free(images);
}

void st_model_free_points(st_point3d *points, size_t n) {
  if (!points) return;
  for (size_t i = 0; i < n; i++) free(points[i].track);
  free(points);
}

void st_model_free(st_model *m) {
  if (!m) return;
  free(m->cameras);
  st_model_free_images(m->images, m->num_images);
  st_model_free_points(m->points, m->num_points);
  memset(m, 0, sizeof *m);
}

static void *dup_mem(const void *src, size_t count, size_t size, int *fail) {
  if (!count || !src) return NULL;
  void *p = malloc(count * size);
  if (!p) {
    *fail = 1;
    return NULL;
  }
  memcpy(p, src, count * size);
  return p;
}

int st_model_copy(st_model *dst, const st_model *src) {
  st_model m = {0};
  int fail = 0;
  m.cameras = dup_mem(src->cameras, src->num_cameras, sizeof *src->cameras, &fail);
  if (!fail) m.num_cameras = src->num_cameras;
  if (!fail && src->num_images) {
    m.images = calloc(src->num_images, sizeof *m.images);
    if (!m.images) fail = 1;
    for (size_t i = 0; !fail && i < src->num_images; i++) {
      const st_image_rec *s = &src->images[i];
      st_image_rec *d = &m.images[i];
      *d = *s;
      d->name = NULL;
      d->xy = NULL;
      d->point3D_ids = NULL;
      m.num_images = i + 1;
      d->name = s->name ? strdup(s->name) : NULL;
      if (s->name && !d->name) fail = 1;
      d->xy = dup_mem(s->xy, 2 * s->num_points2D, sizeof(double), &fail);
      d->point3D_ids = dup_mem(s->point3D_ids, s->num_points2D, sizeof(uint64_t), &fail);
    }
  }
  if (!fail && src->num_points) {
    m.points = calloc(src->num_points, sizeof *m.points);
    if (!m.points) fail = 1;
    for (size_t i = 0; !fail && i < src->num_points; i++) {
      m.points[i] = src->points[i];
      m.points[i].track = NULL;
      m.num_points = i + 1;
      m.points[i].track = dup_mem(src->points[i].track, 2 * src->points[i].track_length, sizeof(uint32_t), &fail);
    }
  }
  if (fail) {
    st_model_free(&m);
    return st_error_set(ST_ERR_NOMEM, "st_model_copy: out of memory");
  }
  *dst = m;
  return ST_OK;
}

/* ---------------------------------------------------------------- lookup */

/* COLMAP numbers records 1..N, so record id-1 is tried first; otherwise a
 * linear scan (the struct carries no index; build one for hot loops). */
const st_camera *st_model_find_camera(const st_model *m, uint32_t id) {
  if (id >= 1 && id <= m->num_cameras && m->cameras[id - 1].camera_id == id) return &m->cameras[id - 1];
  for (size_t i = 0; i < m->num_cameras; i++)
    if (m->cameras[i].camera_id == id) return &m->cameras[i];
  return NULL;
}

const st_image_rec *st_model_find_image(const st_model *m, uint32_t id) {
  if (id >= 1 && id <= m->num_images && m->images[id - 1].image_id == id) return &m->images[id - 1];
  for (size_t i = 0; i < m->num_images; i++)
    if (m->images[i].image_id == id) return &m->images[i];
  return NULL;
}

int64_t st_model_find_image_by_name(const st_model *m, const char *name) {
  for (size_t i = 0; i < m->num_images; i++)
    if (m->images[i].name && !strcmp(m->images[i].name, name)) return (int64_t)i;
  return -1;
}

/* ------------------------------------------------------------ quaternions */

static double qnorm2_eigen(const double q[4]) {
  /* Eigen's squaredNorm() on a Vector4d with SSE2 packets of two adds the
   * packets lane-wise, then the two lanes: (q0^2 + q2^2) + (q1^2 + q3^2).
   * Matching that order is what makes our normalised bits equal COLMAP's. */
  double a = q[0] * q[0] + q[2] * q[2];
  double b = q[1] * q[1] + q[3] * q[3];
  return a + b;
}

void st_quat_normalize_colmap(const double q[4], double out[4]) {
  double n = sqrt(qnorm2_eigen(q));
  if (n == 0) {
    out[0] = 1, out[1] = out[2] = out[3] = 0;
    return;
  }
  for (int k = 0; k < 4; k++) out[k] = q[k] / n;
}

int st_model__qvec_in(double q[4], unsigned flags, const char *what, size_t rec, uint32_t image_id) {
  for (int k = 0; k < 4; k++)
    if (!isfinite(q[k]))
      return st_error_set(ST_ERR_RANGE, "%s: image record %zu (image_id %" PRIu32 "): quaternion is not finite", what,
                          rec, image_id);
  double n = sqrt(qnorm2_eigen(q));
  if (!(fabs(n - 1.0) <= ST_MODEL_QNORM_READ_TOL))
    return st_error_set(ST_ERR_RANGE,
                        "%s: image record %zu (image_id %" PRIu32 "): quaternion norm %.17g is not ~1 (corrupt pose)",
                        what, rec, image_id, n);
  if ((flags & ST_MODEL_QVEC_COLMAP) || fabs(n - 1.0) > 1e-12) st_quat_normalize_colmap(q, q);
  return ST_OK;
}

void st_model__qvec_out(const double q[4], unsigned flags, double out[4]) {
  if (flags & ST_MODEL_QVEC_COLMAP) st_quat_normalize_colmap(q, out);
  else memcpy(out, q, 4 * sizeof *q);
}

void st_quat_to_rotmat(const double qin[4], double R[9]) {
  /* Normalised first (as COLMAP's QuaternionToRotationMatrix does), so a
   * slightly non-unit q still gives an orthonormal R. */
  double n = sqrt(qin[0] * qin[0] + qin[1] * qin[1] + qin[2] * qin[2] + qin[3] * qin[3]);
  double w = 1, x = 0, y = 0, z = 0;
  if (n > 0) w = qin[0] / n, x = qin[1] / n, y = qin[2] / n, z = qin[3] / n;
  R[0] = 1 - 2 * (y * y + z * z), R[1] = 2 * (x * y - w * z), R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z), R[4] = 1 - 2 * (x * x + z * z), R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y), R[7] = 2 * (y * z + w * x), R[8] = 1 - 2 * (x * x + y * y);
}

void st_rotmat_to_quat(const double R[9], double q[4]) {
  /* Shepperd: divide by the largest of the four 4*component^2 terms, which is
   * at least 1, so the result stays accurate near 180-degree rotations. */
  double tr = R[0] + R[4] + R[8];
  double w, x, y, z;
  if (tr >= R[0] && tr >= R[4] && tr >= R[8]) {
    double s = 2 * sqrt(1 + tr);
    w = 0.25 * s, x = (R[7] - R[5]) / s, y = (R[2] - R[6]) / s, z = (R[3] - R[1]) / s;
  } else if (R[0] >= R[4] && R[0] >= R[8]) {
    double s = 2 * sqrt(1 + R[0] - R[4] - R[8]);
    w = (R[7] - R[5]) / s, x = 0.25 * s, y = (R[1] + R[3]) / s, z = (R[2] + R[6]) / s;
  } else if (R[4] >= R[8]) {
    double s = 2 * sqrt(1 + R[4] - R[0] - R[8]);
    w = (R[2] - R[6]) / s, x = (R[1] + R[3]) / s, y = 0.25 * s, z = (R[5] + R[7]) / s;
  } else {
    double s = 2 * sqrt(1 + R[8] - R[0] - R[4]);
    w = (R[3] - R[1]) / s, x = (R[2] + R[6]) / s, y = (R[5] + R[7]) / s, z = 0.25 * s;
  }
  double sign = w < 0 ? -1.0 : 1.0; /* canonical hemisphere: w >= 0 */
  double n = sqrt(w * w + x * x + y * y + z * z);
  q[0] = sign * w / n, q[1] = sign * x / n, q[2] = sign * y / n, q[3] = sign * z / n;
}

void st_image_world_to_cam(const st_image_rec *im, const double xw[3], double xc[3]) {
  double R[9];
  st_quat_to_rotmat(im->qvec, R);
  for (int r = 0; r < 3; r++) xc[r] = R[3 * r] * xw[0] + R[3 * r + 1] * xw[1] + R[3 * r + 2] * xw[2] + im->tvec[r];
}

void st_image_cam_to_world(const st_image_rec *im, const double xc[3], double xw[3]) {
  double R[9], d[3];
  st_quat_to_rotmat(im->qvec, R);
  for (int k = 0; k < 3; k++) d[k] = xc[k] - im->tvec[k];
  for (int k = 0; k < 3; k++) xw[k] = R[k] * d[0] + R[3 + k] * d[1] + R[6 + k] * d[2];
}

void st_image_center(const st_image_rec *im, double c[3]) {
  double R[9];
  st_quat_to_rotmat(im->qvec, R);
  for (int k = 0; k < 3; k++) c[k] = -(R[k] * im->tvec[0] + R[3 + k] * im->tvec[1] + R[6 + k] * im->tvec[2]);
}

/* ----------------------------------------------------------- validation */

int st_model__check_camera(const st_camera *c, const char *what, size_t rec) {
  char ctx[1024];
  snprintf(ctx, sizeof ctx, "%s: camera record %zu (camera_id %" PRIu32 ")", what, rec, c->camera_id);
  if (st_camera_model_num_params(c->model_id) < 0)
    return st_error_set(ST_ERR_FORMAT, "%s: unknown camera model id %" PRId32, ctx, c->model_id);
  return st_camera_validate(c, ctx);
}

int st_model__check_image(const st_image_rec *im, const char *what, size_t rec, double qtol) {
  for (int k = 0; k < 4; k++)
    if (!isfinite(im->qvec[k]))
      return st_error_set(ST_ERR_RANGE, "%s: image record %zu (image_id %" PRIu32 "): quaternion is not finite", what,
                          rec, im->image_id);
  double n = sqrt(qnorm2_eigen(im->qvec));
  if (!(fabs(n - 1) <= qtol))
    return st_error_set(ST_ERR_RANGE, "%s: image record %zu (image_id %" PRIu32 "): quaternion norm %.17g is not 1",
                        what, rec, im->image_id, n);
  for (int k = 0; k < 3; k++)
    if (!isfinite(im->tvec[k]))
      return st_error_set(ST_ERR_RANGE, "%s: image record %zu (image_id %" PRIu32 "): translation is not finite", what,
                          rec, im->image_id);
  if (!im->name || !im->name[0])
    return st_error_set(ST_ERR_FORMAT, "%s: image record %zu (image_id %" PRIu32 "): empty name", what, rec,
                        im->image_id);
  if (im->num_points2D && (!im->xy || !im->point3D_ids))
    return st_error_set(ST_ERR_STATE, "%s: image record %zu (image_id %" PRIu32 "): points2D arrays missing", what, rec,
                        im->image_id);
  for (uint64_t j = 0; j < im->num_points2D; j++)
    if (!isfinite(im->xy[2 * j]) || !isfinite(im->xy[2 * j + 1]))
      return st_error_set(ST_ERR_RANGE, "%s: image record %zu (image_id %" PRIu32 "): point2D %" PRIu64 " is not finite",
                          what, rec, im->image_id, j);
  return ST_OK;
}

int st_model__check_point(const st_point3d *p, const char *what, size_t rec) {
  if (p->point3D_id == ST_INVALID_POINT3D_ID)
    return st_error_set(ST_ERR_FORMAT, "%s: point3D record %zu: point3D_id %" PRIu64 " is the reserved invalid id", what,
                        rec, p->point3D_id);
  for (int k = 0; k < 3; k++)
    if (!isfinite(p->xyz[k]))
      return st_error_set(ST_ERR_RANGE, "%s: point3D record %zu (point3D_id %" PRIu64 "): position is not finite", what,
                          rec, p->point3D_id);
  if (!isfinite(p->error))
    return st_error_set(ST_ERR_RANGE, "%s: point3D record %zu (point3D_id %" PRIu64 "): error is not finite", what, rec,
                        p->point3D_id);
  if (p->track_length && !p->track)
    return st_error_set(ST_ERR_STATE, "%s: point3D record %zu (point3D_id %" PRIu64 "): track array missing", what, rec,
                        p->point3D_id);
  return ST_OK;
}

/* Duplicate ids.  COLMAP ids are small and nearly dense, so a bitmap over
 * [min, max] (cache-resident for a million points) is tried first; sparse id
 * sets fall back to the hash map.  On a hit the first occurrence is found by
 * a rescan, which only happens on the error path. */
static size_t find_dup(const void *base, size_t stride, size_t off, int width, size_t n, size_t *first) {
  if (n < 2 || !base) return SIZE_MAX;
  const char *b = (const char *)base + off;
#define ID_AT(i) (width == 8 ? *(const uint64_t *)(const void *)(b + (i)*stride) : (uint64_t) * (const uint32_t *)(const void *)(b + (i)*stride))
  uint64_t lo = UINT64_MAX, hi = 0;
  for (size_t i = 0; i < n; i++) {
    uint64_t v = ID_AT(i);
    lo = v < lo ? v : lo, hi = v > hi ? v : hi;
  }
  size_t dup = SIZE_MAX;
  uint64_t range = hi - lo;
  uint64_t *bits = NULL;
  if (range / 32 < n) bits = calloc((size_t)(range / 64 + 1), sizeof *bits);
  if (bits) {
    for (size_t i = 0; i < n && dup == SIZE_MAX; i++) {
      uint64_t k = ID_AT(i) - lo;
      if (bits[k >> 6] >> (k & 63) & 1) dup = i;
      bits[k >> 6] |= 1ull << (k & 63);
    }
    free(bits);
  } else {
    st_model__idmap map;
    if (st_model__idmap_init(&map, n)) return SIZE_MAX - 1;
    for (size_t i = 0; i < n && dup == SIZE_MAX; i++)
      if (st_model__idmap_put(&map, ID_AT(i), i) != SIZE_MAX) dup = i;
    st_model__idmap_free(&map);
  }
  if (dup != SIZE_MAX)
    for (size_t i = 0; i < dup; i++)
      if (ID_AT(i) == ID_AT(dup)) {
        *first = i;
        break;
      }
#undef ID_AT
  return dup;
}

int st_model__dup_cameras(const st_camera *c, size_t n, const char *what) {
  size_t first = 0, d = find_dup(c, sizeof *c, offsetof(st_camera, camera_id), 4, n, &first);
  if (d == SIZE_MAX - 1) return st_error_code();
  if (d != SIZE_MAX)
    return st_error_set(ST_ERR_FORMAT, "%s: camera record %zu: duplicate camera_id %" PRIu32 " (also record %zu)", what,
                        d, c[d].camera_id, first);
  return ST_OK;
}

int st_model__dup_images(const st_image_rec *im, size_t n, const char *what) {
  size_t first = 0, d = find_dup(im, sizeof *im, offsetof(st_image_rec, image_id), 4, n, &first);
  if (d == SIZE_MAX - 1) return st_error_code();
  if (d != SIZE_MAX)
    return st_error_set(ST_ERR_FORMAT, "%s: image record %zu: duplicate image_id %" PRIu32 " (also record %zu)", what, d,
                        im[d].image_id, first);
  return ST_OK;
}

int st_model__dup_points(const st_point3d *p, size_t n, const char *what) {
  size_t first = 0, d = find_dup(p, sizeof *p, offsetof(st_point3d, point3D_id), 8, n, &first);
  if (d == SIZE_MAX - 1) return st_error_code();
  if (d != SIZE_MAX)
    return st_error_set(ST_ERR_FORMAT, "%s: point3D record %zu: duplicate point3D_id %" PRIu64 " (also record %zu)", what,
                        d, p[d].point3D_id, first);
  return ST_OK;
}

static int check_refs(const st_model *m, const char *cw, const char *iw, const char *pw, int dups) {
  int rc;
  if (dups && (rc = st_model__dup_cameras(m->cameras, m->num_cameras, cw))) return rc;
  if (dups && (rc = st_model__dup_images(m->images, m->num_images, iw))) return rc;
  if (dups && (rc = st_model__dup_points(m->points, m->num_points, pw))) return rc;
  st_model__idmap cams = {0}, ims = {0};
  size_t *obs_base = NULL;
  uint8_t *seen = NULL;
  if ((rc = st_model__idmap_init(&cams, m->num_cameras)) || (rc = st_model__idmap_init(&ims, m->num_images))) goto done;
  for (size_t i = 0; i < m->num_cameras; i++) st_model__idmap_put(&cams, m->cameras[i].camera_id, i);
  /* Observations get a global index (prefix sum over images) so that the
   * track -> observation direction can mark what it covered. */
  obs_base = malloc((m->num_images + 1) * sizeof *obs_base);
  if (!obs_base) {
    rc = st_error_set(ST_ERR_NOMEM, "%s: out of memory", iw);
    goto done;
  }
  size_t total = 0;
  for (size_t i = 0; i < m->num_images; i++) {
    const st_image_rec *im = &m->images[i];
    st_model__idmap_put(&ims, im->image_id, i);
    if (st_model__idmap_get(&cams, im->camera_id) == SIZE_MAX) {
      rc = st_error_set(ST_ERR_FORMAT, "%s: image record %zu (image_id %" PRIu32 "): camera_id %" PRIu32 " not in %s", iw,
                        i, im->image_id, im->camera_id, cw);
      goto done;
    }
    obs_base[i] = total;
    total += im->num_points2D;
  }
  obs_base[m->num_images] = total;
  seen = calloc(total ? total : 1, 1);
  if (!seen) {
    rc = st_error_set(ST_ERR_NOMEM, "%s: out of memory", iw);
    goto done;
  }
  for (size_t i = 0; i < m->num_points; i++) {
    const st_point3d *p = &m->points[i];
    for (uint64_t t = 0; t < p->track_length; t++) {
      uint32_t iid = p->track[2 * t], idx = p->track[2 * t + 1];
      size_t ii = st_model__idmap_get(&ims, iid);
      if (ii == SIZE_MAX) {
        rc = st_error_set(ST_ERR_FORMAT,
                          "%s: point3D record %zu (point3D_id %" PRIu64 "): track element %" PRIu64
                          " names image_id %" PRIu32 ", not in %s",
                          pw, i, p->point3D_id, t, iid, iw);
        goto done;
      }
      const st_image_rec *im = &m->images[ii];
      if (idx >= im->num_points2D) {
        rc = st_error_set(ST_ERR_FORMAT,
                          "%s: point3D record %zu (point3D_id %" PRIu64 "): track element %" PRIu64
                          " names point2D %" PRIu32 " of image_id %" PRIu32 ", which has %" PRIu64 " points2D",
                          pw, i, p->point3D_id, t, idx, iid, im->num_points2D);
        goto done;
      }
      if (im->point3D_ids[idx] != p->point3D_id) {
        rc = st_error_set(ST_ERR_FORMAT,
                          "%s: point3D record %zu (point3D_id %" PRIu64 "): track element %" PRIu64 " (image_id %" PRIu32
                          ", point2D %" PRIu32 ") but %s says that point2D observes point3D_id %" PRId64,
                          pw, i, p->point3D_id, t, iid, idx, iw,
                          im->point3D_ids[idx] == ST_INVALID_POINT3D_ID ? (int64_t)-1 : (int64_t)im->point3D_ids[idx]);
        goto done;
      }
      size_t g = obs_base[ii] + idx;
      if (seen[g]) {
        rc = st_error_set(ST_ERR_FORMAT,
                          "%s: point3D record %zu (point3D_id %" PRIu64 "): track element %" PRIu64 " (image_id %" PRIu32
                          ", point2D %" PRIu32 ") appears twice",
                          pw, i, p->point3D_id, t, iid, idx);
        goto done;
      }
      seen[g] = 1;
    }
  }
  for (size_t i = 0; i < m->num_images; i++) {
    const st_image_rec *im = &m->images[i];
    for (uint64_t j = 0; j < im->num_points2D; j++) {
      uint64_t pid = im->point3D_ids[j];
      if (pid == ST_INVALID_POINT3D_ID || seen[obs_base[i] + j]) continue;
      /* Error path only: which of the two messages applies. */
      int exists = 0;
      for (size_t p = 0; p < m->num_points && !exists; p++) exists = m->points[p].point3D_id == pid;
      if (!exists)
        rc = st_error_set(ST_ERR_FORMAT,
                          "%s: image record %zu (image_id %" PRIu32 "): point2D %" PRIu64 " observes point3D_id %" PRIu64
                          ", not in %s",
                          iw, i, im->image_id, j, pid, pw);
      else
        rc = st_error_set(ST_ERR_FORMAT,
                          "%s: image record %zu (image_id %" PRIu32 "): point2D %" PRIu64 " observes point3D_id %" PRIu64
                          " but that point's track in %s does not list it",
                          iw, i, im->image_id, j, pid, pw);
      goto done;
    }
  }
done:
  free(seen);
  free(obs_base);
  st_model__idmap_free(&cams);
  st_model__idmap_free(&ims);
  return rc;
}

int st_model_check_refs(const st_model *m, const char *cw, const char *iw, const char *pw) {
  return check_refs(m, cw, iw, pw, 1);
}

int st_model_validate(const st_model *m, const char *what) {
  int rc;
  if ((m->num_cameras && !m->cameras) || (m->num_images && !m->images) || (m->num_points && !m->points))
    return st_error_set(ST_ERR_STATE, "%s: model arrays missing", what);
  for (size_t i = 0; i < m->num_cameras; i++)
    if ((rc = st_model__check_camera(&m->cameras[i], what, i))) return rc;
  for (size_t i = 0; i < m->num_images; i++)
    if ((rc = st_model__check_image(&m->images[i], what, i, ST_MODEL_QNORM_VALID_TOL))) return rc;
  for (size_t i = 0; i < m->num_points; i++)
    if ((rc = st_model__check_point(&m->points[i], what, i))) return rc;
  return st_model_check_refs(m, what, what, what);
}

double st_model__mean_obs(const st_model *m) {
  if (!m->num_images) return 0.0;
  uint64_t obs = 0;
  for (size_t i = 0; i < m->num_images; i++)
    for (uint64_t j = 0; j < m->images[i].num_points2D; j++) obs += m->images[i].point3D_ids[j] != ST_INVALID_POINT3D_ID;
  return (double)obs / (double)m->num_images;
}

double st_model__mean_track(const st_model *m) {
  if (!m->num_points) return 0.0;
  uint64_t t = 0;
  for (size_t i = 0; i < m->num_points; i++) t += m->points[i].track_length;
  return (double)t / (double)m->num_points;
}

/* ----------------------------------------------------- per-file dispatch */

int st_model_parse_cameras(const uint8_t *buf, size_t len, st_model_format fmt, const char *what, st_camera **out,
                           size_t *n) {
  *out = NULL, *n = 0;
  if (fmt == ST_MODEL_BIN) return st_model__parse_cameras_bin(buf, len, what, out, n);
  if (fmt == ST_MODEL_TXT) return st_model__parse_cameras_txt(buf, len, what, out, n);
  return st_error_set(ST_ERR_ARG, "%s: parser needs BIN or TXT", what);
}

int st_model_parse_images(const uint8_t *buf, size_t len, st_model_format fmt, const char *what, unsigned flags,
                          st_image_rec **out, size_t *n) {
  *out = NULL, *n = 0;
  if (fmt == ST_MODEL_BIN) return st_model__parse_images_bin(buf, len, what, flags, out, n);
  if (fmt == ST_MODEL_TXT) return st_model__parse_images_txt(buf, len, what, flags, out, n);
  return st_error_set(ST_ERR_ARG, "%s: parser needs BIN or TXT", what);
}

int st_model_parse_points3D(const uint8_t *buf, size_t len, st_model_format fmt, const char *what, st_point3d **out,
                            size_t *n) {
  *out = NULL, *n = 0;
  if (fmt == ST_MODEL_BIN) return st_model__parse_points_bin(buf, len, what, out, n);
  if (fmt == ST_MODEL_TXT) return st_model__parse_points_txt(buf, len, what, out, n);
  return st_error_set(ST_ERR_ARG, "%s: parser needs BIN or TXT", what);
}

int st_model_write_part(FILE *fp, const st_model *m, st_model_part part, st_model_format fmt, unsigned flags) {
  if (fmt == ST_MODEL_BIN) return st_model__write_bin(fp, m, part, flags);
  if (fmt == ST_MODEL_TXT) return st_model__write_txt(fp, m, part, flags);
  return st_error_set(ST_ERR_ARG, "model writer needs BIN or TXT");
}

/* ------------------------------------------------------------ directories */

/* Read-only mapping: parsing straight from the page cache saves a copy of
 * ~200 MB for a large model. */
static int map_file(const char *path, const uint8_t **buf, size_t *len) {
  static const uint8_t empty[1] = {0};
  int fd = open(path, O_RDONLY | O_CLOEXEC);
  if (fd < 0) return st_error_set(ST_ERR_IO, "%s: cannot open: %s", path, strerror(errno));
  struct stat st;
  if (fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
    close(fd);
    return st_error_set(ST_ERR_IO, "%s: not a regular file", path);
  }
  *len = (size_t)st.st_size;
  if (*len == 0) {
    close(fd);
    *buf = empty;
    return ST_OK;
  }
  void *p = mmap(NULL, *len, PROT_READ, MAP_PRIVATE | MAP_POPULATE, fd, 0);
  close(fd);
  if (p == MAP_FAILED) return st_error_set(ST_ERR_IO, "%s: cannot map: %s", path, strerror(errno));
  *buf = p;
  return ST_OK;
}

static void unmap_file(const uint8_t *buf, size_t len) {
  if (len) munmap((void *)(uintptr_t)buf, len);
}

static const char *const k_part_names[3] = {"cameras", "images", "points3D"};

static int part_path(char *dst, size_t cap, const char *dir, int part, st_model_format fmt) {
  char leaf[32];
  snprintf(leaf, sizeof leaf, "%s.%s", k_part_names[part], fmt == ST_MODEL_BIN ? "bin" : "txt");
  return st_path_join(dst, cap, dir, leaf);
}

int st_model_read_ex(st_model *out, const char *dir, st_model_format fmt, unsigned flags) {
  char path[3][4096];
  if (fmt == ST_MODEL_AUTO) {
    int have_bin = 1;
    for (int p = 0; p < 3; p++) {
      if (part_path(path[p], sizeof path[p], dir, p, ST_MODEL_BIN)) return st_error_set(ST_ERR_ARG, "%s: path too long", dir);
      have_bin &= st_path_exists(path[p]);
    }
    fmt = have_bin ? ST_MODEL_BIN : ST_MODEL_TXT;
  }
  if (fmt != ST_MODEL_BIN && fmt != ST_MODEL_TXT) return st_error_set(ST_ERR_ARG, "%s: unknown model format %d", dir, fmt);
  for (int p = 0; p < 3; p++) {
    if (part_path(path[p], sizeof path[p], dir, p, fmt)) return st_error_set(ST_ERR_ARG, "%s: path too long", dir);
    if (!st_path_exists(path[p]))
      return st_error_set(ST_ERR_IO, "%s: missing (a sparse model needs cameras, images and points3D.%s)", path[p],
                          fmt == ST_MODEL_BIN ? "bin" : "txt");
  }
  st_model m = {0};
  int rc = ST_OK;
  for (int p = 0; p < 3 && rc == ST_OK; p++) {
    const uint8_t *buf = NULL;
    size_t len = 0;
    if ((rc = map_file(path[p], &buf, &len))) break;
    if (p == 0) rc = st_model_parse_cameras(buf, len, fmt, path[p], &m.cameras, &m.num_cameras);
    else if (p == 1) rc = st_model_parse_images(buf, len, fmt, path[p], flags, &m.images, &m.num_images);
    else rc = st_model_parse_points3D(buf, len, fmt, path[p], &m.points, &m.num_points);
    unmap_file(buf, len);
  }
  /* Each parser already rejected duplicate ids in its own file. */
  if (rc == ST_OK) rc = check_refs(&m, path[0], path[1], path[2], 0);
  if (rc != ST_OK) {
    st_model_free(&m);
    return rc;
  }
  *out = m;
  return ST_OK;
}

int st_model_read(st_model *out, const char *dir, st_model_format fmt) { return st_model_read_ex(out, dir, fmt, 0); }

int st_model_write_ex(const st_model *m, const char *dir, st_model_format fmt, unsigned flags) {
  if (fmt == ST_MODEL_AUTO) fmt = ST_MODEL_BIN;
  if (fmt != ST_MODEL_BIN && fmt != ST_MODEL_TXT) return st_error_set(ST_ERR_ARG, "%s: unknown model format %d", dir, fmt);
  int rc = st_mkdirs(dir);
  if (rc) return rc;
  char path[3][4096];
  st_afile *f[3] = {NULL, NULL, NULL};
  for (int p = 0; p < 3 && rc == ST_OK; p++) {
    if (part_path(path[p], sizeof path[p], dir, p, fmt)) rc = st_error_set(ST_ERR_ARG, "%s: path too long", dir);
    else if ((rc = st_afile_open(&f[p], path[p]))) break;
    else if ((rc = st_model_write_part(st_afile_fp(f[p]), m, (st_model_part)p, fmt, flags)))
      st_error_wrap(rc, "%s", path[p]);
  }
  /* All three are flushed and synced before the first rename, so the only
   * step left that can fail between renames is rename(2) itself. */
  for (int p = 0; p < 3 && rc == ST_OK; p++) {
    FILE *fp = st_afile_fp(f[p]);
    if (fflush(fp) != 0 || ferror(fp) || (fsync(fileno(fp)) != 0 && errno != EINVAL))
      rc = st_error_set(ST_ERR_IO, "%s: write failed: %s", path[p], strerror(errno));
  }
  if (rc != ST_OK) {
    for (int p = 0; p < 3; p++) st_afile_abort(f[p]);
    return rc;
  }
  for (int p = 0; p < 3; p++) {
    int r = st_afile_commit(f[p]);
    f[p] = NULL;
    if (r != ST_OK && rc == ST_OK) {
      rc = r;
      for (int q = p + 1; q < 3; q++) st_afile_abort(f[q]), f[q] = NULL;
      break;
    }
  }
  return rc;
}

int st_model_write(const st_model *m, const char *dir, st_model_format fmt) { return st_model_write_ex(m, dir, fmt, 0); }

size_t st_image_observed_mask(const st_image_rec *im, int w, int h, int radius, uint8_t *mask) {
  size_t used = 0;
  for (uint64_t k = 0; k < im->num_points2D; k++) {
    if (im->point3D_ids[k] == ST_INVALID_POINT3D_ID) continue;
    double x = im->xy[2 * k], y = im->xy[2 * k + 1];
    /* also bounds the casts below */
    if (!(x > -radius - 1.0 && x < (double)w + radius + 1.0 && y > -radius - 1.0 && y < (double)h + radius + 1.0))
      continue;
    used++;
    int cx = (int)floor(x), cy = (int)floor(y);
    for (int yy = cy - radius; yy <= cy + radius; yy++)
      for (int xx = cx - radius; xx <= cx + radius; xx++)
        if (xx >= 0 && xx < w && yy >= 0 && yy < h) mask[(size_t)yy * (size_t)w + (size_t)xx] = 1;
  }
  return used;
}
