/* Disk-backed tiled pixel store (colmap_ext/st_pixel_cache.h) through the
 * dataset: a tiny max_pixel_bytes forces it on small workspaces.  Targets
 * equal the source pixels after half rounding, pixel draws stay uniform
 * (and a tile weighting by tile instead of by valid pixels would fail),
 * batches are deterministic, a kept cache is reused and rebuilt when an
 * image changes, corrupt or truncated caches and unusable directories are
 * rejected naming the file, and no temp file is left behind. */
#include "colmap_ext/st_dataset.h"
#include "colmap_ext/st_image.h"
#include "colmap_ext/st_pixel_cache.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_half.h"
#include "tests/st_test.h"

#include <dirent.h>
#include <fcntl.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#define NI 4 /* images: three training views of odd sizes, one test view */
static const int k_w[NI] = {70, 33, 64, 40}, k_h[NI] = {45, 50, 32, 30};
#define TRAIN_PX (70 * 45 + 33 * 50 + 64 * 32)
#define TRAIN_TILES (3 * 2 + 2 * 2 + 2 * 1)

/* Linear value of image k at (x, y), channel c: distinct and not a half. */
static float value(int k, int x, int y, int c, int variant) {
  return 0.013f + (float)((k * 131 + x * 17 + y * 29 + c * 7 + variant * 5) % 997) * 0.0021317f;
}

static void write_exr(const char *path, int k, int variant) {
  st_image img;
  CHECK_OK(st_image_alloc(&img, k_w[k], k_h[k], 3));
  for (int y = 0; y < k_h[k]; y++)
    for (int x = 0; x < k_w[k]; x++)
      for (int c = 0; c < 3; c++) img.pixels[((size_t)y * k_w[k] + x) * 3 + c] = value(k, x, y, c, variant);
  CHECK_OK(st_image_write_exr(path, &img, 0));
  st_image_free(&img);
}

/* A PINHOLE workspace in ws[] (copied: st_test_tmpdir reuses its buffer). */
static void make_ws(const char *name, char *ws, size_t cap) {
  snprintf(ws, cap, "%s", st_test_tmpdir(name));
  char p[4200];
  snprintf(p, sizeof p, "%s/sparse/0", ws);
  CHECK_OK(st_mkdirs(p));
  snprintf(p, sizeof p, "%s/images", ws);
  CHECK_OK(st_mkdirs(p));
  FILE *f;
  snprintf(p, sizeof p, "%s/sparse/0/cameras.txt", ws);
  f = fopen(p, "w");
  for (int k = 0; k < NI; k++)
    fprintf(f, "%d PINHOLE %d %d 50 50 %g %g\n", k + 1, k_w[k], k_h[k], k_w[k] / 2.0, k_h[k] / 2.0);
  fclose(f);
  snprintf(p, sizeof p, "%s/sparse/0/images.txt", ws);
  f = fopen(p, "w");
  for (int k = 0; k < NI; k++) fprintf(f, "%d 1 0 0 0 %g 0 3 %d im%d.exr\n\n", k + 1, 0.2 * k - 0.3, k + 1, k);
  fclose(f);
  snprintf(p, sizeof p, "%s/sparse/0/points3D.txt", ws);
  f = fopen(p, "w");
  for (int i = 0; i < 20; i++)
    fprintf(f, "%d %g %g %g 128 128 128 0.5\n", i + 1, 0.1 * (i % 5) - 0.2, 0.1 * (i / 5) - 0.2, 0.3 * (i % 3));
  fclose(f);
  for (int k = 0; k < NI; k++) {
    snprintf(p, sizeof p, "%s/images/im%d.exr", ws, k);
    write_exr(p, k, 0);
  }
  snprintf(p, sizeof p, "%s/test.txt", ws);
  f = fopen(p, "w");
  fprintf(f, "im3.exr\n");
  fclose(f);
}

/* cache_dir NULL: no cache directory; keep: a named (kept) cache. */
static int load(const char *ws, const char *cache_dir, int keep, uint64_t cap, st_dataset **ds) {
  char tl[4200];
  snprintf(tl, sizeof tl, "%s/test.txt", ws);
  st_dataset_config c;
  st_dataset_config_default(&c);
  c.workspace_path = ws;
  c.test_image_list_path = tl;
  c.max_pixel_bytes = cap;
  c.pixel_cache_dir = cache_dir;
  c.keep_pixel_cache = keep;
  *ds = NULL;
  return st_dataset_load(ds, &c);
}

/* Entries of a directory other than "." and "..". */
static int dir_entries(const char *dir, char *first, size_t cap) {
  DIR *d = opendir(dir);
  if (!d) return -1;
  int n = 0;
  struct dirent *e;
  while ((e = readdir(d)))
    if (strcmp(e->d_name, ".") && strcmp(e->d_name, "..")) {
      if (!n && first) snprintf(first, cap, "%s", e->d_name);
      n++;
    }
  closedir(d);
  return n;
}

static float half_round(float v) { return st_f16_to_f32(st_f32_to_f16(v)); }

ST_TEST(tile_index_covers_each_pixel_once) {
  const int sizes[][2] = {{1, 1}, {31, 33}, {32, 32}, {33, 50}, {70, 45}, {100, 7}};
  for (size_t s = 0; s < sizeof sizes / sizeof sizes[0]; s++) {
    int w = sizes[s][0], h = sizes[s][1];
    int *hits = calloc((size_t)w * h, sizeof *hits);
    uint32_t px0 = UINT32_MAX, py0 = 0, run = 0;
    for (uint64_t l = 0; l < (uint64_t)w * h; l++) {
      uint32_t x0, y0, tw, th;
      st_pixel_tile_of_index(w, h, l, &x0, &y0, &tw, &th);
      CHECK(x0 % ST_PIXEL_TILE == 0 && y0 % ST_PIXEL_TILE == 0 && x0 + tw <= (uint32_t)w && y0 + th <= (uint32_t)h);
      CHECK(tw == ((uint32_t)w - x0 < ST_PIXEL_TILE ? (uint32_t)w - x0 : ST_PIXEL_TILE));
      CHECK(th == ((uint32_t)h - y0 < ST_PIXEL_TILE ? (uint32_t)h - y0 : ST_PIXEL_TILE));
      /* ids of one tile are consecutive, tw*th of them: the k-th of the run
       * names pixel k of the tile, so the mapping is a bijection */
      if (x0 != px0 || y0 != py0) {
        CHECK(run == 0);
        px0 = x0, py0 = y0, run = tw * th;
      }
      uint32_t q = tw * th - run--;
      hits[(size_t)(y0 + q / tw) * w + x0 + q % tw]++;
    }
    CHECK(run == 0);
    for (int i = 0; i < w * h; i++) CHECK(hits[i] == 1);
    free(hits);
  }
}

ST_TEST(cache_targets_are_source_pixels_half_rounded) {
  char ws[4096], cd[4200];
  make_ws("targets", ws, sizeof ws);
  snprintf(cd, sizeof cd, "%s/cache", ws);
  st_dataset *ds, *mem;
  CHECK_OK(load(ws, cd, 0, 1000, &ds));
  CHECK_OK(load(ws, cd, 0, 0, &mem));
  if (!ds || !mem) return;
  int reused = 1;
  CHECK(st_dataset_pixel_cache(ds, &reused) != NULL && reused == 0);
  CHECK(st_dataset_pixel_cache(mem, NULL) == NULL);
  CHECK(st_dataset_bytes_per_pixel(ds) == 6);
  CHECK(st_dataset_signature(ds) == st_dataset_signature(mem));
  CHECK(st_dataset_num_train_pixels(ds) == TRAIN_PX);
  /* the anonymous file is unlinked while in use */
  CHECK(dir_entries(cd, NULL, 0) == 0);
  st_rng rng;
  st_rng_seed(&rng, 11, 3);
  st_ray_batch b, v;
  st_ray_batch_init(&b);
  st_ray_batch_init(&v);
  size_t bad = 0;
  for (int it = 0; it < 5; it++) {
    CHECK_OK(st_dataset_sample_batch(ds, &rng, 999, &b)); /* not a multiple of 16 */
    CHECK(b.n == 999);
    for (size_t i = 0; i < b.n; i++) {
      int k = (int)b.image[i];
      CHECK(k >= 0 && k < 3);
      if (k < 0 || k >= 3) continue;
      int x = (int)(b.pixel[i] % (uint32_t)k_w[k]), y = (int)(b.pixel[i] / (uint32_t)k_w[k]);
      for (int c = 0; c < 3; c++) bad += b.rgb[(size_t)c * b.cap + i] != half_round(value(k, x, y, c, 0));
    }
  }
  CHECK_MSG(bad == 0, "%zu targets differ from the half-rounded source", bad);
  /* the rays are the pixels' rays, as in memory */
  const st_model *m = st_dataset_model(ds);
  const st_image_rec *im0 = &m->images[0];
  float nr, fr;
  st_dataset_near_far(ds, 0, &nr, &fr);
  CHECK_OK(st_rays_for_view(st_model_find_camera(m, im0->camera_id), im0, st_dataset_get_norm(ds), 0, 70 * 45, nr, fr,
                            &v));
  for (size_t i = 0; i < b.n; i++)
    if (b.image[i] == 0) {
      size_t p = b.pixel[i];
      CHECK(v.dx[p] == b.dx[i] && v.dy[p] == b.dy[i] && v.dz[p] == b.dz[i] && v.ox[p] == b.ox[i]);
    }
  /* whole images from the tiles equal the in-memory store's */
  for (size_t i = 0; i < 3; i++) {
    float *a = NULL, *e = NULL;
    int w, h, w2, h2;
    CHECK_OK(st_dataset_image_pixels(ds, i, &a, &w, &h));
    CHECK_OK(st_dataset_image_pixels(mem, i, &e, &w2, &h2));
    CHECK(w == w2 && h == h2 && w == k_w[i] && a && e && !memcmp(a, e, 3 * (size_t)w * h * sizeof *a));
    free(a), free(e);
  }
  st_ray_batch_free(&b);
  st_ray_batch_free(&v);
  st_dataset_free(ds);
  st_dataset_free(mem);
  CHECK(dir_entries(cd, NULL, 0) == 0);
}

ST_TEST(cache_draws_uniform_over_pixels_and_deterministic) {
  char ws[4096], cd[4200];
  make_ws("uniform", ws, sizeof ws);
  snprintf(cd, sizeof cd, "%s/cache", ws);
  st_dataset *ds, *ds2;
  CHECK_OK(load(ws, cd, 0, 1000, &ds));
  CHECK_OK(load(ws, cd, 0, 1000, &ds2));
  if (!ds || !ds2) return;
  const size_t B = 4000, N = 400000, R = 16; /* 250 tiles of 16 rays a batch */
  uint32_t *cnt = calloc((size_t)NI * 4096, sizeof *cnt);
  size_t per_image[NI] = {0};
  st_rng rng, rng2;
  st_rng_seed(&rng, 9, 2);
  st_rng_seed(&rng2, 9, 2);
  st_ray_batch b, b2;
  st_ray_batch_init(&b);
  st_ray_batch_init(&b2);
  int same = 1;
  size_t prefix[NI] = {0};
  for (size_t it = 0; it < N / B; it++) {
    CHECK_OK(st_dataset_sample_batch(ds, &rng, B, &b));
    for (size_t i = 0; i < B / 10; i++)
      if (b.image[i] < NI) prefix[b.image[i]]++;
    /* a second dataset (its own cache file) and generator with the seed */
    CHECK_OK(st_dataset_sample_batch(ds2, &rng2, B, &b2));
    same &= !memcmp(b.pixel, b2.pixel, B * sizeof *b.pixel) && !memcmp(b.image, b2.image, B * sizeof *b.image) &&
            !memcmp(b.dx, b2.dx, B * sizeof *b.dx) && !memcmp(b.rgb, b2.rgb, 3 * b.cap * sizeof *b.rgb);
    for (size_t i = 0; i < b.n; i++) {
      if (b.image[i] >= NI) continue;
      per_image[b.image[i]]++;
      cnt[(size_t)b.image[i] * 4096 + b.pixel[i]]++;
    }
  }
  CHECK(same);
  CHECK(per_image[3] == 0); /* the test view */
  /* per image: its share of the pixels.  Rays come in clusters of R, so
   * the binomial sigma is inflated by at most sqrt(R). */
  for (int k = 0; k < 3; k++) {
    double p = (double)(k_w[k] * k_h[k]) / TRAIN_PX;
    CHECK_NEAR((double)per_image[k] / N, p, 5 * sqrt(R * p * (1 - p) / N));
    /* random order: the first tenth of a batch holds every image in its share
     * (tiles are drawn in pixel-id order, so without the shuffle it is im0's) */
    CHECK_NEAR((double)prefix[k] / (N / 10), p, 5 * sqrt(R * p * (1 - p) / (N / 10)));
  }
  /* chi-square over all training pixels.  Independent draws (the in-memory
   * path) give E = P - 1.  Tiles of R rays give, per pixel of a tile with v
   * valid pixels, Var/mean = 1 + (R-1)/v - R/P, so E = P - R + (R-1)*tiles:
   * 180 more here, well inside the 6-sigma band, which both pass.  Weighting
   * tiles equally instead of by valid pixels puts 1/4 of im1's rays on its
   * 1x18 corner tile: chi-square in the hundreds of thousands. */
  double mean = (double)N / TRAIN_PX, chi = 0;
  uint32_t mn = UINT32_MAX;
  for (int k = 0; k < 3; k++)
    for (int p = 0; p < k_w[k] * k_h[k]; p++) {
      double c = cnt[(size_t)k * 4096 + p];
      chi += (c - mean) * (c - mean) / mean;
      if (c < mn) mn = (uint32_t)c;
    }
  CHECK(mn > 0);
  double expect = TRAIN_PX - (double)R + (R - 1.0) * TRAIN_TILES;
  CHECK_NEAR(chi, expect, 6 * sqrt(2.0 * TRAIN_PX));
  CHECK_NEAR(chi, TRAIN_PX - 1.0, 6 * sqrt(2.0 * TRAIN_PX));
  free(cnt);
  st_ray_batch_free(&b);
  st_ray_batch_free(&b2);
  st_dataset_free(ds);
  st_dataset_free(ds2);
}

ST_TEST(kept_cache_is_reused_and_rebuilt_when_an_image_changes) {
  char ws[4096], cd[4200], file[4300], name[256];
  make_ws("kept", ws, sizeof ws);
  snprintf(cd, sizeof cd, "%s/kept_cache", ws); /* created by the load */
  snprintf(file, sizeof file, "%s/%s", cd, ST_PIXEL_CACHE_NAME);
  st_dataset *ds;
  int reused = -1;
  CHECK_OK(load(ws, cd, 1, 1000, &ds));
  if (!ds) return;
  const char *cp = st_dataset_pixel_cache(ds, &reused);
  CHECK(cp && !strcmp(cp, file) && reused == 0);
  st_rng rng;
  st_rng_seed(&rng, 4, 4);
  st_ray_batch b, b2;
  st_ray_batch_init(&b);
  st_ray_batch_init(&b2);
  CHECK_OK(st_dataset_sample_batch(ds, &rng, 512, &b));
  st_dataset_free(ds);
  /* kept, and nothing else (no temp file) */
  CHECK(dir_entries(cd, name, sizeof name) == 1 && !strcmp(name, ST_PIXEL_CACHE_NAME));
  struct stat st0, st1;
  CHECK(stat(file, &st0) == 0);
  CHECK_OK(load(ws, cd, 1, 1000, &ds));
  if (!ds) return;
  CHECK(st_dataset_pixel_cache(ds, &reused) && reused == 1);
  st_rng_seed(&rng, 4, 4);
  CHECK_OK(st_dataset_sample_batch(ds, &rng, 512, &b2));
  CHECK(!memcmp(b.pixel, b2.pixel, 512 * sizeof *b.pixel) && !memcmp(b.rgb, b2.rgb, 3 * b.cap * sizeof *b.rgb));
  st_dataset_free(ds);
  CHECK(stat(file, &st1) == 0 && st1.st_ino == st0.st_ino); /* not rewritten */
  /* a changed source image rebuilds the file with the new pixels */
  char img[4300];
  snprintf(img, sizeof img, "%s/images/im1.exr", ws);
  write_exr(img, 1, 1);
  struct timespec ts[2] = {{st0.st_mtim.tv_sec + 5, 0}, {st0.st_mtim.tv_sec + 5, 0}};
  CHECK(utimensat(AT_FDCWD, img, ts, 0) == 0);
  CHECK_OK(load(ws, cd, 1, 1000, &ds));
  if (!ds) return;
  CHECK(st_dataset_pixel_cache(ds, &reused) && reused == 0);
  float *px = NULL;
  int w, h;
  CHECK_OK(st_dataset_image_pixels(ds, 1, &px, &w, &h));
  if (px) CHECK(px[(size_t)w * h + 5] == half_round(value(1, 5, 0, 1, 1))); /* planes [3][w*h] */
  free(px);
  st_dataset_free(ds);
  CHECK(dir_entries(cd, name, sizeof name) == 1 && !strcmp(name, ST_PIXEL_CACHE_NAME));
  st_ray_batch_free(&b);
  st_ray_batch_free(&b2);
}

/* Rewrites `len` bytes at `off` of a file. */
static void poke(const char *path, long off, const void *data, size_t len) {
  FILE *f = fopen(path, "r+b");
  CHECK(f != NULL);
  if (!f) return;
  fseek(f, off, SEEK_SET);
  fwrite(data, 1, len, f);
  fclose(f);
}

static void expect_format_error(const char *ws, const char *cd, const char *file, const char *what) {
  st_dataset *ds;
  int rc = load(ws, cd, 1, 1000, &ds);
  CHECK_MSG(rc == ST_ERR_FORMAT && ds == NULL, "%s: load returned %d", what, rc);
  CHECK_MSG(strstr(st_error_message(), file) && strstr(st_error_message(), what), "%s: message: %s", what,
            st_error_message());
}

ST_TEST(corrupt_truncated_or_foreign_caches_are_rejected) {
  char ws[4096], cd[4200], file[4300], saved[4400];
  make_ws("corrupt", ws, sizeof ws);
  snprintf(cd, sizeof cd, "%s/cache", ws);
  snprintf(file, sizeof file, "%s/%s", cd, ST_PIXEL_CACHE_NAME);
  snprintf(saved, sizeof saved, "%s/good.tiles", ws);
  st_dataset *ds;
  CHECK_OK(load(ws, cd, 1, 1000, &ds));
  st_dataset_free(ds);
  uint8_t *good;
  size_t len;
  CHECK_OK(st_read_file(file, &good, &len));
  if (!good) return;
  CHECK(len > 4096 && len % 2 == 0);
  /* cut short: the header's size no longer matches */
  CHECK(truncate(file, (off_t)(len / 2)) == 0);
  expect_format_error(ws, cd, file, "truncated");
  /* shorter than a header */
  CHECK(truncate(file, 20) == 0);
  expect_format_error(ws, cd, file, "truncated");
  /* one byte of the header (the key) or of the image table flipped */
  CHECK_OK(st_write_file_atomic(file, good, len));
  uint8_t x = good[16] ^ 0x40;
  poke(file, 16, &x, 1);
  expect_format_error(ws, cd, file, "corrupt");
  CHECK_OK(st_write_file_atomic(file, good, len));
  x = good[64 + 8] ^ 1;
  poke(file, 64 + 8, &x, 1);
  expect_format_error(ws, cd, file, "corrupt");
  /* somebody else's file under the name: rejected and left alone */
  CHECK_OK(st_write_file_atomic(file, "not tiles at all, just text\n", 28));
  expect_format_error(ws, cd, file, "not a seathru pixel cache");
  uint8_t *now;
  size_t nlen;
  CHECK_OK(st_read_file(file, &now, &nlen));
  CHECK(nlen == 28);
  free(now);
  /* the intact file loads again */
  CHECK_OK(st_write_file_atomic(file, good, len));
  int reused = 0;
  CHECK_OK(load(ws, cd, 1, 1000, &ds));
  CHECK(ds && st_dataset_pixel_cache(ds, &reused) && reused == 1);
  st_dataset_free(ds);
  free(good);
  char name[256];
  CHECK(dir_entries(cd, name, sizeof name) == 1);
}

ST_TEST(unusable_cache_dirs_and_values_are_rejected) {
  char ws[4096], p[4300];
  make_ws("unusable", ws, sizeof ws);
  st_dataset *ds;
  /* over the cap with no directory: says what to do */
  CHECK(load(ws, NULL, 0, 1000, &ds) == ST_ERR_ARG && ds == NULL);
  CHECK_MSG(strstr(st_error_message(), "--pixel_cache_path"), "message: %s", st_error_message());
  /* a directory under a regular file cannot be made */
  snprintf(p, sizeof p, "%s/test.txt/cache", ws);
  for (int keep = 0; keep < 2; keep++) {
    CHECK(load(ws, p, keep, 1000, &ds) == ST_ERR_IO && ds == NULL);
    CHECK_MSG(strstr(st_error_message(), p), "message: %s", st_error_message());
  }
  if (geteuid() != 0) { /* root writes anywhere */
    snprintf(p, sizeof p, "%s/ro", ws);
    CHECK_OK(st_mkdirs(p));
    chmod(p, 0500);
    for (int keep = 0; keep < 2; keep++) {
      CHECK(load(ws, p, keep, 1000, &ds) == ST_ERR_IO && ds == NULL);
      CHECK_MSG(strstr(st_error_message(), p), "message: %s", st_error_message());
    }
    chmod(p, 0700);
  }
  /* a value half cannot hold names the image; the kept file is not created */
  st_image img;
  CHECK_OK(st_image_alloc(&img, k_w[2], k_h[2], 3));
  img.pixels[3 * 40 + 2] = 1e6f;
  snprintf(p, sizeof p, "%s/images/im2.exr", ws);
  CHECK_OK(st_image_write_exr(p, &img, 0));
  st_image_free(&img);
  snprintf(p, sizeof p, "%s/cache", ws);
  CHECK(load(ws, p, 1, 1000, &ds) == ST_ERR_RANGE && ds == NULL);
  CHECK_MSG(strstr(st_error_message(), "im2.exr") && strstr(st_error_message(), "65504"), "message: %s",
            st_error_message());
  CHECK(dir_entries(p, NULL, 0) == 0);
}

/* The CLI on a small simulated scene: --max_pixel_memory_mb forces the
 * tiles, training runs, and neither M nor a named cache directory keeps a
 * stray file. */
ST_TEST(cli_train_from_disk_backed_tiles) {
  char dir[4096], ws[4200], m[4200], cd[4200], name[256];
  snprintf(dir, sizeof dir, "%s", st_test_tmpdir("cli"));
  snprintf(ws, sizeof ws, "%s/ws", dir);
  snprintf(m, sizeof m, "%s/model", dir);
  snprintf(cd, sizeof cd, "%s/named", dir);
  int rc = st_test_system("%s simulate --output_path %s --num_images 4 --width 64 --height 48 --quiet 1", st_test_cli(),
                          ws);
  CHECK_MSG(rc == 0, "seathru simulate failed (%d)", rc);
  const char *common = "--max_iterations 8 --batch_rays 256 --hash_table_log2 12 --occupancy_resolution 16 "
                       "--num_threads 1 --quiet 1 --max_pixel_memory_mb 0.01";
  char in[8600];
  snprintf(in, sizeof in, "--input_path %s/sparse_gt/0 --linear_image_path %s/linear", ws, ws);
  rc = st_test_system("%s train --workspace_path %s %s --output_path %s %s > %s/out.txt 2>&1", st_test_cli(), ws, in, m,
                      common, dir);
  CHECK_MSG(rc == 0, "seathru train from tiles failed (%d)", rc);
  char p[4300];
  snprintf(p, sizeof p, "%s/%s", m, ST_PIXEL_CACHE_NAME);
  CHECK(!st_path_exists(p));
  /* only the model's own files: nothing named like the cache or a temp */
  DIR *d = opendir(m);
  CHECK(d != NULL);
  struct dirent *e;
  while (d && (e = readdir(d))) CHECK_MSG(!strstr(e->d_name, "pixels") && !strstr(e->d_name, ".tmp"), "%s", e->d_name);
  if (d) closedir(d);
  rc = st_test_system("%s train --workspace_path %s %s --output_path %s %s --pixel_cache_path %s > %s/out2.txt 2>&1",
                      st_test_cli(), ws, in, m, common, cd, dir);
  CHECK_MSG(rc == 0, "seathru train with --pixel_cache_path failed (%d)", rc);
  CHECK(dir_entries(cd, name, sizeof name) == 1 && !strcmp(name, ST_PIXEL_CACHE_NAME));
  /* a bad cap is refused */
  rc = st_test_system("%s train --workspace_path %s --output_path %s/m2 --max_pixel_memory_mb -1 > /dev/null 2>&1",
                      st_test_cli(), ws, dir);
  CHECK(rc != 0);
}
