#include "colmap_ext/st_whitebalance.h"
#include "core/st_error.h"
#include "core/st_json.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

/* Bin of a value: float bits >> 13 keep exponent + 10 mantissa bits, i.e.
 * 1024 log-spaced bins per octave; monotonic in the value for v >= 0. */
#define WB_EXP_LO 112u /* biased exponent of 2^-15 */
#define WB_OCTAVES 31u /* up to 2^16 */
#define WB_NBINS (WB_OCTAVES * 1024u + 2u)

typedef struct {
  uint64_t count[WB_NBINS];
  float lo[WB_NBINS], hi[WB_NBINS];
} wb_hist;

struct st_wb_accum {
  double percentile;
  int64_t num_pixels, num_images;
  wb_hist h[3];
};

static inline uint32_t wb_bin(float v) {
  if (!(v >= 3.0517578125e-05f)) return 0; /* < 2^-15, negatives */
  if (v >= 65536.0f) return WB_NBINS - 1;
  uint32_t bits;
  memcpy(&bits, &v, sizeof bits);
  return 1u + ((bits >> 13) - (WB_EXP_LO << 10));
}

int st_wb_accum_create(st_wb_accum **out, double percentile) {
  *out = NULL;
  if (!(percentile > 0 && percentile <= 100))
    return st_error_set(ST_ERR_ARG, "white balance percentile %g: must be in (0, 100]", percentile);
  st_wb_accum *a = calloc(1, sizeof *a);
  if (!a) return st_error_set(ST_ERR_NOMEM, "white balance: out of memory");
  a->percentile = percentile;
  *out = a;
  return ST_OK;
}

void st_wb_accum_free(st_wb_accum *a) { free(a); }

int st_wb_accum_add(st_wb_accum *a, const st_image *img) {
  if (!img || !img->pixels || img->channels < 3)
    return st_error_set(ST_ERR_ARG, "white balance: image %lld needs >= 3 channels", (long long)a->num_images);
  const size_t np = (size_t)img->width * (size_t)img->height, nc = (size_t)img->channels;
  for (size_t i = 0; i < np * nc; i++) {
    if (i % nc < 3 && !isfinite(img->pixels[i]))
      return st_error_set(ST_ERR_NUMERIC, "white balance: image %lld has a non-finite value at pixel %zu",
                          (long long)a->num_images, i / nc);
  }
  for (size_t c = 0; c < 3; c++) {
    wb_hist *h = &a->h[c];
    const float *p = img->pixels + c;
    for (size_t i = 0; i < np; i++) {
      float v = p[i * nc];
      if (v < 0) v = 0;
      uint32_t b = wb_bin(v);
      if (h->count[b]++ == 0) {
        h->lo[b] = h->hi[b] = v;
      } else {
        if (v < h->lo[b]) h->lo[b] = v;
        if (v > h->hi[b]) h->hi[b] = v;
      }
    }
  }
  a->num_pixels += (int64_t)np;
  a->num_images++;
  return ST_OK;
}

/* Nearest-rank percentile: the smallest value with at least ceil(p N / 100)
 * values <= it. */
static double hist_percentile(const wb_hist *h, int64_t n, double p) {
  double x = p * (double)n / 100.0;
  /* p*N/100 is computed with rounding error; 99.5% of 1000 must be rank 995. */
  int64_t k = (int64_t)ceil(x - 1e-9 * (x > 1 ? x : 1));
  if (k < 1) k = 1;
  if (k > n) k = n;
  uint64_t cum = 0;
  for (uint32_t b = 0; b < WB_NBINS; b++) {
    uint64_t c = h->count[b];
    if (!c) continue;
    if (cum + c >= (uint64_t)k) {
      uint64_t j = (uint64_t)k - cum; /* 1..c within the bin */
      if (h->lo[b] == h->hi[b] || c == 1) return h->hi[b];
      return (double)h->lo[b] + ((double)h->hi[b] - (double)h->lo[b]) * (double)(j - 1) / (double)(c - 1);
    }
    cum += c;
  }
  return 0;
}

int st_wb_accum_finish(const st_wb_accum *a, st_wb *out) {
  memset(out, 0, sizeof *out);
  if (a->num_pixels == 0) return st_error_set(ST_ERR_STATE, "white balance: no images were added");
  static const char *names[3] = {"red", "green", "blue"};
  for (int c = 0; c < 3; c++) {
    double level = hist_percentile(&a->h[c], a->num_pixels, a->percentile);
    if (!(level > 0))
      return st_error_set(ST_ERR_RANGE,
                          "white balance: the %g-th percentile of the %s channel is 0 over %lld images (black images?)",
                          a->percentile, names[c], (long long)a->num_images);
    out->level[c] = level;
    out->gain[c] = 1.0 / level;
  }
  out->percentile = a->percentile;
  out->num_pixels = a->num_pixels;
  out->num_images = a->num_images;
  return ST_OK;
}

void st_wb_identity(st_wb *wb) {
  memset(wb, 0, sizeof *wb);
  for (int c = 0; c < 3; c++) wb->gain[c] = wb->level[c] = 1;
  wb->percentile = ST_WB_DEFAULT_PERCENTILE;
}

static int wb_scale(const st_wb *wb, st_image *img, int undo) {
  if (!img || !img->pixels || img->channels < 3)
    return st_error_set(ST_ERR_ARG, "white balance: image needs >= 3 channels");
  for (int c = 0; c < 3; c++)
    if (!(wb->gain[c] > 0) || !isfinite(wb->gain[c]))
      return st_error_set(ST_ERR_ARG, "white balance: gain %d = %g is not positive and finite", c, wb->gain[c]);
  const size_t np = (size_t)img->width * (size_t)img->height, nc = (size_t)img->channels;
  const float g[3] = {(float)wb->gain[0], (float)wb->gain[1], (float)wb->gain[2]};
  for (size_t i = 0; i < np; i++) {
    float *p = img->pixels + i * nc;
    for (int c = 0; c < 3; c++) p[c] = undo ? p[c] / g[c] : p[c] * g[c];
  }
  return ST_OK;
}

int st_wb_apply(const st_wb *wb, st_image *img) { return wb_scale(wb, img, 0); }
int st_wb_undo(const st_wb *wb, st_image *img) { return wb_scale(wb, img, 1); }

int st_wb_write_json(const char *path, const st_wb *wb) {
  st_json_writer w;
  st_jw_init(&w, 1);
  st_jw_begin_object(&w);
  st_jw_kv_string(&w, "type", "seathru_white_balance");
  st_jw_kv_int(&w, "version", 1);
  st_jw_kv_string(&w, "method", "per_channel_percentile");
  st_jw_kv_number(&w, "percentile", wb->percentile);
  st_jw_kv_numbers(&w, "gains", wb->gain, 3);
  st_jw_kv_numbers(&w, "levels", wb->level, 3);
  st_jw_kv_int(&w, "num_pixels", wb->num_pixels);
  st_jw_kv_int(&w, "num_images", wb->num_images);
  st_jw_end_object(&w);
  int rc = st_jw_write_file(&w, path);
  st_jw_free(&w);
  return rc;
}

int st_wb_read_json(const char *path, st_wb *wb) {
  memset(wb, 0, sizeof *wb);
  st_json_doc *d;
  int rc = st_json_read_file(&d, path);
  if (rc) return rc;
  const st_json *r = st_json_root(d);
  const char *type = NULL;
  int64_t version = 0;
  if ((rc = st_json_get_string(r, "type", &type, path))) goto done;
  if (strcmp(type, "seathru_white_balance") != 0) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: type is '%s', not a seathru_white_balance file", path, type);
    goto done;
  }
  if ((rc = st_json_get_int64(r, "version", &version, path))) goto done;
  if (version != 1) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: unsupported white balance version %lld", path, (long long)version);
    goto done;
  }
  if ((rc = st_json_get_numbers(r, "gains", wb->gain, 3, path))) goto done;
  if ((rc = st_json_get_number(r, "percentile", &wb->percentile, path))) goto done;
  for (int c = 0; c < 3; c++) {
    if (!(wb->gain[c] > 0)) {
      rc = st_error_set(ST_ERR_FORMAT, "%s: gains[%d] = %g must be positive", path, c, wb->gain[c]);
      goto done;
    }
  }
  /* Levels and counts are informative; levels default to 1/gain. */
  if (st_json_get(r, "levels")) {
    if ((rc = st_json_get_numbers(r, "levels", wb->level, 3, path))) goto done;
  } else {
    for (int c = 0; c < 3; c++) wb->level[c] = 1.0 / wb->gain[c];
  }
  if (st_json_get(r, "num_pixels") && (rc = st_json_get_int64(r, "num_pixels", &wb->num_pixels, path))) goto done;
  if (st_json_get(r, "num_images") && (rc = st_json_get_int64(r, "num_images", &wb->num_images, path))) goto done;
done:
  st_json_doc_free(d);
  if (rc) memset(wb, 0, sizeof *wb);
  return rc;
}
