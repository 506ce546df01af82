#define _GNU_SOURCE
#include "colmap_ext/st_image.h"
#include "colmap_ext/st_oiio.h"
#include "colmap_ext/st_pixels.h"
#include "colmap_ext/st_whitebalance.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "core/st_half.h"
#include "core/st_json.h"
#include "core/st_rng.h"
#include "tests/st_test.h"

#include <dirent.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

static char *path_in(const char *dir, const char *name) {
  static _Thread_local char buf[8][8200];
  static _Thread_local int k;
  char *p = buf[k++ & 7];
  snprintf(p, 8200, "%.4095s/%.4095s", dir, name);
  return p;
}

static void touch(const char *path) {
  FILE *f = fopen(path, "wb");
  if (f) fclose(f);
}

/* Number of entries in dir other than . and .. */
static int count_entries(const char *dir) {
  DIR *d = opendir(dir);
  int n = 0;
  struct dirent *e;
  while (d && (e = readdir(d)))
    if (strcmp(e->d_name, ".") && strcmp(e->d_name, "..")) n++;
  if (d) closedir(d);
  return n;
}

static uint32_t f2u(float f) { return st_f32_bits(f); }

/* ------------------------------------------------------------- sRGB -- */

ST_TEST(srgb_transfer) {
  /* IEC 61966-2-1 closed forms. */
  CHECK_NEAR(st_srgb_to_linear(0.0f), 0.0, 0);
  CHECK_NEAR(st_srgb_to_linear(1.0f), 1.0, 1e-7);
  CHECK_NEAR(st_srgb_to_linear(0.04f), 0.04 / 12.92, 1e-8);
  CHECK_NEAR(st_srgb_to_linear(0.5f), pow(0.555 / 1.055, 2.4), 1e-7);
  CHECK_NEAR(st_linear_to_srgb(0.002f), 0.002 * 12.92, 1e-8);
  CHECK_NEAR(st_linear_to_srgb(0.18f), 1.055 * pow(0.18, 1 / 2.4) - 0.055, 1e-7);
  CHECK_NEAR(st_linear_to_srgb(1.0f), 1.0, 1e-7);
  /* The two pieces meet (to the standard's 4-digit constants). */
  CHECK_NEAR(st_srgb_to_linear(0.04045f), st_srgb_to_linear(nextafterf(0.04045f, 1)), 1e-7);
  CHECK_NEAR(st_linear_to_srgb(0.0031308f), st_linear_to_srgb(nextafterf(0.0031308f, 1)), 1e-6);
  /* Odd extension and HDR */
  CHECK(st_srgb_to_linear(-0.5f) == -st_srgb_to_linear(0.5f));
  CHECK_NEAR(st_srgb_to_linear(2.0f), pow(2.055 / 1.055, 2.4), 1e-5);
  /* inverse pair over [0,1] */
  for (int i = 0; i <= 1000; i++) {
    float v = (float)i / 1000.0f;
    CHECK_NEAR(st_linear_to_srgb(st_srgb_to_linear(v)), v, 2e-7);
  }
  /* 8-bit table and its exact inverse */
  const float *t = st_srgb8_table();
  for (int i = 0; i < 256; i++) {
    double v = i / 255.0, ref = v <= 0.04045 ? v / 12.92 : pow((v + 0.055) / 1.055, 2.4);
    CHECK(t[i] == (float)ref);
    CHECK_MSG(st_linear_to_srgb8(t[i]) == i, "code %d -> %g -> %d", i, (double)t[i], st_linear_to_srgb8(t[i]));
    if (i) CHECK(t[i] > t[i - 1]);
  }
  CHECK(st_linear_to_srgb8(-1.0f) == 0 && st_linear_to_srgb8(NAN) == 0 && st_linear_to_srgb8(7.0f) == 255);
  /* Decision boundary: half-way between codes 127 and 128 in sRGB space. */
  float mid = st_srgb_to_linear(127.5f / 255.0f);
  CHECK(st_linear_to_srgb8(nextafterf(mid, 0)) == 127 && st_linear_to_srgb8(nextafterf(mid, 1)) == 128);
  st_encoding e;
  CHECK_OK(st_encoding_parse("linear", &e));
  CHECK(e == ST_ENC_LINEAR);
  CHECK(st_encoding_parse("gamma", &e) == ST_ERR_ARG);
  CHECK(!strcmp(st_encoding_name(ST_ENC_SRGB), "srgb"));
}

/* ---------------------------------------------------------- formats -- */

ST_TEST(png8_round_trip_exact) {
  const char *dir = st_test_tmpdir("png8");
  uint8_t raw[16 * 16 * 3];
  for (int i = 0; i < 256; i++)
    raw[3 * i] = (uint8_t)i, raw[3 * i + 1] = (uint8_t)(255 - i), raw[3 * i + 2] = (uint8_t)(i * 7);
  const char *src = path_in(dir, "src.png");
  CHECK_OK(st_oiio_write(src, 16, 16, 3, ST_PIX_UINT8, ST_PIX_UINT8, raw));
  st_image img;
  st_image_info info;
  CHECK_OK(st_image_load(src, ST_ENC_AUTO, 0, &img, &info));
  CHECK(img.width == 16 && img.height == 16 && img.channels == 3);
  CHECK(info.type == ST_PIX_UINT8 && info.bits == 8 && info.channels == 3 && info.decoded_as == ST_ENC_SRGB);
  CHECK(!strcmp(info.format, "png") && !info.is_raw);
  const float *t = st_srgb8_table();
  for (int i = 0; i < 768; i++) CHECK(img.pixels[i] == t[raw[i]]);
  const char *out = path_in(dir, "out.png");
  CHECK_OK(st_image_write_png8(out, &img));
  st_oiio_spec s;
  void *back = NULL;
  CHECK_OK(st_oiio_read(out, &s, &back));
  CHECK(s.type == ST_PIX_UINT8 && s.channels == 3 && s.width == 16);
  CHECK(back && memcmp(back, raw, sizeof raw) == 0);
  free(back);
  /* Forced linear: v / 255 */
  st_image lin;
  CHECK_OK(st_image_load(src, ST_ENC_LINEAR, 0, &lin, &info));
  CHECK(info.decoded_as == ST_ENC_LINEAR);
  for (int i = 0; i < 768; i++) CHECK(lin.pixels[i] == (float)raw[i] / 255.0f);
  st_image_free(&lin);
  st_image_free(&img);
  /* Only the two final files remain: the writes left no temp files. */
  CHECK(count_entries(dir) == 2);
}

ST_TEST(png16_linear_round_trip_exact) {
  const char *dir = st_test_tmpdir("png16");
  uint16_t *raw = malloc(256 * 256 * 3 * 2);
  for (int i = 0; i < 65536; i++)
    raw[3 * i] = (uint16_t)i, raw[3 * i + 1] = (uint16_t)(65535 - i), raw[3 * i + 2] = (uint16_t)(i * 2654435761u >> 16);
  const char *src = path_in(dir, "src.png");
  CHECK_OK(st_oiio_write(src, 256, 256, 3, ST_PIX_UINT16, ST_PIX_UINT16, raw));
  st_image img;
  st_image_info info;
  CHECK_OK(st_image_load(src, ST_ENC_AUTO, 0, &img, &info));
  CHECK(info.type == ST_PIX_UINT16 && info.bits == 16 && info.decoded_as == ST_ENC_LINEAR);
  int bad = 0;
  for (int i = 0; i < 65536 * 3; i++) bad += img.pixels[i] != (float)raw[i] / 65535.0f;
  CHECK(bad == 0);
  const char *out = path_in(dir, "out.png");
  CHECK_OK(st_image_write_png16(out, &img));
  st_oiio_spec s;
  void *back = NULL;
  CHECK_OK(st_oiio_read(out, &s, &back));
  CHECK(s.type == ST_PIX_UINT16 && s.channels == 3);
  CHECK(back && memcmp(back, raw, 65536 * 3 * 2) == 0);
  free(back);
  /* Forced sRGB on 16-bit */
  st_image srgb;
  CHECK_OK(st_image_load(src, ST_ENC_SRGB, 0, &srgb, &info));
  CHECK(info.decoded_as == ST_ENC_SRGB);
  CHECK(srgb.pixels[3 * 40000] == st_srgb_to_linear(40000.0f / 65535.0f));
  st_image_free(&srgb);
  st_image_free(&img);
  free(raw);
}

static void fill_random(st_image *img, uint64_t seed, float scale) {
  st_rng rng;
  st_rng_seed(&rng, seed, 3);
  size_t n = (size_t)(img->width * img->height * img->channels);
  for (size_t i = 0; i < n; i++) img->pixels[i] = (st_rng_f32(&rng) * 2.0f - 0.25f) * scale;
}

ST_TEST(exr_and_tiff_float_round_trip) {
  const char *dir = st_test_tmpdir("exr");
  st_image img, back;
  st_image_info info;
  CHECK_OK(st_image_alloc(&img, 37, 23, 3));
  fill_random(&img, 1, 3.0f);
  img.pixels[5] = 1e-30f; /* subnormal-ish magnitude survives float EXR */
  img.pixels[6] = 12345.678f;
  const char *p = path_in(dir, "rgb.exr");
  CHECK_OK(st_image_write_exr(p, &img, 0));
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, 0, &back, &info));
  CHECK(info.type == ST_PIX_FLOAT && info.bits == 32 && info.decoded_as == ST_ENC_LINEAR && !strcmp(info.format, "openexr"));
  CHECK(back.width == 37 && back.height == 23 && back.channels == 3);
  CHECK(memcmp(back.pixels, img.pixels, 37 * 23 * 3 * sizeof(float)) == 0);
  st_image_free(&back);

  /* Half EXR: exactly the RNE half of each value. */
  p = path_in(dir, "rgb_half.exr");
  CHECK_OK(st_image_write_exr(p, &img, 1));
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, 0, &back, &info));
  CHECK(info.type == ST_PIX_HALF && info.bits == 16);
  int bad = 0;
  for (int i = 0; i < 37 * 23 * 3; i++) bad += f2u(back.pixels[i]) != f2u(st_f16_to_f32(st_f32_to_f16(img.pixels[i])));
  CHECK_MSG(bad == 0, "%d half values differ", bad);
  st_image_free(&back);
  st_image_free(&img);

  /* 1-channel depth: EXR and float TIFF, loaded as stored (-1) or as 1. */
  st_image depth;
  CHECK_OK(st_image_alloc(&depth, 64, 48, 1));
  fill_random(&depth, 2, 100.0f);
  p = path_in(dir, "depth.exr");
  CHECK_OK(st_image_write_exr(p, &depth, 0));
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, -1, &back, &info));
  CHECK(back.channels == 1 && info.channels == 1);
  CHECK(memcmp(back.pixels, depth.pixels, 64 * 48 * sizeof(float)) == 0);
  st_image_free(&back);
  p = path_in(dir, "depth.tif");
  CHECK_OK(st_image_write_tiff_float(p, &depth));
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, 1, &back, &info));
  CHECK(back.channels == 1 && info.type == ST_PIX_FLOAT && !strcmp(info.format, "tiff"));
  CHECK(memcmp(back.pixels, depth.pixels, 64 * 48 * sizeof(float)) == 0);
  st_image_free(&back);
  /* Default load expands grey to RGB. */
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, 0, &back, NULL));
  CHECK(back.channels == 3 && back.pixels[3 * 100] == depth.pixels[100] && back.pixels[3 * 100 + 2] == depth.pixels[100]);
  st_image_free(&back);
  /* probe */
  CHECK_OK(st_image_probe(p, &info));
  CHECK(info.width == 64 && info.height == 48 && info.channels == 1 && info.type == ST_PIX_FLOAT);
  st_image_free(&depth);
  /* 5 channels in EXR */
  CHECK_OK(st_image_alloc(&img, 8, 4, 5));
  fill_random(&img, 3, 1.0f);
  p = path_in(dir, "five.exr");
  CHECK_OK(st_image_write_exr(p, &img, 0));
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, -1, &back, NULL));
  CHECK(back.channels == 5 && memcmp(back.pixels, img.pixels, 8 * 4 * 5 * sizeof(float)) == 0);
  st_image_free(&back);
  st_image_free(&img);
  CHECK(count_entries(dir) == 5);
}

ST_TEST(channels_and_jpeg) {
  const char *dir = st_test_tmpdir("chan");
  /* grey + alpha 8-bit */
  uint8_t ga[4 * 2 * 2];
  for (int i = 0; i < 8; i++) ga[2 * i] = (uint8_t)(30 * i), ga[2 * i + 1] = (uint8_t)(200 - i);
  const char *p = path_in(dir, "ga.png");
  CHECK_OK(st_oiio_write(p, 4, 2, 2, ST_PIX_UINT8, ST_PIX_UINT8, ga));
  st_image img;
  st_image_info info;
  const float *t = st_srgb8_table();
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, 0, &img, &info));
  CHECK(img.channels == 3 && info.channels == 2);
  CHECK(img.pixels[3 * 5] == t[150] && img.pixels[3 * 5 + 1] == t[150] && img.pixels[3 * 5 + 2] == t[150]);
  st_image_free(&img);
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, 4, &img, NULL));
  CHECK(img.channels == 4 && img.pixels[4 * 5] == t[150] && img.pixels[4 * 5 + 3] == (float)195 / 255.0f);
  st_image_free(&img);
  /* RGBA: alpha dropped by default, linear when kept */
  uint8_t rgba[2 * 2 * 4];
  for (int i = 0; i < 16; i++) rgba[i] = (uint8_t)(i * 16 + 3);
  p = path_in(dir, "rgba.png");
  CHECK_OK(st_oiio_write(p, 2, 2, 4, ST_PIX_UINT8, ST_PIX_UINT8, rgba));
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, 0, &img, NULL));
  CHECK(img.channels == 3 && img.pixels[3 * 2 + 1] == t[rgba[4 * 2 + 1]]);
  st_image_free(&img);
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, -1, &img, NULL));
  CHECK(img.channels == 4 && img.pixels[4 * 3 + 3] == (float)rgba[15] / 255.0f && img.pixels[4 * 3] == t[rgba[12]]);
  st_image_free(&img);
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, 1, &img, NULL));
  CHECK(img.channels == 1 && img.pixels[1] == t[rgba[4]]);
  st_image_free(&img);
  CHECK(st_image_load(p, ST_ENC_AUTO, 7, &img, NULL) == ST_ERR_ARG);
  /* RGB -> RGBA adds alpha 1 */
  uint8_t rgb[3 * 4] = {0, 64, 128, 255, 1, 2, 3, 4, 5, 6, 7, 8};
  p = path_in(dir, "rgb.png");
  CHECK_OK(st_oiio_write(p, 2, 2, 3, ST_PIX_UINT8, ST_PIX_UINT8, rgb));
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, 4, &img, NULL));
  CHECK(img.pixels[3] == 1.0f && img.pixels[4] == t[255] && img.pixels[2] == t[128]);
  st_image_free(&img);

  /* JPEG: 8-bit sRGB, lossy; a smooth gradient survives to a few codes. */
  uint8_t *jp = malloc(64 * 64 * 3);
  for (int y = 0; y < 64; y++)
    for (int x = 0; x < 64; x++) {
      uint8_t *q = jp + 3 * (y * 64 + x);
      q[0] = (uint8_t)(x * 4), q[1] = (uint8_t)(y * 4), q[2] = 128;
    }
  p = path_in(dir, "grad.jpg");
  CHECK_OK(st_oiio_write(p, 64, 64, 3, ST_PIX_UINT8, ST_PIX_UINT8, jp));
  CHECK_OK(st_image_load(p, ST_ENC_AUTO, 0, &img, &info));
  CHECK(!strcmp(info.format, "jpeg") && info.type == ST_PIX_UINT8 && info.decoded_as == ST_ENC_SRGB);
  double maxerr = 0;
  for (int i = 0; i < 64 * 64 * 3; i++) {
    double e = fabs((double)st_linear_to_srgb8(img.pixels[i]) - jp[i]);
    if (e > maxerr) maxerr = e;
  }
  CHECK_MSG(maxerr <= 8, "jpeg max error %g codes", maxerr);
  st_image_free(&img);
  free(jp);
}

ST_TEST(read_errors_name_the_file) {
  const char *dir = st_test_tmpdir("errors");
  st_image img;
  const char *missing = path_in(dir, "missing.png");
  CHECK(st_image_load(missing, ST_ENC_AUTO, 0, &img, NULL) == ST_ERR_IO);
  CHECK(strstr(st_error_message(), "missing.png") != NULL);
  CHECK(img.pixels == NULL);
  CHECK(st_image_load(dir, ST_ENC_AUTO, 0, &img, NULL) == ST_ERR_IO);

  /* Garbage with an image extension */
  const char *junk = path_in(dir, "junk.png");
  CHECK_OK(st_write_file_atomic(junk, "this is not a png at all, just text..........", 46));
  CHECK(st_image_load(junk, ST_ENC_AUTO, 0, &img, NULL) == ST_ERR_FORMAT);
  CHECK(strstr(st_error_message(), "junk.png") != NULL);
  const char *empty = path_in(dir, "empty.exr");
  touch(empty);
  CHECK(st_image_load(empty, ST_ENC_AUTO, 0, &img, NULL) == ST_ERR_FORMAT);
  CHECK(strstr(st_error_message(), "empty.exr") != NULL);

  /* Truncated files: write a valid noisy image (so it does not compress to
   * nothing), then cut it in half. */
  st_image src;
  CHECK_OK(st_image_alloc(&src, 128, 128, 3));
  fill_random(&src, 9, 1.0f);
  const char *names[4] = {"t.png", "t.exr", "t.tif", "t.jpg"};
  for (int k = 0; k < 4; k++) {
    const char *p = path_in(dir, names[k]);
    if (k == 0) CHECK_OK(st_image_write_png16(p, &src));
    if (k == 1) CHECK_OK(st_image_write_exr(p, &src, 0));
    if (k == 2) CHECK_OK(st_image_write_tiff_float(p, &src));
    if (k == 3) {
      uint8_t *q = malloc(128 * 128 * 3);
      for (int i = 0; i < 128 * 128 * 3; i++) q[i] = st_linear_to_srgb8(src.pixels[i]);
      CHECK_OK(st_oiio_write(p, 128, 128, 3, ST_PIX_UINT8, ST_PIX_UINT8, q));
      free(q);
    }
    uint8_t *data;
    size_t size;
    CHECK_OK(st_read_file(p, &data, &size));
    CHECK(size > 1000);
    CHECK_OK(st_write_file_atomic(p, data, size / 2));
    free(data);
    int rc = st_image_load(p, ST_ENC_AUTO, 0, &img, NULL);
    CHECK_MSG(rc == ST_ERR_FORMAT, "%s: truncated load gave %d", names[k], rc);
    CHECK(strstr(st_error_message(), names[k]) != NULL);
    CHECK(img.pixels == NULL);
  }
  /* Trailing bytes after a complete PNG are tolerated. */
  {
    const char *p = path_in(dir, "trail.png");
    CHECK_OK(st_image_write_png8(p, &src));
    FILE *f = fopen(p, "ab");
    fputs("trailing junk after IEND", f);
    fclose(f);
    CHECK_OK(st_image_load(p, ST_ENC_AUTO, 0, &img, NULL));
    CHECK(img.width == 128);
    st_image_free(&img);
  }
  /* Writing into a missing directory fails and leaves nothing behind. */
  CHECK(st_image_write_exr(path_in(dir, "nodir/x.exr"), &src, 0) == ST_ERR_IO);
  CHECK(strstr(st_error_message(), "x.exr") != NULL);
  st_image_free(&src);
}

ST_TEST(resolve_linear_paths) {
  const char *dir = st_test_tmpdir("linear");
  char sub[4096], out[4096];
  snprintf(sub, sizeof sub, "%s/sub", dir);
  CHECK_OK(st_mkdirs(sub));
  touch(path_in(sub, "img_01.EXR"));
  touch(path_in(dir, "img_01.png")); /* the sub/ one wins */
  touch(path_in(dir, "img_02.tif"));
  touch(path_in(dir, "img_03.png"));
  touch(path_in(dir, "img_03.exr"));
  touch(path_in(dir, "img_04.txt"));
  touch(path_in(dir, "img.05.v2.Dng"));
  touch(path_in(dir, ".img_06.png.tmp-1-2.png")); /* a temp file is not img_06 */
  touch(path_in(dir, "img_07x.png"));
  CHECK_OK(st_image_resolve_linear(dir, "sub/img_01.JPG", out, sizeof out));
  CHECK(!strcmp(out, path_in(sub, "img_01.EXR")));
  CHECK_OK(st_image_resolve_linear(dir, "img_01.jpg", out, sizeof out));
  CHECK(!strcmp(out, path_in(dir, "img_01.png")));
  CHECK_OK(st_image_resolve_linear(dir, "sub/img_02.JPG", out, sizeof out)); /* falls back to DIR */
  CHECK(!strcmp(out, path_in(dir, "img_02.tif")));
  CHECK_OK(st_image_resolve_linear(dir, "a/b/img.05.v2.jpeg", out, sizeof out));
  CHECK(!strcmp(out, path_in(dir, "img.05.v2.Dng")));
  CHECK(st_image_resolve_linear(dir, "img_03.jpg", out, sizeof out) == ST_ERR_FORMAT);
  CHECK(strstr(st_error_message(), "ambiguous") && strstr(st_error_message(), "img_03.png") &&
        strstr(st_error_message(), "img_03.exr"));
  CHECK(st_image_resolve_linear(dir, "sub/img_04.jpg", out, sizeof out) == ST_ERR_IO);
  CHECK(strstr(st_error_message(), "img_04") && strstr(st_error_message(), sub) && strstr(st_error_message(), "exr"));
  CHECK(st_image_resolve_linear(dir, "img_06.jpg", out, sizeof out) == ST_ERR_IO);
  CHECK(st_image_resolve_linear(dir, "img_07.jpg", out, sizeof out) == ST_ERR_IO);
  CHECK(st_image_resolve_linear(path_in(dir, "nope"), "img_01.jpg", out, sizeof out) == ST_ERR_IO);
  char tiny[8];
  CHECK(st_image_resolve_linear(dir, "img_02.jpg", tiny, sizeof tiny) == ST_ERR_ARG);
  CHECK(st_image_supported_ext("a/b.TIFF") && st_image_supported_ext("x.nef") && !st_image_supported_ext("x.txt") &&
        !st_image_supported_ext(".png"));
}

ST_TEST(size_check) {
  st_camera cam;
  memset(&cam, 0, sizeof cam);
  cam.camera_id = 3;
  cam.width = 640;
  cam.height = 480;
  CHECK_OK(st_image_check_size("a.jpg", 640, 480, &cam));
  CHECK(st_image_check_size("dir/b.jpg", 480, 640, &cam) == ST_ERR_FORMAT);
  CHECK(strstr(st_error_message(), "dir/b.jpg: image is 480x640 but camera 3 is 640x480"));
  CHECK(st_image_check_size("c.jpg", 640, 480, NULL) == ST_ERR_ARG);
}

/* ------------------------------------------------------------- half -- */

/* Reference value of a half, by definition. */
static double half_value(uint16_t h) {
  int e = (h >> 10) & 31, m = h & 1023;
  double v = e ? ldexp(1024 + m, e - 25) : ldexp(m, -24);
  return h & 0x8000 ? -v : v;
}

ST_TEST(half_exhaustive) {
  uint16_t *all = malloc(65536 * 2);
  float *fs = malloc(65536 * 4), *fv = malloc(65536 * 4);
  for (int i = 0; i < 65536; i++) all[i] = (uint16_t)i;
  st_half_to_float(fs, all, 65536, ST_HALF_SCALAR);
  st_half_to_float(fv, all, 65536, ST_HALF_F16C);
  int bad_ref = 0, bad_simd = 0, bad_rt = 0;
  for (int i = 0; i < 65536; i++) {
    uint16_t h = (uint16_t)i;
    int e = (h >> 10) & 31;
    if (e != 31) {
      bad_ref += fs[i] != (float)half_value(h) || !!signbit(fs[i]) != !!(h & 0x8000);
    } else if (h & 1023) {
      bad_ref += !isnan(fs[i]);
    } else {
      bad_ref += !isinf(fs[i]);
    }
    bad_simd += f2u(fs[i]) != f2u(fv[i]);
    /* every half survives half -> float -> half, NaN payloads included */
    uint16_t back = st_f32_to_f16(fs[i]);
    bad_rt += back != (e == 31 && (h & 1023) ? (uint16_t)(h | 0x200) : h);
  }
  CHECK_MSG(bad_ref == 0, "%d halves decode wrong", bad_ref);
  CHECK_MSG(bad_simd == 0, "%d halves differ between scalar and F16C", bad_simd);
  CHECK_MSG(bad_rt == 0, "%d halves do not round-trip", bad_rt);
  if (!st_half_have_f16c()) fprintf(stderr, "  note: no F16C on this CPU, compared scalar with itself\n");
  free(all), free(fs), free(fv);
}

ST_TEST(half_from_float_matches_f16c) {
  /* Large random sample of float bit patterns plus, for every finite half,
   * the exact midpoints to its neighbour and one ulp either side (the
   * round-to-nearest-even decisions). */
  size_t n_rand = 1u << 22, n = n_rand + 65536 * 3;
  float *src = malloc(n * sizeof(float));
  uint16_t *hs = malloc(n * 2), *hv = malloc(n * 2);
  st_rng rng;
  st_rng_seed(&rng, 5, 5);
  for (size_t i = 0; i < n_rand; i++) src[i] = st_bits_f32(st_rng_u32(&rng));
  size_t k = n_rand;
  for (int i = 0; i < 65536; i++) {
    uint16_t h = (uint16_t)i;
    if (((h >> 10) & 31) == 31 || (h & 0x7FFF) == 0x7BFF) {
      src[k++] = 65520.0f, src[k++] = nextafterf(65520.0f, 0), src[k++] = -65520.0f;
      continue;
    }
    float mid = (float)((half_value(h) + half_value((uint16_t)(h + 1))) / 2); /* exact in float */
    src[k++] = mid, src[k++] = nextafterf(mid, 0), src[k++] = nextafterf(mid, INFINITY);
  }
  st_half_from_float(hs, src, n, ST_HALF_SCALAR);
  st_half_from_float(hv, src, n, ST_HALF_F16C);
  size_t bad = 0, first = 0;
  for (size_t i = 0; i < n; i++)
    if (hs[i] != hv[i] && !bad++) first = i;
  CHECK_MSG(bad == 0, "%zu floats convert differently, first %a (0x%08x): scalar 0x%04x f16c 0x%04x", bad,
            (double)src[first], f2u(src[first]), hs[first], hv[first]);
  /* Independent check of ties to even against the definition. */
  CHECK(st_f32_to_f16(1.0f + 1.0f / 2048) == 0x3C00);              /* tie -> even (1.0) */
  CHECK(st_f32_to_f16(1.0f + 3.0f / 2048) == 0x3C02);              /* tie -> even (up) */
  CHECK(st_f32_to_f16(65504.0f) == 0x7BFF && st_f32_to_f16(65520.0f) == 0x7C00);
  CHECK(st_f32_to_f16(5.9604644775390625e-8f) == 0x0001);           /* 2^-24 */
  CHECK(st_f32_to_f16(2.98023223876953125e-8f) == 0x0000);          /* 2^-25 tie -> 0 */
  CHECK(st_f32_to_f16(nextafterf(2.98023223876953125e-8f, 1)) == 0x0001);
  CHECK(st_f32_to_f16(-0.0f) == 0x8000);
  CHECK(st_f32_to_f16(6.103515625e-05f) == 0x0400);                 /* 2^-14, smallest normal */
  free(src), free(hs), free(hv);
}

/* ------------------------------------------------------------ pixels -- */

ST_TEST(pixel_store) {
  const int64_t w[3] = {17, 64, 5}, h[3] = {9, 33, 1};
  st_pixels *p;
  CHECK_OK(st_pixels_create(&p, 3, w, h));
  CHECK(st_pixels_num_images(p) == 3 && st_pixels_width(p, 1) == 64 && st_pixels_height(p, 2) == 1);
  int64_t total = 17 * 9 + 64 * 33 + 5;
  CHECK(st_pixels_total(p) == total);
  CHECK(st_pixels_bytes(p) == (size_t)total * 6 + 8);
  CHECK(st_pixels_bytes(p) <= (size_t)total * 8);
  st_image im[3];
  for (int i = 0; i < 3; i++) {
    CHECK_OK(st_image_alloc(&im[i], w[i], h[i], 3));
    fill_random(&im[i], 20 + (uint64_t)i, 1.5f);
    CHECK_OK(st_pixels_set_image(p, (size_t)i, &im[i]));
  }
  /* Every pixel via get equals the RNE half of the input. */
  int bad = 0;
  for (int i = 0; i < 3; i++)
    for (int64_t y = 0; y < h[i]; y++)
      for (int64_t x = 0; x < w[i]; x++) {
        float rgb[3];
        CHECK_OK(st_pixels_get(p, (size_t)i, x, y, rgb));
        for (int c = 0; c < 3; c++)
          bad += f2u(rgb[c]) != f2u(st_f16_to_f32(st_f32_to_f16(im[i].pixels[(y * w[i] + x) * 3 + c])));
      }
  CHECK(bad == 0);
  /* Gather (odd n, so the SIMD tail runs) equals get, scalar == F16C. */
  enum { N = 1003 };
  uint32_t ii[N], xx[N], yy[N];
  float r[2][N], g[2][N], b[2][N];
  st_rng rng;
  st_rng_seed(&rng, 77, 1);
  for (int k = 0; k < N; k++) {
    ii[k] = st_rng_below(&rng, 3);
    xx[k] = st_rng_below(&rng, (uint32_t)w[ii[k]]);
    yy[k] = st_rng_below(&rng, (uint32_t)h[ii[k]]);
  }
  xx[N - 1] = 4, yy[N - 1] = 0, ii[N - 1] = 2; /* the very last pixel of the store */
  CHECK_OK(st_pixels_gather_impl(p, N, ii, xx, yy, r[0], g[0], b[0], ST_HALF_SCALAR));
  CHECK_OK(st_pixels_gather_impl(p, N, ii, xx, yy, r[1], g[1], b[1], ST_HALF_F16C));
  bad = 0;
  for (int k = 0; k < N; k++) {
    float rgb[3];
    st_pixels_get(p, ii[k], xx[k], yy[k], rgb);
    bad += f2u(r[0][k]) != f2u(rgb[0]) || f2u(g[0][k]) != f2u(rgb[1]) || f2u(b[0][k]) != f2u(rgb[2]);
    bad += f2u(r[1][k]) != f2u(rgb[0]) || f2u(g[1][k]) != f2u(rgb[1]) || f2u(b[1][k]) != f2u(rgb[2]);
  }
  CHECK(bad == 0);
  CHECK_OK(st_pixels_gather(p, N, ii, xx, yy, r[0], g[0], b[0]));
  /* Out of range */
  xx[500] = 17, ii[500] = 0;
  CHECK(st_pixels_gather(p, N, ii, xx, yy, r[0], g[0], b[0]) == ST_ERR_RANGE);
  CHECK(strstr(st_error_message(), "sample 500"));
  CHECK(st_pixels_gather_impl(p, N, ii, xx, yy, r[0], g[0], b[0], ST_HALF_SCALAR) == ST_ERR_RANGE);
  ii[500] = 3, xx[500] = 0;
  CHECK(st_pixels_gather(p, N, ii, xx, yy, r[0], g[0], b[0]) == ST_ERR_RANGE);
  float rgb[3];
  CHECK(st_pixels_get(p, 1, 0, 33, rgb) == ST_ERR_RANGE);
  CHECK(st_pixels_get(p, 1, -1, 0, rgb) == ST_ERR_RANGE);
  /* get_image round trip within half precision (2^-11 relative) */
  st_image back;
  CHECK_OK(st_pixels_get_image(p, 1, &back));
  CHECK(back.width == 64 && back.height == 33 && back.channels == 3);
  double maxrel = 0;
  for (int k = 0; k < 64 * 33 * 3; k++) {
    double a = im[1].pixels[k], e = fabs(back.pixels[k] - a) / fmax(fabs(a), 6.1e-5);
    if (e > maxrel) maxrel = e;
  }
  CHECK(maxrel <= 1.0 / 2048);
  st_image_free(&back);
  /* Rejected inputs */
  im[0].pixels[7] = NAN;
  CHECK(st_pixels_set_image(p, 0, &im[0]) == ST_ERR_RANGE);
  im[0].pixels[7] = 70000.0f;
  CHECK(st_pixels_set_image(p, 0, &im[0]) == ST_ERR_RANGE);
  CHECK(strstr(st_error_message(), "image 0 pixel (2, 0) channel 1"));
  CHECK(st_pixels_set_image(p, 1, &im[0]) == ST_ERR_ARG);
  CHECK(st_pixels_set_image(p, 3, &im[0]) == ST_ERR_RANGE);
  for (int i = 0; i < 3; i++) st_image_free(&im[i]);
  st_pixels_free(p);
  const int64_t bw[1] = {0}, bh[1] = {5};
  CHECK(st_pixels_create(&p, 1, bw, bh) == ST_ERR_ARG && p == NULL);
  CHECK(st_pixels_create(&p, 0, bw, bh) == ST_ERR_ARG);
}

/* ------------------------------------------------------ white balance -- */

ST_TEST(white_balance_known_data) {
  /* R = i/1000 for i = 1..1000 over two images of 500 px, G = 2R, B = R/2
   * (shuffled).  The 99.5th percentile by nearest rank is value 995. */
  st_image a, b;
  CHECK_OK(st_image_alloc(&a, 25, 20, 3));
  CHECK_OK(st_image_alloc(&b, 50, 10, 4));
  for (int i = 1; i <= 1000; i++) {
    int j = (i * 389) % 1000; /* 389 coprime to 1000: a permutation */
    float *px = j < 500 ? a.pixels + 3 * j : b.pixels + 4 * (j - 500);
    px[0] = (float)i / 1000.0f, px[1] = 2 * px[0], px[2] = px[0] / 2;
    if (j >= 500) px[3] = 123; /* extra channel ignored */
  }
  st_wb_accum *acc;
  CHECK_OK(st_wb_accum_create(&acc, ST_WB_DEFAULT_PERCENTILE));
  CHECK_OK(st_wb_accum_add(acc, &a));
  CHECK_OK(st_wb_accum_add(acc, &b));
  st_wb wb;
  CHECK_OK(st_wb_accum_finish(acc, &wb));
  CHECK(wb.level[0] == 0.995f && wb.level[1] == 2 * 0.995f && wb.level[2] == 0.995f / 2);
  CHECK_NEAR(wb.gain[0], 1 / 0.995, 1e-7);
  CHECK(wb.num_pixels == 1000 && wb.num_images == 2 && wb.percentile == 99.5);
  st_wb_accum_free(acc);
  /* 99.8 (the official code's value) and 100 (max) */
  double want[2] = {0.998, 1.0};
  double pct[2] = {99.8, 100};
  for (int k = 0; k < 2; k++) {
    CHECK_OK(st_wb_accum_create(&acc, pct[k]));
    CHECK_OK(st_wb_accum_add(acc, &a));
    CHECK_OK(st_wb_accum_add(acc, &b));
    st_wb w2;
    CHECK_OK(st_wb_accum_finish(acc, &w2));
    CHECK(w2.level[0] == (float)want[k]);
    st_wb_accum_free(acc);
  }
  /* Apply maps the level to 1; undo restores. */
  st_image c;
  CHECK_OK(st_image_alloc(&c, 25, 20, 3));
  memcpy(c.pixels, a.pixels, 25 * 20 * 3 * sizeof(float));
  CHECK_OK(st_wb_apply(&wb, &c));
  for (int j = 0; j < 500; j++) {
    if (a.pixels[3 * j] == 0.995f) {
      CHECK_NEAR(c.pixels[3 * j], 1, 1e-6);
      CHECK_NEAR(c.pixels[3 * j + 1], 1, 1e-6);
      CHECK_NEAR(c.pixels[3 * j + 2], 1, 1e-6);
    }
    CHECK_CLOSE(c.pixels[3 * j], a.pixels[3 * j] / 0.995, 1e-6, 0);
  }
  CHECK_OK(st_wb_undo(&wb, &c));
  for (int k = 0; k < 1500; k++) CHECK_CLOSE(c.pixels[k], a.pixels[k], 2.5e-7, 0);
  /* JSON round trip is exact. */
  const char *dir = st_test_tmpdir("wb");
  const char *path = path_in(dir, "white_balance.json");
  CHECK_OK(st_wb_write_json(path, &wb));
  st_wb rd;
  CHECK_OK(st_wb_read_json(path, &rd));
  CHECK(!memcmp(rd.gain, wb.gain, sizeof wb.gain) && !memcmp(rd.level, wb.level, sizeof wb.level));
  CHECK(rd.percentile == 99.5 && rd.num_pixels == 1000 && rd.num_images == 2);
  st_json_doc *d;
  CHECK_OK(st_json_read_file(&d, path));
  CHECK(!strcmp(st_json_string(st_json_get(st_json_root(d), "method")), "per_channel_percentile"));
  st_json_doc_free(d);
  const char *badp = path_in(dir, "bad.json");
  CHECK_OK(st_write_file_atomic(badp, "{\"type\": \"medium\", \"version\": 1}", 32));
  CHECK(st_wb_read_json(badp, &rd) == ST_ERR_FORMAT && strstr(st_error_message(), "bad.json"));
  const char *zero_gain = "{\"type\": \"seathru_white_balance\", \"version\": 1, \"percentile\": 99, \"gains\": [1, 0, 1]}";
  CHECK_OK(st_write_file_atomic(badp, zero_gain, strlen(zero_gain)));
  CHECK(st_wb_read_json(badp, &rd) == ST_ERR_FORMAT && strstr(st_error_message(), "gains[1]"));
  st_image_free(&a), st_image_free(&b), st_image_free(&c);
}

static int cmp_float(const void *x, const void *y) {
  float a = *(const float *)x, b = *(const float *)y;
  return (a > b) - (a < b);
}

ST_TEST(white_balance_random_vs_sort) {
  /* Continuous data: within 2^-10 of the exact nearest-rank percentile. */
  enum { W = 300, H = 200, NI = 3 };
  float *all = malloc(sizeof(float) * W * H * NI);
  st_wb_accum *acc;
  CHECK_OK(st_wb_accum_create(&acc, 99.5));
  st_rng rng;
  st_rng_seed(&rng, 4, 4);
  for (int i = 0; i < NI; i++) {
    st_image im;
    CHECK_OK(st_image_alloc(&im, W, H, 3));
    for (int k = 0; k < W * H; k++) {
      float u = st_rng_f32(&rng);
      im.pixels[3 * k] = u * u * 0.8f;              /* skewed */
      im.pixels[3 * k + 1] = -0.01f;                /* negatives count as 0 ... */
      im.pixels[3 * k + 2] = st_rng_f32(&rng) * 1e-3f;
      if (k % 7 == 0) im.pixels[3 * k + 1] = st_rng_f32(&rng) * 4; /* ... 1/7 positive */
      all[i * W * H + k] = im.pixels[3 * k];
    }
    CHECK_OK(st_wb_accum_add(acc, &im));
    st_image_free(&im);
  }
  st_wb wb;
  CHECK_OK(st_wb_accum_finish(acc, &wb));
  qsort(all, W * H * NI, sizeof(float), cmp_float);
  size_t k = (size_t)ceil(0.995 * W * H * NI);
  CHECK_CLOSE(wb.level[0], all[k - 1], 1.0 / 1024, 0);
  CHECK(wb.level[1] > 0 && wb.level[1] < 4);
  st_wb_accum_free(acc);
  free(all);
}

ST_TEST(white_balance_errors) {
  st_wb_accum *acc;
  CHECK(st_wb_accum_create(&acc, 0) == ST_ERR_ARG);
  CHECK(st_wb_accum_create(&acc, 100.5) == ST_ERR_ARG);
  CHECK_OK(st_wb_accum_create(&acc, 99.5));
  st_wb wb;
  CHECK(st_wb_accum_finish(acc, &wb) == ST_ERR_STATE);
  st_image im;
  CHECK_OK(st_image_alloc(&im, 4, 4, 3)); /* black */
  CHECK_OK(st_wb_accum_add(acc, &im));
  CHECK(st_wb_accum_finish(acc, &wb) == ST_ERR_RANGE && strstr(st_error_message(), "red"));
  im.pixels[4] = INFINITY;
  CHECK(st_wb_accum_add(acc, &im) == ST_ERR_NUMERIC);
  st_image grey;
  CHECK_OK(st_image_alloc(&grey, 2, 2, 1));
  CHECK(st_wb_accum_add(acc, &grey) == ST_ERR_ARG);
  CHECK(st_wb_apply(&wb, &grey) == ST_ERR_ARG);
  st_wb_identity(&wb);
  im.pixels[4] = 0.25f;
  CHECK_OK(st_wb_apply(&wb, &im));
  CHECK(im.pixels[4] == 0.25f);
  st_image_free(&im), st_image_free(&grey);
  st_wb_accum_free(acc);
  CHECK(st_wb_read_json("/nonexistent/wb.json", &wb) == ST_ERR_IO);
}
