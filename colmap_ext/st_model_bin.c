/* COLMAP 3.8 binary sparse model (cameras.bin, images.bin, points3D.bin).
 *
 * Little-endian, no padding (src/base/reconstruction.cc, Read/Write*Binary):
 *   cameras.bin : u64 n; n x { u32 camera_id, i32 model_id, u64 width,
 *                 u64 height, f64 params[num_params(model_id)] }
 *   images.bin  : u64 n; n x { u32 image_id, f64 qvec[4], f64 tvec[3],
 *                 u32 camera_id, char name[] NUL-terminated, u64 num_points2D,
 *                 num_points2D x { f64 x, f64 y, u64 point3D_id } }
 *   points3D.bin: u64 n; n x { u64 point3D_id, f64 xyz[3], u8 rgb[3],
 *                 f64 error, u64 track_length, track_length x { u32 image_id,
 *                 u32 point2D_idx } }
 * Bytes are assembled one at a time, so the code is endian-independent. */
#include "colmap_ext/st_model.h"
#include "colmap_ext/st_model_priv.h"
#include "core/st_error.h"
#include "core/st_mem.h"

#include <inttypes.h>
#include <stdlib.h>
#include <string.h>

/* Smallest possible record, used to reject a count the remaining bytes could
 * not hold before anything is allocated. */
#define CAM_MIN_BYTES (4 + 4 + 8 + 8 + 3 * 8)
#define IMG_MIN_BYTES (4 + 4 * 8 + 3 * 8 + 4 + 1 + 8)
#define PT_MIN_BYTES (8 + 3 * 8 + 3 + 8 + 8)

typedef struct {
  const uint8_t *p;
  size_t left;
} rd;

static uint64_t le64(const uint8_t *p) {
  uint64_t v = 0;
  for (int k = 7; k >= 0; k--) v = (v << 8) | p[k];
  return v;
}
static uint32_t le32(const uint8_t *p) { return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24; }

static int get_u64(rd *r, uint64_t *v) {
  if (r->left < 8) return -1;
  *v = le64(r->p);
  r->p += 8, r->left -= 8;
  return 0;
}
static int get_u32(rd *r, uint32_t *v) {
  if (r->left < 4) return -1;
  *v = le32(r->p);
  r->p += 4, r->left -= 4;
  return 0;
}
static int get_f64(rd *r, double *v) {
  uint64_t u;
  if (get_u64(r, &u)) return -1;
  memcpy(v, &u, 8);
  return 0;
}
static int get_f64s(rd *r, double *v, size_t n) {
  if (r->left / 8 < n) return -1;
  for (size_t i = 0; i < n; i++) {
    uint64_t u = le64(r->p + 8 * i);
    memcpy(&v[i], &u, 8);
  }
  r->p += 8 * n, r->left -= 8 * n;
  return 0;
}

static int truncated(const char *what, const char *kind, size_t rec, const char *field) {
  return st_error_set(ST_ERR_FORMAT, "%s: truncated in %s record %zu (%s)", what, kind, rec, field);
}

static int read_count(rd *r, const char *what, const char *kind, size_t min_bytes, size_t *n) {
  uint64_t c;
  if (get_u64(r, &c)) return st_error_set(ST_ERR_FORMAT, "%s: truncated: no record count (%zu bytes)", what, r->left);
  if (c > r->left / min_bytes)
    return st_error_set(ST_ERR_FORMAT, "%s: header says %" PRIu64 " %s records but only %zu bytes follow (at least %zu per record)",
                        what, c, kind, r->left, min_bytes);
  *n = (size_t)c;
  return ST_OK;
}

static int trailing(const rd *r, const char *what) {
  if (r->left) return st_error_set(ST_ERR_FORMAT, "%s: %zu bytes of garbage after the last record", what, r->left);
  return ST_OK;
}

int st_model__parse_cameras_bin(const uint8_t *buf, size_t len, const char *what, st_camera **out, size_t *n) {
  rd r = {buf, len};
  size_t cnt = 0;
  int rc = read_count(&r, what, "camera", CAM_MIN_BYTES, &cnt);
  if (rc) return rc;
  st_camera *cams = calloc(cnt ? cnt : 1, sizeof *cams);
  if (!cams) return st_error_set(ST_ERR_NOMEM, "%s: out of memory for %zu cameras", what, cnt);
  for (size_t i = 0; i < cnt && rc == ST_OK; i++) {
    st_camera *c = &cams[i];
    uint32_t model;
    if (get_u32(&r, &c->camera_id) || get_u32(&r, &model) || get_u64(&r, &c->width) || get_u64(&r, &c->height)) {
      rc = truncated(what, "camera", i, "header");
      break;
    }
    c->model_id = (int32_t)model;
    int np = st_camera_model_num_params(c->model_id);
    if (np < 0) {
      rc = st_error_set(ST_ERR_FORMAT, "%s: camera record %zu (camera_id %" PRIu32 "): unknown camera model id %" PRId32,
                        what, i, c->camera_id, c->model_id);
      break;
    }
    if (get_f64s(&r, c->params, (size_t)np)) {
      rc = truncated(what, "camera", i, "params");
      break;
    }
    rc = st_model__check_camera(c, what, i);
  }
  if (rc == ST_OK) rc = trailing(&r, what);
  if (rc == ST_OK) rc = st_model__dup_cameras(cams, cnt, what);
  if (rc != ST_OK) {
    free(cams);
    return rc;
  }
  *out = cams, *n = cnt;
  return ST_OK;
}

int st_model__parse_images_bin(const uint8_t *buf, size_t len, const char *what, unsigned flags, st_image_rec **out,
                               size_t *n) {
  rd r = {buf, len};
  size_t cnt = 0;
  int rc = read_count(&r, what, "image", IMG_MIN_BYTES, &cnt);
  if (rc) return rc;
  /* st_mem_calloc: a large record array on transparent huge pages cuts the
   * page faults of first touch (about half the read time of a million-point
   * model) by 512x */
  st_image_rec *ims = st_mem_calloc(cnt, sizeof *ims);
  if (!ims) return st_error_set(ST_ERR_NOMEM, "%s: out of memory for %zu images", what, cnt);
  size_t done = 0;
  for (size_t i = 0; i < cnt && rc == ST_OK; i++) {
    st_image_rec *im = &ims[i];
    done = i + 1;
    if (get_u32(&r, &im->image_id) || get_f64s(&r, im->qvec, 4) || get_f64s(&r, im->tvec, 3) ||
        get_u32(&r, &im->camera_id)) {
      rc = truncated(what, "image", i, "pose");
      break;
    }
    if ((rc = st_model__qvec_in(im->qvec, flags, what, i, im->image_id))) break;
    const uint8_t *nul = memchr(r.p, 0, r.left);
    if (!nul) {
      rc = truncated(what, "image", i, "name has no terminating NUL");
      break;
    }
    size_t nl = (size_t)(nul - r.p);
    im->name = malloc(nl + 1);
    if (!im->name) {
      rc = st_error_set(ST_ERR_NOMEM, "%s: out of memory", what);
      break;
    }
    memcpy(im->name, r.p, nl + 1);
    r.p += nl + 1, r.left -= nl + 1;
    uint64_t np;
    if (get_u64(&r, &np)) {
      rc = truncated(what, "image", i, "num_points2D");
      break;
    }
    if (np > r.left / 24) {
      rc = st_error_set(ST_ERR_FORMAT,
                        "%s: image record %zu (image_id %" PRIu32 "): num_points2D %" PRIu64
                        " needs %s bytes but only %zu remain",
                        what, i, im->image_id, np, np > UINT64_MAX / 24 ? "more than 2^64" : "more", r.left);
      break;
    }
    if (np) {
      im->xy = malloc((size_t)np * 2 * sizeof *im->xy);
      im->point3D_ids = malloc((size_t)np * sizeof *im->point3D_ids);
      if (!im->xy || !im->point3D_ids) {
        rc = st_error_set(ST_ERR_NOMEM, "%s: out of memory for %" PRIu64 " points2D", what, np);
        break;
      }
    }
    im->num_points2D = np;
    const uint8_t *p = r.p;
    for (uint64_t j = 0; j < np; j++, p += 24) {
      uint64_t ux = le64(p), uy = le64(p + 8);
      memcpy(&im->xy[2 * j], &ux, 8);
      memcpy(&im->xy[2 * j + 1], &uy, 8);
      im->point3D_ids[j] = le64(p + 16);
    }
    r.p += 24 * np, r.left -= 24 * np;
    rc = st_model__check_image(im, what, i, ST_MODEL_QNORM_READ_TOL);
  }
  if (rc == ST_OK) rc = trailing(&r, what);
  if (rc == ST_OK) rc = st_model__dup_images(ims, cnt, what);
  if (rc != ST_OK) {
    st_model_free_images(ims, done);
    return rc;
  }
  *out = ims, *n = cnt;
  return ST_OK;
}

int st_model__parse_points_bin(const uint8_t *buf, size_t len, const char *what, st_point3d **out, size_t *n) {
  rd r = {buf, len};
  size_t cnt = 0;
  int rc = read_count(&r, what, "point3D", PT_MIN_BYTES, &cnt);
  if (rc) return rc;
  st_point3d *pts = st_mem_calloc(cnt, sizeof *pts);
  if (!pts) return st_error_set(ST_ERR_NOMEM, "%s: out of memory for %zu points", what, cnt);
  size_t done = 0;
  for (size_t i = 0; i < cnt && rc == ST_OK; i++) {
    st_point3d *pt = &pts[i];
    done = i + 1;
    if (get_u64(&r, &pt->point3D_id) || get_f64s(&r, pt->xyz, 3) || r.left < 3) {
      rc = truncated(what, "point3D", i, "position");
      break;
    }
    memcpy(pt->rgb, r.p, 3);
    r.p += 3, r.left -= 3;
    uint64_t tl;
    if (get_f64(&r, &pt->error) || get_u64(&r, &tl)) {
      rc = truncated(what, "point3D", i, "error/track_length");
      break;
    }
    if (tl > r.left / 8) {
      rc = st_error_set(ST_ERR_FORMAT,
                        "%s: point3D record %zu (point3D_id %" PRIu64 "): track_length %" PRIu64
                        " needs more bytes than the %zu that remain",
                        what, i, pt->point3D_id, tl, r.left);
      break;
    }
    if (tl) {
      pt->track = malloc((size_t)tl * 2 * sizeof *pt->track);
      if (!pt->track) {
        rc = st_error_set(ST_ERR_NOMEM, "%s: out of memory for a track of %" PRIu64, what, tl);
        break;
      }
    }
    pt->track_length = tl;
    for (uint64_t t = 0; t < 2 * tl; t++) pt->track[t] = le32(r.p + 4 * t);
    r.p += 8 * tl, r.left -= 8 * tl;
    rc = st_model__check_point(pt, what, i);
  }
  if (rc == ST_OK) rc = trailing(&r, what);
  if (rc == ST_OK) rc = st_model__dup_points(pts, cnt, what);
  if (rc != ST_OK) {
    st_model_free_points(pts, done);
    return rc;
  }
  *out = pts, *n = cnt;
  return ST_OK;
}

/* --------------------------------------------------------------- writing */

typedef struct {
  uint8_t *b;
  size_t n, cap;
  int oom;
} wbuf;

static uint8_t *wb_need(wbuf *w, size_t k) {
  if (w->oom) return NULL;
  if (w->cap - w->n < k) {
    size_t cap = w->cap ? w->cap : 1 << 16;
    while (cap - w->n < k) cap *= 2;
    uint8_t *nb = realloc(w->b, cap);
    if (!nb) {
      w->oom = 1;
      return NULL;
    }
    w->b = nb, w->cap = cap;
  }
  uint8_t *p = w->b + w->n;
  w->n += k;
  return p;
}
static void put64(wbuf *w, uint64_t v) {
  uint8_t *p = wb_need(w, 8);
  if (p)
    for (int k = 0; k < 8; k++) p[k] = (uint8_t)(v >> (8 * k));
}
static void put32(wbuf *w, uint32_t v) {
  uint8_t *p = wb_need(w, 4);
  if (p)
    for (int k = 0; k < 4; k++) p[k] = (uint8_t)(v >> (8 * k));
}
static void putf(wbuf *w, double d) {
  uint64_t u;
  memcpy(&u, &d, 8);
  put64(w, u);
}

/* Records are staged in a buffer and flushed in large blocks: one fwrite per
 * ~1 MiB instead of one per field. */
static int wb_flush(wbuf *w, FILE *fp, int force) {
  if (w->oom) return st_error_set(ST_ERR_NOMEM, "out of memory while writing");
  if (w->n && (force || w->n >= (1u << 20))) {
    if (fwrite(w->b, 1, w->n, fp) != w->n) return st_error_set(ST_ERR_IO, "write failed");
    w->n = 0;
  }
  return ST_OK;
}

int st_model__write_bin(FILE *fp, const st_model *m, st_model_part part, unsigned flags) {
  wbuf w = {0};
  int rc = ST_OK;
  if (part == ST_MODEL_CAMERAS) {
    put64(&w, m->num_cameras);
    for (size_t i = 0; i < m->num_cameras && rc == ST_OK; i++) {
      const st_camera *c = &m->cameras[i];
      int np = st_camera_model_num_params(c->model_id);
      if (np < 0) {
        rc = st_error_set(ST_ERR_ARG, "camera record %zu (camera_id %" PRIu32 "): unknown model id %" PRId32, i,
                          c->camera_id, c->model_id);
        break;
      }
      put32(&w, c->camera_id);
      put32(&w, (uint32_t)c->model_id);
      put64(&w, c->width);
      put64(&w, c->height);
      for (int k = 0; k < np; k++) putf(&w, c->params[k]);
      rc = wb_flush(&w, fp, 0);
    }
  } else if (part == ST_MODEL_IMAGES) {
    put64(&w, m->num_images);
    for (size_t i = 0; i < m->num_images && rc == ST_OK; i++) {
      const st_image_rec *im = &m->images[i];
      double q[4];
      st_model__qvec_out(im->qvec, flags, q);
      put32(&w, im->image_id);
      for (int k = 0; k < 4; k++) putf(&w, q[k]);
      for (int k = 0; k < 3; k++) putf(&w, im->tvec[k]);
      put32(&w, im->camera_id);
      size_t nl = im->name ? strlen(im->name) : 0;
      uint8_t *p = wb_need(&w, nl + 1);
      if (p) memcpy(p, im->name ? im->name : "", nl + 1);
      put64(&w, im->num_points2D);
      for (uint64_t j = 0; j < im->num_points2D; j++) {
        putf(&w, im->xy[2 * j]);
        putf(&w, im->xy[2 * j + 1]);
        put64(&w, im->point3D_ids[j]);
      }
      rc = wb_flush(&w, fp, 0);
    }
  } else if (part == ST_MODEL_POINTS3D) {
    put64(&w, m->num_points);
    for (size_t i = 0; i < m->num_points && rc == ST_OK; i++) {
      const st_point3d *pt = &m->points[i];
      put64(&w, pt->point3D_id);
      for (int k = 0; k < 3; k++) putf(&w, pt->xyz[k]);
      uint8_t *p = wb_need(&w, 3);
      if (p) memcpy(p, pt->rgb, 3);
      putf(&w, pt->error);
      put64(&w, pt->track_length);
      for (uint64_t t = 0; t < 2 * pt->track_length; t++) put32(&w, pt->track[t]);
      rc = wb_flush(&w, fp, 0);
    }
  } else {
    rc = st_error_set(ST_ERR_ARG, "unknown model part %d", (int)part);
  }
  if (rc == ST_OK) rc = wb_flush(&w, fp, 1);
  free(w.b);
  return rc;
}
