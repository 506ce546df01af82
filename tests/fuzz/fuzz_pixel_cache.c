/* libFuzzer target: the pixel cache file reader (st_pixel_cache_open on a
 * kept cache, then gather and get_image when it is accepted).  The first
 * byte picks the input: even, the bytes are the whole file (magic, size,
 * table and checksum checks); odd, a valid cache built once is corrupted at
 * fuzz-chosen offsets (the tile data carries no checksum, so reads must
 * survive any halves, NaN and Inf included). */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "colmap_ext/st_pixel_cache.h"
#include "core/st_error.h"

#define NI 2
static const int64_t k_w[NI] = {40, 33}, k_h[NI] = {30, 17};
static const uint64_t k_key = 7;
static char g_dir[64], g_path[128];
static uint8_t *g_valid;
static size_t g_vlen;

static int open_cache(st_pixel_cache **c, int *reused) {
  st_pixel_cache_config cfg = {g_dir, 1, k_key};
  return st_pixel_cache_open(c, &cfg, NI, k_w, k_h, reused);
}

static void cleanup(void) {
  remove(g_path);
  remove(g_dir);
}

static void init_once(void) {
  if (g_valid) return;
  snprintf(g_dir, sizeof g_dir, "/tmp/fuzz_pixel_cache_XXXXXX");
  if (!mkdtemp(g_dir)) abort();
  snprintf(g_path, sizeof g_path, "%s/%s", g_dir, ST_PIXEL_CACHE_NAME);
  atexit(cleanup); /* libFuzzer ends with exit(): leave no files behind */
  st_pixel_cache *c;
  int reused = 0;
  if (open_cache(&c, &reused) || reused) abort();
  for (int i = 0; i < NI; i++) {
    st_image img;
    if (st_image_alloc(&img, k_w[i], k_h[i], 3)) abort();
    for (int64_t p = 0; p < k_w[i] * k_h[i] * 3; p++) img.pixels[p] = (float)(p % 97) / 96.0f;
    if (st_pixel_cache_put_image(c, (size_t)i, &img)) abort();
    st_image_free(&img);
  }
  if (st_pixel_cache_finish(c)) abort();
  st_pixel_cache_free(c);
  FILE *f = fopen(g_path, "rb");
  if (!f || fseek(f, 0, SEEK_END)) abort();
  long n = ftell(f);
  if (n <= 0 || fseek(f, 0, SEEK_SET)) abort();
  g_vlen = (size_t)n;
  g_valid = malloc(g_vlen);
  if (!g_valid || fread(g_valid, 1, g_vlen, f) != g_vlen) abort();
  fclose(f);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
  init_once();
  if (size < 1) return 0;
  uint8_t *file;
  size_t flen;
  if (data[0] & 1) {
    flen = g_vlen;
    file = malloc(flen);
    if (!file) return 0;
    memcpy(file, g_valid, flen);
    for (size_t k = 1; k + 5 <= size; k += 5) {
      uint32_t off;
      memcpy(&off, data + k, 4);
      file[off % flen] ^= data[k + 4];
    }
  } else {
    flen = size - 1;
    file = malloc(flen ? flen : 1);
    if (!file) return 0;
    memcpy(file, data + 1, flen);
  }
  FILE *f = fopen(g_path, "wb");
  if (!f) abort();
  if (flen && fwrite(file, 1, flen, f) != flen) abort();
  fclose(f);
  free(file);
  st_pixel_cache *c = NULL;
  int reused = 0;
  if (open_cache(&c, &reused) == 0) {
    if (reused) {
      /* every pixel of image 0 and a corner of image 1 (ASan checks the reads) */
      enum { N = 40 * 30 + 1 };
      static uint32_t im[N], x[N], y[N];
      static float r[N], g[N], b[N];
      for (uint32_t p = 0; p < 40 * 30; p++) im[p] = 0, x[p] = p % 40, y[p] = p / 40;
      im[N - 1] = 1, x[N - 1] = 32, y[N - 1] = 16;
      if (st_pixel_cache_gather(c, N, im, x, y, r, g, b)) abort(); /* indices are valid: must succeed */
      st_image out;
      if (st_pixel_cache_get_image(c, 1, &out) == 0) st_image_free(&out);
    }
    st_pixel_cache_free(c);
  }
  st_error_clear();
  return 0;
}
