/* COLMAP 3.8 text sparse model (cameras.txt, images.txt, points3D.txt).
 *
 * Writing reproduces COLMAP's Write*Text byte for byte: std::ostream with
 * precision(17) in the default float format is printf's "%.17g" (which also
 * round-trips every double exactly), integers in decimal, fields separated by
 * one space, no trailing space (except COLMAP's own one after the ERROR of a
 * point with an empty track), the same header comments with the counts and
 * means, and an empty POINTS2D line for an image without points.
 *
 * Reading: '#' lines and blank lines are skipped between records; in
 * images.txt the line after an image line is always its POINTS2D line (empty
 * allowed; end of file counts as empty).  Numbers go through strtold and are
 * then rounded to double, exactly as COLMAP's std::stold does; for the
 * 17-digit text we write this is the same value as strtod, for arbitrary text
 * it reproduces COLMAP's (double-rounded) value.  A NAME is the rest of the
 * image line after CAMERA_ID, so names may contain spaces. */
#include "colmap_ext/st_model.h"
#include "colmap_ext/st_model_priv.h"
#include "core/st_error.h"

#include <float.h>
#include <inttypes.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
  const char *p, *end;
  size_t lineno;
} lines_t;

static int is_ws(char c) { return c == ' ' || c == '\t' || c == '\r' || c == '\v' || c == '\f'; }

/* Next raw line (trimmed); returns 0 at end of input. */
static int next_raw(lines_t *L, const char **s, size_t *n) {
  if (L->p >= L->end) return 0;
  const char *nl = memchr(L->p, '\n', (size_t)(L->end - L->p));
  const char *e = nl ? nl : L->end;
  const char *b = L->p;
  L->p = nl ? nl + 1 : L->end;
  L->lineno++;
  while (b < e && is_ws(*b)) b++;
  while (e > b && is_ws(e[-1])) e--;
  *s = b, *n = (size_t)(e - b);
  return 1;
}

/* Next line that is neither blank nor a comment. */
static int next_data(lines_t *L, const char **s, size_t *n) {
  while (next_raw(L, s, n))
    if (*n && **s != '#') return 1;
  return 0;
}

typedef struct {
  const char *p, *end;
} toks_t;

static int next_tok(toks_t *T, const char **t, size_t *n) {
  while (T->p < T->end && is_ws(*T->p)) T->p++;
  if (T->p >= T->end) return 0;
  const char *b = T->p;
  while (T->p < T->end && !is_ws(*T->p)) T->p++;
  *t = b, *n = (size_t)(T->p - b);
  return 1;
}

static size_t count_toks(const char *s, size_t n) {
  toks_t T = {s, s + n};
  const char *t;
  size_t k, c = 0;
  while (next_tok(&T, &t, &k)) c++;
  return c;
}

static int parse_u64(const char *t, size_t n, uint64_t *v) {
  if (n == 0 || n > 20) return -1;
  uint64_t x = 0;
  for (size_t i = 0; i < n; i++) {
    if (t[i] < '0' || t[i] > '9') return -1;
    unsigned d = (unsigned)(t[i] - '0');
    if (x > (UINT64_MAX - d) / 10) return -1;
    x = x * 10 + d;
  }
  *v = x;
  return 0;
}

static int parse_u32(const char *t, size_t n, uint32_t *v) {
  uint64_t x;
  if (parse_u64(t, n, &x) || x > UINT32_MAX) return -1;
  *v = (uint32_t)x;
  return 0;
}

static int parse_f64(const char *t, size_t n, double *v) {
  char tmp[512];
  if (n == 0 || n >= sizeof tmp) return -1;
  memcpy(tmp, t, n);
  tmp[n] = 0;
  char *e;
  long double x = strtold(tmp, &e);
  /* Finite and inside double's range, so the conversion below is defined. */
  if (e != tmp + n || !isfinite(x) || fabsl(x) > (long double)DBL_MAX) return -1;
  *v = (double)x;
  return 0;
}

static int bad_field(const char *what, size_t line, const char *kind, size_t rec, const char *field, const char *t,
                     size_t n) {
  return st_error_set(ST_ERR_FORMAT, "%s:%zu: %s record %zu: bad %s '%.*s'", what, line, kind, rec, field,
                      (int)(n > 40 ? 40 : n), t);
}

static int missing_field(const char *what, size_t line, const char *kind, size_t rec, const char *field) {
  return st_error_set(ST_ERR_FORMAT, "%s:%zu: %s record %zu: missing %s", what, line, kind, rec, field);
}

/* Geometric growth keeps reading a million records at ~20 reallocs. */
static int grow(void **arr, size_t *cap, size_t need, size_t elem, const char *what) {
  if (need <= *cap) return ST_OK;
  size_t nc = *cap ? *cap * 2 : 64;
  while (nc < need) nc *= 2;
  if (nc > SIZE_MAX / elem) return st_error_set(ST_ERR_NOMEM, "%s: too many records", what);
  void *p = realloc(*arr, nc * elem);
  if (!p) return st_error_set(ST_ERR_NOMEM, "%s: out of memory", what);
  memset((char *)p + *cap * elem, 0, (nc - *cap) * elem);
  *arr = p, *cap = nc;
  return ST_OK;
}

static int check_nul(const char *what, const uint8_t *buf, size_t len) {
  const uint8_t *z = memchr(buf, 0, len);
  if (z) return st_error_set(ST_ERR_FORMAT, "%s: NUL byte at offset %zu: not a text file", what, (size_t)(z - buf));
  return ST_OK;
}

int st_model__parse_cameras_txt(const uint8_t *buf, size_t len, const char *what, st_camera **out, size_t *n) {
  int rc = check_nul(what, buf, len);
  if (rc) return rc;
  lines_t L = {(const char *)buf, (const char *)buf + len, 0};
  st_camera *cams = NULL;
  size_t cnt = 0, cap = 0;
  const char *s, *t;
  size_t sn, tn;
  while (rc == ST_OK && next_data(&L, &s, &sn)) {
    if ((rc = grow((void **)&cams, &cap, cnt + 1, sizeof *cams, what))) break;
    st_camera *c = &cams[cnt];
    size_t i = cnt++;
    toks_t T = {s, s + sn};
    if (!next_tok(&T, &t, &tn)) { rc = missing_field(what, L.lineno, "camera", i, "CAMERA_ID"); break; }
    if (parse_u32(t, tn, &c->camera_id)) { rc = bad_field(what, L.lineno, "camera", i, "CAMERA_ID", t, tn); break; }
    if (!next_tok(&T, &t, &tn)) { rc = missing_field(what, L.lineno, "camera", i, "MODEL"); break; }
    char name[64];
    snprintf(name, sizeof name, "%.*s", (int)(tn < 63 ? tn : 63), t);
    c->model_id = tn < 63 ? st_camera_model_from_name(name) : -1;
    if (c->model_id < 0) {
      rc = st_error_set(ST_ERR_FORMAT, "%s:%zu: camera record %zu (camera_id %" PRIu32 "): unknown camera model '%.*s'",
                        what, L.lineno, i, c->camera_id, (int)(tn > 40 ? 40 : tn), t);
      break;
    }
    if (!next_tok(&T, &t, &tn)) { rc = missing_field(what, L.lineno, "camera", i, "WIDTH"); break; }
    if (parse_u64(t, tn, &c->width)) { rc = bad_field(what, L.lineno, "camera", i, "WIDTH", t, tn); break; }
    if (!next_tok(&T, &t, &tn)) { rc = missing_field(what, L.lineno, "camera", i, "HEIGHT"); break; }
    if (parse_u64(t, tn, &c->height)) { rc = bad_field(what, L.lineno, "camera", i, "HEIGHT", t, tn); break; }
    int np = st_camera_model_num_params(c->model_id);
    size_t have = count_toks(T.p, (size_t)(T.end - T.p));
    if (np < 0 || have != (size_t)np) {
      rc = st_error_set(ST_ERR_FORMAT, "%s:%zu: camera record %zu (camera_id %" PRIu32 "): %s takes %d parameters, got %zu",
                        what, L.lineno, i, c->camera_id, name, np, have);
      break;
    }
    for (int k = 0; k < np && rc == ST_OK; k++) {
      next_tok(&T, &t, &tn);
      if (parse_f64(t, tn, &c->params[k])) rc = bad_field(what, L.lineno, "camera", i, "parameter", t, tn);
    }
    if (rc == ST_OK) rc = st_model__check_camera(c, what, i);
  }
  if (rc == ST_OK) rc = st_model__dup_cameras(cams, cnt, what);
  if (rc != ST_OK) {
    free(cams);
    return rc;
  }
  *out = cams, *n = cnt;
  return ST_OK;
}

int st_model__parse_images_txt(const uint8_t *buf, size_t len, const char *what, unsigned flags, st_image_rec **out,
                               size_t *n) {
  int rc = check_nul(what, buf, len);
  if (rc) return rc;
  lines_t L = {(const char *)buf, (const char *)buf + len, 0};
  st_image_rec *ims = NULL;
  size_t cnt = 0, cap = 0;
  const char *s, *t;
  size_t sn, tn;
  static const char *const pose_names[7] = {"QW", "QX", "QY", "QZ", "TX", "TY", "TZ"};
  while (rc == ST_OK && next_data(&L, &s, &sn)) {
    if ((rc = grow((void **)&ims, &cap, cnt + 1, sizeof *ims, what))) break;
    st_image_rec *im = &ims[cnt];
    size_t i = cnt++;
    toks_t T = {s, s + sn};
    if (!next_tok(&T, &t, &tn)) { rc = missing_field(what, L.lineno, "image", i, "IMAGE_ID"); break; }
    if (parse_u32(t, tn, &im->image_id)) { rc = bad_field(what, L.lineno, "image", i, "IMAGE_ID", t, tn); break; }
    for (int k = 0; k < 7 && rc == ST_OK; k++) {
      double *dst = k < 4 ? &im->qvec[k] : &im->tvec[k - 4];
      if (!next_tok(&T, &t, &tn)) rc = missing_field(what, L.lineno, "image", i, pose_names[k]);
      else if (parse_f64(t, tn, dst)) rc = bad_field(what, L.lineno, "image", i, pose_names[k], t, tn);
    }
    if (rc) break;
    if (!next_tok(&T, &t, &tn)) { rc = missing_field(what, L.lineno, "image", i, "CAMERA_ID"); break; }
    if (parse_u32(t, tn, &im->camera_id)) { rc = bad_field(what, L.lineno, "image", i, "CAMERA_ID", t, tn); break; }
    while (T.p < T.end && is_ws(*T.p)) T.p++;
    if (T.p >= T.end) { rc = missing_field(what, L.lineno, "image", i, "NAME"); break; }
    size_t nl = (size_t)(T.end - T.p);
    im->name = malloc(nl + 1);
    if (!im->name) { rc = st_error_set(ST_ERR_NOMEM, "%s: out of memory", what); break; }
    memcpy(im->name, T.p, nl);
    im->name[nl] = 0;
    size_t pose_line = L.lineno;
    if ((rc = st_model__qvec_in(im->qvec, flags, what, i, im->image_id))) {
      st_error_wrap(rc, "line %zu", pose_line);
      break;
    }
    /* POINTS2D line: always the next line, even when blank. */
    if (!next_raw(&L, &s, &sn)) sn = 0;
    size_t nt = count_toks(s, sn);
    if (nt % 3) {
      rc = st_error_set(ST_ERR_FORMAT,
                        "%s:%zu: image record %zu (image_id %" PRIu32 "): POINTS2D has %zu numbers, not a multiple of 3",
                        what, L.lineno, i, im->image_id, nt);
      break;
    }
    size_t np = nt / 3;
    if (np) {
      im->xy = malloc(np * 2 * sizeof *im->xy);
      im->point3D_ids = malloc(np * sizeof *im->point3D_ids);
      if (!im->xy || !im->point3D_ids) { rc = st_error_set(ST_ERR_NOMEM, "%s: out of memory", what); break; }
    }
    im->num_points2D = np;
    T.p = s, T.end = s + sn;
    for (size_t j = 0; j < np && rc == ST_OK; j++) {
      next_tok(&T, &t, &tn);
      if (parse_f64(t, tn, &im->xy[2 * j])) { rc = bad_field(what, L.lineno, "image", i, "point2D X", t, tn); break; }
      next_tok(&T, &t, &tn);
      if (parse_f64(t, tn, &im->xy[2 * j + 1])) { rc = bad_field(what, L.lineno, "image", i, "point2D Y", t, tn); break; }
      next_tok(&T, &t, &tn);
      if (tn == 2 && t[0] == '-' && t[1] == '1') im->point3D_ids[j] = ST_INVALID_POINT3D_ID;
      else if (parse_u64(t, tn, &im->point3D_ids[j]) || im->point3D_ids[j] == ST_INVALID_POINT3D_ID)
        rc = bad_field(what, L.lineno, "image", i, "POINT3D_ID", t, tn);
    }
    if (rc == ST_OK) rc = st_model__check_image(im, what, i, ST_MODEL_QNORM_READ_TOL);
  }
  if (rc == ST_OK) rc = st_model__dup_images(ims, cnt, what);
  if (rc != ST_OK) {
    st_model_free_images(ims, cnt);
    return rc;
  }
  *out = ims, *n = cnt;
  return ST_OK;
}

int st_model__parse_points_txt(const uint8_t *buf, size_t len, const char *what, st_point3d **out, size_t *n) {
  int rc = check_nul(what, buf, len);
  if (rc) return rc;
  lines_t L = {(const char *)buf, (const char *)buf + len, 0};
  st_point3d *pts = NULL;
  size_t cnt = 0, cap = 0;
  const char *s, *t;
  size_t sn, tn;
  static const char *const names[7] = {"X", "Y", "Z", "R", "G", "B", "ERROR"};
  while (rc == ST_OK && next_data(&L, &s, &sn)) {
    if ((rc = grow((void **)&pts, &cap, cnt + 1, sizeof *pts, what))) break;
    st_point3d *p = &pts[cnt];
    size_t i = cnt++;
    toks_t T = {s, s + sn};
    if (!next_tok(&T, &t, &tn)) { rc = missing_field(what, L.lineno, "point3D", i, "POINT3D_ID"); break; }
    if (parse_u64(t, tn, &p->point3D_id)) { rc = bad_field(what, L.lineno, "point3D", i, "POINT3D_ID", t, tn); break; }
    for (int k = 0; k < 7 && rc == ST_OK; k++) {
      if (!next_tok(&T, &t, &tn)) { rc = missing_field(what, L.lineno, "point3D", i, names[k]); break; }
      if (k < 3 || k == 6) {
        if (parse_f64(t, tn, k < 3 ? &p->xyz[k] : &p->error)) rc = bad_field(what, L.lineno, "point3D", i, names[k], t, tn);
      } else {
        uint64_t c;
        if (parse_u64(t, tn, &c) || c > 255) rc = bad_field(what, L.lineno, "point3D", i, names[k], t, tn);
        else p->rgb[k - 3] = (uint8_t)c;
      }
    }
    if (rc) break;
    size_t nt = count_toks(T.p, (size_t)(T.end - T.p));
    if (nt % 2) {
      rc = st_error_set(ST_ERR_FORMAT, "%s:%zu: point3D record %zu (point3D_id %" PRIu64 "): TRACK has %zu numbers, not pairs",
                        what, L.lineno, i, p->point3D_id, nt);
      break;
    }
    if (nt) {
      p->track = malloc(nt * sizeof *p->track);
      if (!p->track) { rc = st_error_set(ST_ERR_NOMEM, "%s: out of memory", what); break; }
    }
    p->track_length = nt / 2;
    for (size_t k = 0; k < nt && rc == ST_OK; k++) {
      next_tok(&T, &t, &tn);
      if (parse_u32(t, tn, &p->track[k]))
        rc = bad_field(what, L.lineno, "point3D", i, k % 2 ? "track POINT2D_IDX" : "track IMAGE_ID", t, tn);
    }
    if (rc == ST_OK) rc = st_model__check_point(p, what, i);
  }
  if (rc == ST_OK) rc = st_model__dup_points(pts, cnt, what);
  if (rc != ST_OK) {
    st_model_free_points(pts, cnt);
    return rc;
  }
  *out = pts, *n = cnt;
  return ST_OK;
}

/* --------------------------------------------------------------- writing */

int st_model__write_txt(FILE *fp, const st_model *m, st_model_part part, unsigned flags) {
  if (part == ST_MODEL_CAMERAS) {
    fprintf(fp, "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
                "# Number of cameras: %zu\n", m->num_cameras);
    for (size_t i = 0; i < m->num_cameras; i++) {
      const st_camera *c = &m->cameras[i];
      const char *name = st_camera_model_name(c->model_id);
      int np = st_camera_model_num_params(c->model_id);
      if (!name || np < 0)
        return st_error_set(ST_ERR_ARG, "camera record %zu (camera_id %" PRIu32 "): unknown model id %" PRId32, i,
                            c->camera_id, c->model_id);
      fprintf(fp, "%" PRIu32 " %s %" PRIu64 " %" PRIu64, c->camera_id, name, c->width, c->height);
      for (int k = 0; k < np; k++) fprintf(fp, " %.17g", c->params[k]);
      fputc('\n', fp);
    }
  } else if (part == ST_MODEL_IMAGES) {
    fprintf(fp, "# Image list with two lines of data per image:\n"
                "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
                "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
                "# Number of images: %zu, mean observations per image: %.17g\n",
            m->num_images, st_model__mean_obs(m));
    for (size_t i = 0; i < m->num_images; i++) {
      const st_image_rec *im = &m->images[i];
      const char *nm = im->name ? im->name : "";
      size_t nl = strlen(nm);
      if (!nl || strpbrk(nm, "\n\r") || is_ws(nm[0]) || is_ws(nm[nl - 1]))
        return st_error_set(ST_ERR_ARG, "image record %zu (image_id %" PRIu32 "): name '%s' cannot be stored in text", i,
                            im->image_id, nm);
      double q[4];
      st_model__qvec_out(im->qvec, flags, q);
      fprintf(fp, "%" PRIu32 " %.17g %.17g %.17g %.17g %.17g %.17g %.17g %" PRIu32 " %s\n", im->image_id, q[0], q[1], q[2],
              q[3], im->tvec[0], im->tvec[1], im->tvec[2], im->camera_id, nm);
      for (uint64_t j = 0; j < im->num_points2D; j++) {
        if (j) fputc(' ', fp);
        if (im->point3D_ids[j] == ST_INVALID_POINT3D_ID)
          fprintf(fp, "%.17g %.17g -1", im->xy[2 * j], im->xy[2 * j + 1]);
        else
          fprintf(fp, "%.17g %.17g %" PRIu64, im->xy[2 * j], im->xy[2 * j + 1], im->point3D_ids[j]);
      }
      fputc('\n', fp);
    }
  } else if (part == ST_MODEL_POINTS3D) {
    fprintf(fp, "# 3D point list with one line of data per point:\n"
                "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
                "# Number of points: %zu, mean track length: %.17g\n",
            m->num_points, st_model__mean_track(m));
    for (size_t i = 0; i < m->num_points; i++) {
      const st_point3d *p = &m->points[i];
      fprintf(fp, "%" PRIu64 " %.17g %.17g %.17g %d %d %d %.17g", p->point3D_id, p->xyz[0], p->xyz[1], p->xyz[2], p->rgb[0],
              p->rgb[1], p->rgb[2], p->error);
      for (uint64_t t = 0; t < p->track_length; t++) fprintf(fp, " %" PRIu32 " %" PRIu32, p->track[2 * t], p->track[2 * t + 1]);
      /* COLMAP 3.8 leaves a trailing space after ERROR when the track is
       * empty (measured with its model_converter). */
      if (!p->track_length) fputc(' ', fp);
      fputc('\n', fp);
    }
  } else {
    return st_error_set(ST_ERR_ARG, "unknown model part %d", (int)part);
  }
  if (ferror(fp)) return st_error_set(ST_ERR_IO, "write failed");
  return ST_OK;
}
