/* Field checkpoints (st_field_save / st_field_load).
 *
 * Format, little-endian, version 2:
 *   "STFIELD\0"  u32 version  u32 config_bytes (= 96)
 *   config: 14 x i32 (n_levels n_features log2_table_size base_resolution
 *           max_resolution density_hidden geo_features color_hidden color_layers
 *           view_dependent dir_sh_degree medium_kind medium_hidden medium_origin),
 *           2 x f32 (medium_sigma_init medium_cmed_init),
 *           4 x f32 (medium_origin_center[3] medium_origin_scale), u64 seed
 *   u64 adam_step
 *   4 groups: u64 count, f32 params[count], f32 adam_m[count], f32 adam_v[count]
 *   u64 extra_size, extra bytes (trainer state, opaque here)
 *   u64 FNV-1a 64 of every byte before it
 * Version 1 (config_bytes 76: 13 ints, no medium_origin, no origin frame) is
 * still read, as a medium that does not see the origin.
 * Pending gradients are not saved (a loaded field starts with zero grads). */
#include <stdlib.h>
#include <string.h>

#include "core/st_error.h"
#include "core/st_fs.h"
#include "field/st_field_priv.h"

#define CKPT_MAGIC "STFIELD"
#define CKPT_VERSION 2u
#define CKPT_CONFIG_BYTES 96u
#define CKPT_V1_CONFIG_BYTES 76u

typedef struct {
  FILE *fp;
  uint64_t h;
  int err;
} wr;

static void fnv(uint64_t *h, const void *p, size_t n) {
  const uint8_t *b = p;
  uint64_t x = *h;
  for (size_t k = 0; k < n; k++) {
    x ^= b[k];
    x *= 1099511628211ull;
  }
  *h = x;
}

static void put(wr *w, const void *p, size_t n) {
  if (w->err || n == 0) return;
  fnv(&w->h, p, n);
  if (fwrite(p, 1, n, w->fp) != n) w->err = 1;
}
static void put_u32(wr *w, uint32_t v) { put(w, &v, 4); }
static void put_i32(wr *w, int32_t v) { put(w, &v, 4); }
static void put_u64(wr *w, uint64_t v) { put(w, &v, 8); }
static void put_f32(wr *w, float v) { put(w, &v, 4); }

int st_field_save(const st_field *f, const char *path, const void *extra, size_t extra_size) {
  st_afile *af;
  int rc = st_afile_open(&af, path);
  if (rc) return rc;
  wr w = {st_afile_fp(af), 1469598103934665603ull, 0};
  const st_field_config *c = &f->cfg;
  put(&w, CKPT_MAGIC, 8);
  put_u32(&w, CKPT_VERSION);
  put_u32(&w, CKPT_CONFIG_BYTES);
  int32_t ints[14] = {c->n_levels,      c->n_features,   c->log2_table_size, c->base_resolution, c->max_resolution,
                      c->density_hidden, c->geo_features, c->color_hidden,    c->color_layers,    c->view_dependent,
                      c->dir_sh_degree, c->medium_kind,  c->medium_hidden,   c->medium_origin};
  for (int k = 0; k < 14; k++) put_i32(&w, ints[k]);
  put_f32(&w, c->medium_sigma_init);
  put_f32(&w, c->medium_cmed_init);
  for (int k = 0; k < 3; k++) put_f32(&w, c->medium_origin_center[k]);
  put_f32(&w, c->medium_origin_scale);
  put_u64(&w, c->seed);
  put_u64(&w, f->step);
  for (int g = 0; g < ST_NGROUPS; g++) {
    put_u64(&w, f->count[g]);
    put(&w, f->p[g], f->count[g] * sizeof(float));
    put(&w, f->m[g], f->count[g] * sizeof(float));
    put(&w, f->v[g], f->count[g] * sizeof(float));
  }
  put_u64(&w, extra ? extra_size : 0);
  if (extra) put(&w, extra, extra_size);
  uint64_t h = w.h;
  put_u64(&w, h);
  if (w.err) {
    st_afile_abort(af);
    return st_error_set(ST_ERR_IO, "%s: write failed", path);
  }
  return st_afile_commit(af);
}

typedef struct {
  const uint8_t *p;
  size_t n, at;
} rd;

static int get(rd *r, void *dst, size_t n) {
  if (n > r->n - r->at) return 0;
  memcpy(dst, r->p + r->at, n);
  r->at += n;
  return 1;
}

int st_field_load(st_field **out, const char *path, void **extra, size_t *extra_size) {
  *out = NULL;
  if (extra) *extra = NULL;
  if (extra_size) *extra_size = 0;
  uint8_t *data;
  size_t size;
  int rc = st_read_file(path, &data, &size);
  if (rc) return rc;
  rd r = {data, size, 0};
  st_field *f = NULL;
  char magic[8];
  uint32_t ver = 0, cbytes = 0;
  if (!get(&r, magic, 8) || memcmp(magic, CKPT_MAGIC, 8)) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: not a seathru field checkpoint (bad magic)", path);
    goto fail;
  }
  if (!get(&r, &ver, 4) || ver < 1 || ver > CKPT_VERSION) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: checkpoint version %u, this build reads 1..%u", path, ver, CKPT_VERSION);
    goto fail;
  }
  if (!get(&r, &cbytes, 4) || cbytes != (ver == 1 ? CKPT_V1_CONFIG_BYTES : CKPT_CONFIG_BYTES)) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: truncated or unexpected config block", path);
    goto fail;
  }
  /* checksum first: a truncated or corrupted file fails here with one clear message */
  {
    uint64_t h = 1469598103934665603ull, stored;
    fnv(&h, data, size - 8);
    memcpy(&stored, data + size - 8, 8);
    if (h != stored) {
      rc = st_error_set(ST_ERR_FORMAT, "%s: checksum mismatch (file truncated or corrupted, %zu bytes)", path, size);
      goto fail;
    }
  }
  st_field_config c;
  memset(&c, 0, sizeof c);
  int32_t ints[14] = {0};
  uint64_t step;
  const size_t nints = ver == 1 ? 13 : 14;
  c.medium_origin_scale = 1.0f;
  if (!get(&r, ints, nints * sizeof ints[0]) || !get(&r, &c.medium_sigma_init, 4) ||
      !get(&r, &c.medium_cmed_init, 4) ||
      (ver >= 2 && (!get(&r, c.medium_origin_center, 12) || !get(&r, &c.medium_origin_scale, 4))) ||
      !get(&r, &c.seed, 8) || !get(&r, &step, 8)) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: truncated header", path);
    goto fail;
  }
  c.n_levels = ints[0];
  c.n_features = ints[1];
  c.log2_table_size = ints[2];
  c.base_resolution = ints[3];
  c.max_resolution = ints[4];
  c.density_hidden = ints[5];
  c.geo_features = ints[6];
  c.color_hidden = ints[7];
  c.color_layers = ints[8];
  c.view_dependent = ints[9];
  c.dir_sh_degree = ints[10];
  c.medium_kind = ints[11];
  c.medium_hidden = ints[12];
  c.medium_origin = ints[13];
  /* the file must hold the parameters its config implies before the field
   * is allocated: a corrupt config cannot ask for gigabytes.  One pass
   * checks every group's count and length and notes where its values start. */
  size_t want[ST_NGROUPS], group_at[ST_NGROUPS];
  rc = st_field_config_param_counts(&c, want);
  if (rc) {
    rc = st_error_wrap(rc, "%s: invalid config", path);
    goto fail;
  }
  for (int g = 0; g < ST_NGROUPS; g++) {
    uint64_t cnt;
    if (!get(&r, &cnt, 8)) {
      rc = st_error_set(ST_ERR_FORMAT, "%s: truncated before parameter group %d", path, g);
      goto fail;
    }
    if (cnt != want[g]) {
      rc = st_error_set(ST_ERR_FORMAT, "%s: parameter group %d has %llu values, the config implies %zu", path, g,
                        (unsigned long long)cnt, want[g]);
      goto fail;
    }
    if (want[g] > (r.n - r.at) / (3 * sizeof(float))) {
      rc = st_error_set(ST_ERR_FORMAT, "%s: truncated in parameter group %d", path, g);
      goto fail;
    }
    group_at[g] = r.at;
    r.at += 3 * want[g] * sizeof(float);
  }
  rc = st_field_create(&f, &c);
  if (rc) {
    rc = st_error_wrap(rc, "%s: invalid config", path);
    goto fail;
  }
  f->step = step;
  for (int g = 0; g < ST_NGROUPS; g++) {
    size_t bytes = f->count[g] * sizeof(float);
    const uint8_t *src = r.p + group_at[g];
    memcpy(f->p[g], src, bytes);
    memcpy(f->m[g], src + bytes, bytes);
    memcpy(f->v[g], src + 2 * bytes, bytes);
  }
  uint64_t xs;
  if (!get(&r, &xs, 8) || xs != r.n - r.at - 8) {
    rc = st_error_set(ST_ERR_FORMAT, "%s: bad trainer-state size", path);
    goto fail;
  }
  if (extra) {
    *extra = malloc(xs ? xs : 1);
    if (!*extra) {
      rc = st_error_set(ST_ERR_NOMEM, "%s: out of memory for %llu bytes of trainer state", path, (unsigned long long)xs);
      goto fail;
    }
    memcpy(*extra, r.p + r.at, xs);
    if (extra_size) *extra_size = xs;
  }
  free(data);
  /* exact zeros on every direction weight do not arise by training: they
   * are st_field_set_medium_isotropic's, to be kept */
  f->med_iso = f->cfg.medium_kind != ST_MEDIUM_NONE && st_field_medium_weights_isotropic(f);
  *out = f;
  return ST_OK;
fail:
  st_field_free(f);
  free(data);
  return rc;
}
