/* libFuzzer target: the field checkpoint reader (st_field_load), then a
 * medium and object forward on the loaded field when it is accepted.  The
 * first byte picks the input: 0 mod 3, the bytes are the whole file (magic,
 * version, config size, checksum); 1, a valid checkpoint (version 2 with the
 * origin-aware medium, or with bit 2 set the same field written as
 * version 1) corrupted at fuzz-chosen offsets (the checksum rejects it); 2,
 * the same corruption with the checksum recomputed, so the config checks,
 * the group sizes against the config and the trainer-state size are what
 * refuse it, and a config that asks for more than the file holds must be
 * refused before the field is allocated. */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "core/st_error.h"
#include "field/st_field.h"

static char g_path[64];
static uint8_t *g_valid[2];
static size_t g_vlen[2];

static void cleanup(void) { remove(g_path); }

static uint8_t *read_all(const char *path, size_t *n) {
  FILE *f = fopen(path, "rb");
  if (!f || fseek(f, 0, SEEK_END)) abort();
  long len = ftell(f);
  if (len <= 0 || fseek(f, 0, SEEK_SET)) abort();
  uint8_t *b = malloc((size_t)len);
  if (!b || fread(b, 1, (size_t)len, f) != (size_t)len) abort();
  fclose(f);
  *n = (size_t)len;
  return b;
}

static uint64_t fnv(const uint8_t *p, size_t n) {
  uint64_t h = 1469598103934665603ull;
  for (size_t k = 0; k < n; k++) h = (h ^ p[k]) * 1099511628211ull;
  return h;
}

static void init_once(void) {
  if (g_valid[0]) return;
  int fd;
  snprintf(g_path, sizeof g_path, "/tmp/fuzz_field_ckpt_XXXXXX");
  if ((fd = mkstemp(g_path)) < 0) abort();
  close(fd);
  atexit(cleanup); /* libFuzzer ends with exit(): leave no files behind */
  st_field_config c;
  st_field_config_default(&c);
  c.n_levels = 3, c.n_features = 2, c.log2_table_size = 6, c.base_resolution = 2, c.max_resolution = 8;
  c.density_hidden = 4, c.geo_features = 3, c.color_hidden = 4, c.color_layers = 1, c.medium_hidden = 4;
  c.dir_sh_degree = 2;
  c.medium_origin = 1, c.medium_origin_scale = 2.0f;
  st_field *f;
  if (st_field_create(&f, &c)) abort();
  const char extra[] = "trainer";
  if (st_field_save(f, g_path, extra, sizeof extra)) abort();
  st_field_free(f);
  g_valid[0] = read_all(g_path, &g_vlen[0]);
  /* the version-1 layout of a field without the origin: 13 config ints,
   * no origin frame (12 + 13*4 + 8, then seed onwards) */
  c.medium_origin = 0, c.medium_origin_scale = 1.0f;
  if (st_field_create(&f, &c) || st_field_save(f, g_path, extra, sizeof extra)) abort();
  st_field_free(f);
  size_t n2;
  uint8_t *v2 = read_all(g_path, &n2);
  const size_t cfg_at = 16, tail_at = cfg_at + 14 * 4 + 8 + 16;
  uint8_t *v1 = malloc(n2);
  if (!v1) abort();
  size_t n = 0;
  uint32_t ver = 1, cb = 76;
  memcpy(v1, v2, 8), n = 8;
  memcpy(v1 + n, &ver, 4), n += 4;
  memcpy(v1 + n, &cb, 4), n += 4;
  memcpy(v1 + n, v2 + cfg_at, 13 * 4), n += 13 * 4;
  memcpy(v1 + n, v2 + cfg_at + 14 * 4, 8), n += 8;
  memcpy(v1 + n, v2 + tail_at, n2 - 8 - tail_at), n += n2 - 8 - tail_at;
  uint64_t h = fnv(v1, n);
  memcpy(v1 + n, &h, 8), n += 8;
  free(v2);
  g_valid[1] = v1;
  g_vlen[1] = n;
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  init_once();
  if (size < 1) return 0;
  uint8_t *file;
  size_t flen;
  int mode = data[0] % 3;
  if (mode == 0) {
    flen = size - 1;
    file = malloc(flen ? flen : 1);
    if (!file) return 0;
    memcpy(file, data + 1, flen);
  } else {
    int which = (data[0] >> 2) & 1;
    flen = g_vlen[which];
    file = malloc(flen);
    if (!file) return 0;
    memcpy(file, g_valid[which], flen);
    for (size_t k = 1; k + 5 <= size; k += 5) {
      uint32_t off;
      memcpy(&off, data + k, 4);
      file[off % flen] ^= data[k + 4];
    }
    if (mode == 2 && flen >= 8) {
      uint64_t h = fnv(file, flen - 8);
      memcpy(file + flen - 8, &h, 8);
    }
  }
  FILE *f = fopen(g_path, "wb");
  if (!f) abort();
  if (flen && fwrite(file, 1, flen, f) != flen) abort();
  fclose(f);
  free(file);
  st_field *fl = NULL;
  void *extra = NULL;
  size_t es = 0;
  if (st_field_load(&fl, g_path, &extra, &es) == 0) {
    /* a loaded field must run: a few rays and samples (ASan checks the
     * network's reads against the sizes the config gave) */
    st_field_ws *ws = NULL;
    if (st_field_ws_create(&ws, fl, 4, 4) == 0) {
      float o[4] = {0.1f, -0.2f, 0.3f, 5.0f}, g[4] = {0.2f, 0.5f, 0.7f, 0.9f};
      float dx[4] = {0.6f, 0.0f, 1.0f, 0.0f}, dy[4] = {0.0f, 0.6f, 0.0f, 0.0f}, dz[4] = {0.8f, 0.8f, 0.0f, 1.0f};
      float med[9 * 4], s[4], r[4], gg[4], b[4];
      (void)st_medium_forward(fl, ws, 4, o, o, o, dx, dy, dz, med);
      (void)st_field_forward(fl, ws, 4, g, g, g, dx, dy, dz, s, r, gg, b);
      st_field_ws_free(ws);
    }
    st_field_free(fl);
    free(extra);
  }
  st_error_clear();
  return 0;
}
