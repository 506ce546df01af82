/* Dataset: rays vs st_camera_unproject + pose, uniform batch sampling, test
 * views excluded, mixed cameras/sizes, targets, errors that name the file. */
#include "colmap_ext/st_dataset.h"
#include "colmap_ext/st_image.h"
#include "core/st_error.h"
#include "core/st_fs.h"
#include "tests/st_test.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>

/* Pixel value of image k at (x, y), channel c: a distinct 8-bit code. */
static int code(int k, int x, int y, int c) { return (37 * k + 11 * x + 7 * y + 50 * c) % 256; }

static void write_png(const char *path, int k, int w, int h) {
  st_image img;
  CHECK_OK(st_image_alloc(&img, w, h, 3));
  for (int y = 0; y < h; y++)
    for (int x = 0; x < w; x++)
      for (int c = 0; c < 3; c++) img.pixels[((size_t)y * w + x) * 3 + c] = st_srgb8_table()[code(k, x, y, c)];
  CHECK_OK(st_image_write_png8(path, &img));
  st_image_free(&img);
}

/* Two cameras (distorted landscape OPENCV, portrait SIMPLE_RADIAL), three
 * images, a few points; `bad` = 1: NaN in a pose, 2: a wrong image size,
 * 3: a missing image. */
static const char *make_ws(const char *name, int bad) {
  const char *dir = st_test_tmpdir(name);
  char p[4096];
  snprintf(p, sizeof p, "%s/sparse/0", dir);
  CHECK_OK(st_mkdirs(p));
  snprintf(p, sizeof p, "%s/images", dir);
  CHECK_OK(st_mkdirs(p));
  FILE *f;
  snprintf(p, sizeof p, "%s/sparse/0/cameras.txt", dir);
  f = fopen(p, "w");
  fprintf(f, "1 OPENCV 40 30 35 36 20.5 14.5 0.05 -0.02 0.001 0.002\n2 SIMPLE_RADIAL 30 40 33 15 20 0.03\n");
  fclose(f);
  snprintf(p, sizeof p, "%s/sparse/0/images.txt", dir);
  f = fopen(p, "w");
  fprintf(f, "1 0.9950041652780258 0.09983341664682815 0 0 0.1 0.2 3 1 a.png\n\n");
  fprintf(f, "2 %s 0 0.0998334166 0 -0.3 0 3 2 b.png\n\n", bad == 1 ? "nan" : "0.9950041652780258");
  fprintf(f, "3 1 0 0 0 0.5 0 3 1 c.png\n\n");
  fclose(f);
  snprintf(p, sizeof p, "%s/sparse/0/points3D.txt", dir);
  f = fopen(p, "w");
  for (int i = 0; i < 20; i++) fprintf(f, "%d %g %g %g 128 128 128 0.5\n", i + 1, 0.1 * (i % 5) - 0.2, 0.1 * (i / 5) - 0.2, 0.3 * (i % 3));
  fclose(f);
  const char *nm[3] = {"a.png", "b.png", "c.png"};
  int ws[3] = {40, 30, 40}, hs[3] = {30, 40, 30};
  for (int k = 0; k < 3; k++) {
    if (bad == 3 && k == 2) continue;
    snprintf(p, sizeof p, "%s/images/%s", dir, nm[k]);
    write_png(p, k, bad == 2 && k == 1 ? 31 : ws[k], hs[k]);
  }
  snprintf(p, sizeof p, "%s/test.txt", dir);
  f = fopen(p, "w");
  fprintf(f, "# test views\nc.png\n");
  fclose(f);
  return dir;
}

static int load(const char *dir, st_dataset **ds) {
  char tl[4096];
  snprintf(tl, sizeof tl, "%s/test.txt", dir);
  st_dataset_config c;
  st_dataset_config_default(&c);
  c.workspace_path = dir;
  c.test_image_list_path = tl;
  return st_dataset_load(ds, &c);
}

ST_TEST(dataset_rays_match_camera_unproject) {
  const char *dir = make_ws("rays", 0);
  st_dataset *ds;
  CHECK_OK(load(dir, &ds));
  if (!ds) return;
  CHECK(st_dataset_num_train(ds) == 2);
  CHECK(st_dataset_num_test(ds) == 1);
  CHECK(st_dataset_encoding(ds) == ST_ENC_SRGB);
  CHECK(st_dataset_num_train_pixels(ds) == 40 * 30 + 30 * 40);
  CHECK(st_dataset_bytes_per_pixel(ds) <= 8);
  const st_model *m = st_dataset_model(ds);
  const st_scene_norm *nm = st_dataset_get_norm(ds);
  st_rng rng;
  st_rng_seed(&rng, 3, 1);
  st_ray_batch b;
  st_ray_batch_init(&b);
  CHECK_OK(st_dataset_sample_batch(ds, &rng, 500, &b));
  double maxerr_d = 0, maxerr_o = 0, maxerr_c = 0;
  for (size_t i = 0; i < b.n; i++) {
    const st_image_rec *im = &m->images[b.image[i]];
    const st_camera *cam = st_model_find_camera(m, im->camera_id);
    double uv[2] = {(double)(b.pixel[i] % cam->width) + 0.5, (double)(b.pixel[i] / cam->width) + 0.5}, dc[3];
    CHECK_OK(st_camera_unproject(cam, uv, dc));
    double R[9], dw[3], dn[3], C[3], on[3];
    st_quat_to_rotmat(im->qvec, R);
    double len = sqrt(dc[0] * dc[0] + dc[1] * dc[1] + dc[2] * dc[2]);
    for (int k = 0; k < 3; k++) dw[k] = (R[k] * dc[0] + R[3 + k] * dc[1] + R[6 + k] * dc[2]) / len;
    st_norm_apply_dir(nm, dw, dn);
    st_image_center(im, C);
    st_norm_apply_point(nm, C, on);
    maxerr_d = fmax(maxerr_d, fabs(b.dx[i] - dn[0]) + fabs(b.dy[i] - dn[1]) + fabs(b.dz[i] - dn[2]));
    maxerr_o = fmax(maxerr_o, fabs(b.ox[i] - on[0]) + fabs(b.oy[i] - on[1]) + fabs(b.oz[i] - on[2]));
    /* projecting a point on the ray back gives the pixel: distortion applied */
    double xw[3], xc[3], uv2[2];
    for (int k = 0; k < 3; k++) xw[k] = C[k] + 2.0 * dw[k];
    st_image_world_to_cam(im, xw, xc);
    CHECK_OK(st_camera_project(cam, xc, uv2));
    maxerr_c = fmax(maxerr_c, fabs(uv2[0] - uv[0]) + fabs(uv2[1] - uv[1]));
    /* target: the 8-bit code decoded from sRGB, to half precision */
    int x = (int)(b.pixel[i] % cam->width), y = (int)(b.pixel[i] / cam->width);
    int k = (int)b.image[i] == 0 ? 0 : 1;
    for (int c = 0; c < 3; c++)
      CHECK_NEAR(b.rgb[(size_t)c * b.cap + i], st_srgb8_table()[code(k, x, y, c)], 1e-3);
  }
  CHECK_NEAR(maxerr_d, 0, 1e-5);
  CHECK_NEAR(maxerr_o, 0, 1e-5);
  CHECK_NEAR(maxerr_c, 0, 2e-3);
  /* full-view generation agrees with the sampler for the same pixel */
  st_ray_batch v;
  st_ray_batch_init(&v);
  const st_image_rec *im1 = &m->images[1];
  float nr, fr;
  st_dataset_near_far(ds, 1, &nr, &fr);
  CHECK(nr > 0 && isinf(fr));
  CHECK_OK(st_rays_for_view(st_model_find_camera(m, im1->camera_id), im1, nm, 0, 30 * 40, nr, fr, &v));
  for (size_t i = 0; i < b.n; i++)
    if (b.image[i] == 1) {
      size_t p = b.pixel[i];
      CHECK(v.dx[p] == b.dx[i] && v.dy[p] == b.dy[i] && v.dz[p] == b.dz[i] && v.ox[p] == b.ox[i]);
    }
  CHECK(st_rays_for_view(st_model_find_camera(m, im1->camera_id), im1, nm, 1199, 2, nr, fr, &v) == ST_ERR_ARG);
  st_ray_batch_free(&v);
  st_ray_batch_free(&b);
  st_dataset_free(ds);
}

ST_TEST(dataset_batches_uniform_deterministic_no_test_views) {
  const char *dir = make_ws("uniform", 0);
  st_dataset *ds;
  CHECK_OK(load(dir, &ds));
  if (!ds) return;
  const size_t P = 2400, N = 200000;
  uint32_t *cnt = calloc(3 * P, sizeof *cnt);
  st_rng rng, rng2;
  st_rng_seed(&rng, 9, 2);
  st_rng_seed(&rng2, 9, 2);
  st_ray_batch b, b2;
  st_ray_batch_init(&b);
  st_ray_batch_init(&b2);
  size_t per_image[3] = {0, 0, 0}, prefix1 = 0;
  for (size_t it = 0; it < N / 4000; it++) {
    CHECK_OK(st_dataset_sample_batch(ds, &rng, 4000, &b));
    CHECK_OK(st_dataset_sample_batch(ds, &rng2, 4000, &b2));
    CHECK(!memcmp(b.pixel, b2.pixel, 4000 * sizeof *b.pixel) && !memcmp(b.dx, b2.dx, 4000 * sizeof *b.dx));
    for (size_t i = 0; i < b.n; i++) {
      CHECK(b.image[i] < 3);
      per_image[b.image[i]]++;
      cnt[b.image[i] * P + b.pixel[i]]++;
      prefix1 += i < 400 && b.image[i] == 1;
    }
  }
  /* random order: the first tenth of each batch (what a consumer keeping a
   * prefix gets) is half image 1 too, not all image 0 (5 sigma) */
  CHECK_NEAR((double)prefix1 / (N / 10), 0.5, 5 * sqrt(0.25 / (N / 10)));
  CHECK(per_image[2] == 0); /* c.png is the test view */
  CHECK(st_dataset_is_test(ds, 2) && !st_dataset_is_test(ds, 0));
  /* both training images have 1200 pixels: half the rays each (5 sigma) */
  CHECK_NEAR((double)per_image[0] / N, 0.5, 5 * sqrt(0.25 / N));
  /* per pixel: Poisson(mean 83.3); chi-square over 2400 cells within 5 sigma */
  double mean = (double)N / P, chi = 0;
  uint32_t mn = UINT32_MAX;
  for (size_t im = 0; im < 2; im++)
    for (size_t p = 0; p < 1200; p++) {
      double c = cnt[im * P + p];
      chi += (c - mean) * (c - mean) / mean;
      if (c < mn) mn = (uint32_t)c;
    }
  CHECK(mn > 0);
  CHECK_NEAR(chi, 2399, 5 * sqrt(2 * 2399.0));
  free(cnt);
  st_ray_batch_free(&b);
  st_ray_batch_free(&b2);
  st_dataset_free(ds);
}

/* SfM depth rays: a PINHOLE workspace whose points2D are the exact
 * projections of its points.  Every ray goes through the pixel holding a
 * training view's keypoint, o + t d lands on the point up to the pixel-centre
 * offset, the colour is that pixel's, and the test view's observations are
 * never drawn; the draw is deterministic. */
ST_TEST(dataset_sfm_rays_end_at_their_points) {
  char dir[2048], cache_dir[2048];
  snprintf(dir, sizeof dir, "%s", st_test_tmpdir("sfm"));
  snprintf(cache_dir, sizeof cache_dir, "%s", st_test_tmpdir("sfm_cache"));
  char p[4096];
  snprintf(p, sizeof p, "%s/sparse/0", dir);
  CHECK_OK(st_mkdirs(p));
  snprintf(p, sizeof p, "%s/images", dir);
  CHECK_OK(st_mkdirs(p));
  const double f = 35, cx = 20, cy = 15, tz[3] = {0.0, 0.4, -0.3}, tx[3] = {0.0, 0.3, -0.2};
  double X[12][3];
  for (int i = 0; i < 12; i++) X[i][0] = 0.15 * (i % 4) - 0.2, X[i][1] = 0.12 * (i / 4) - 0.1, X[i][2] = 3 + 0.4 * (i % 3);
  FILE *fi, *fp;
  snprintf(p, sizeof p, "%s/sparse/0/cameras.txt", dir);
  fi = fopen(p, "w");
  fprintf(fi, "1 PINHOLE 40 30 %g %g %g %g\n", f, f, cx, cy);
  fclose(fi);
  snprintf(p, sizeof p, "%s/sparse/0/images.txt", dir);
  fi = fopen(p, "w");
  const char *nm[3] = {"a.png", "b.png", "c.png"};
  size_t obs_train = 0;
  for (int k = 0; k < 3; k++) {
    /* identity rotation, camera centre (-tx, 0, -tz) */
    fprintf(fi, "%d 1 0 0 0 %g 0 %g 1 %s\n", k + 1, tx[k], tz[k], nm[k]);
    for (int i = 0; i < 12; i++) {
      double zc = X[i][2] + tz[k];
      fprintf(fi, "%.12g %.12g %d ", f * (X[i][0] + tx[k]) / zc + cx, f * X[i][1] / zc + cy, i + 1);
    }
    fprintf(fi, "\n");
    if (k < 2) obs_train += 12;
    snprintf(p, sizeof p, "%s/images/%s", dir, nm[k]);
    write_png(p, k, 40, 30);
  }
  fclose(fi);
  snprintf(p, sizeof p, "%s/sparse/0/points3D.txt", dir);
  fp = fopen(p, "w");
  for (int i = 0; i < 12; i++)
    fprintf(fp, "%d %g %g %g 128 128 128 0.1 1 %d 2 %d 3 %d\n", i + 1, X[i][0], X[i][1], X[i][2], i, i, i);
  fclose(fp);
  snprintf(p, sizeof p, "%s/test.txt", dir);
  fi = fopen(p, "w");
  fprintf(fi, "c.png\n");
  fclose(fi);
  st_dataset *ds;
  CHECK_OK(load(dir, &ds));
  if (!ds) return;
  CHECK(st_dataset_num_sfm(ds) == obs_train);
  const st_model *m = st_dataset_model(ds);
  const st_scene_norm *nm_ = st_dataset_get_norm(ds);
  st_rng rng, rng2;
  st_rng_seed(&rng, 4, 1);
  st_rng_seed(&rng2, 4, 1);
  st_ray_batch b, b2;
  st_ray_batch_init(&b);
  st_ray_batch_init(&b2);
  CHECK_OK(st_ray_batch_reserve(&b, 300));
  CHECK_OK(st_ray_batch_reserve(&b2, 400));
  float tt[300], tt2[300];
  CHECK_OK(st_dataset_sample_sfm(ds, &rng, 300, &b, tt));
  /* put before a batch: its rays move up intact */
  st_rng ru;
  st_rng_seed(&ru, 5, 1);
  CHECK_OK(st_dataset_sample_batch(ds, &ru, 100, &b2));
  uint32_t upix[100];
  float udx[100], ug[100];
  for (int i = 0; i < 100; i++) upix[i] = b2.pixel[i], udx[i] = b2.dx[i], ug[i] = b2.rgb[b2.cap + i];
  CHECK_OK(st_dataset_sample_sfm(ds, &rng2, 300, &b2, tt2));
  CHECK(b2.n == 400);
  for (int i = 0; i < 100; i++)
    CHECK(b2.pixel[300 + i] == upix[i] && b2.dx[300 + i] == udx[i] && b2.rgb[b2.cap + 300 + i] == ug[i]);
  CHECK(st_dataset_sample_sfm(ds, &rng2, 1, &b2, tt2) == ST_ERR_ARG); /* full */
  st_rng_seed(&rng2, 4, 1);
  b2.n = 0;
  CHECK_OK(st_dataset_sample_sfm(ds, &rng2, 300, &b2, tt2));
  CHECK(b.n == 300 && !memcmp(tt, tt2, sizeof tt) && !memcmp(b.pixel, b2.pixel, 300 * sizeof *b.pixel));
  int seen[2] = {0, 0};
  double worst = 0;
  for (size_t i = 0; i < b.n; i++) {
    const st_image_rec *im = &m->images[b.image[i]];
    CHECK(!st_dataset_is_test(ds, b.image[i]));
    int k = (int)(strcmp(im->name, "a.png") == 0 ? 0 : strcmp(im->name, "b.png") == 0 ? 1 : 2);
    CHECK(k < 2);
    if (k < 2) seen[k]++;
    /* the nearest point to the ray's end, in COLMAP units */
    double e[3] = {b.ox[i] + tt[i] * b.dx[i], b.oy[i] + tt[i] * b.dy[i], b.oz[i] + tt[i] * b.dz[i]}, ec[3], best = 1e9;
    st_norm_invert_point(nm_, e, ec);
    int bi = 0;
    for (int j = 0; j < 12; j++) {
      double d = sqrt(pow(ec[0] - X[j][0], 2) + pow(ec[1] - X[j][1], 2) + pow(ec[2] - X[j][2], 2));
      if (d < best) best = d, bi = j;
    }
    /* the pixel centre is at most 0.71 px from the keypoint: the same
     * z-depth, a lateral offset of 0.71 z / f */
    double zc = X[bi][2] + tz[k], bound = 0.71 * zc / f;
    worst = fmax(worst, best / bound);
    CHECK_MSG(best <= bound, "ray %zu: ends %.4g from point %d (bound %.4g)", i, best, bi + 1, bound);
    CHECK_NEAR(zc / (tt[i] * b.cam_z[i] / nm_->scale), 1.0, 1e-5); /* z-depth of the end = the point's */
    int x = (int)(b.pixel[i] % 40), y = (int)(b.pixel[i] / 40);
    double u = f * (X[bi][0] + tx[k]) / zc + cx, v = f * X[bi][1] / zc + cy;
    CHECK(x == (int)floor(u) && y == (int)floor(v));
    for (int c = 0; c < 3; c++) CHECK_NEAR(b.rgb[(size_t)c * b.cap + i], st_srgb8_table()[code(k, x, y, c)], 1e-3);
  }
  printf("  SfM rays: %d / %d from the two training views, worst end offset %.2f of the half-pixel bound\n", seen[0],
         seen[1], worst);
  CHECK(seen[0] > 100 && seen[1] > 100);
  /* the same draw with the pixels in the disk-backed tile cache */
  st_dataset *dc;
  char tl[4096];
  snprintf(tl, sizeof tl, "%s/test.txt", dir);
  st_dataset_config c;
  st_dataset_config_default(&c);
  c.workspace_path = dir;
  c.test_image_list_path = tl;
  c.max_pixel_bytes = 1;
  c.pixel_cache_dir = cache_dir;
  CHECK_OK(st_dataset_load(&dc, &c));
  if (dc) {
    CHECK(st_dataset_pixel_cache(dc, NULL) != NULL);
    st_rng_seed(&rng2, 4, 1);
    b2.n = 0;
    CHECK_OK(st_dataset_sample_sfm(dc, &rng2, 300, &b2, tt2));
    CHECK(!memcmp(tt, tt2, sizeof tt) && !memcmp(b.pixel, b2.pixel, 300 * sizeof *b.pixel));
    for (size_t i = 0; i < 3 * 300; i++) CHECK_NEAR(b2.rgb[(i / 300) * b2.cap + i % 300], b.rgb[(i / 300) * b.cap + i % 300], 1e-3);
    st_dataset_free(dc);
  }
  st_ray_batch_free(&b);
  st_ray_batch_free(&b2);
  st_dataset_free(ds);
}

ST_TEST(dataset_errors_name_the_file) {
  st_dataset *ds = NULL;
  const char *dir = make_ws("bad_size", 2);
  CHECK(load(dir, &ds) != ST_OK && ds == NULL);
  CHECK_MSG(strstr(st_error_message(), "b.png") != NULL, "message: %s", st_error_message());
  dir = make_ws("missing", 3);
  /* c.png is a test view, not loaded for training: fine */
  CHECK_OK(load(dir, &ds));
  st_dataset_free(ds);
  ds = NULL;
  /* as a training view it is needed: the error names it */
  char tl[4096];
  snprintf(tl, sizeof tl, "%s/test.txt", dir);
  FILE *f = fopen(tl, "w");
  fclose(f);
  CHECK(load(dir, &ds) != ST_OK && ds == NULL);
  CHECK_MSG(strstr(st_error_message(), "c.png") != NULL, "message: %s", st_error_message());
  dir = make_ws("nan_pose", 1);
  CHECK(load(dir, &ds) != ST_OK && ds == NULL);
  CHECK_MSG(strstr(st_error_message(), "images") != NULL, "message: %s", st_error_message());
  /* a test list naming an unknown image */
  dir = make_ws("bad_list", 0);
  snprintf(tl, sizeof tl, "%s/test.txt", dir);
  f = fopen(tl, "w");
  fprintf(f, "zzz.png\n");
  fclose(f);
  CHECK(load(dir, &ds) != ST_OK && ds == NULL);
  CHECK_MSG(strstr(st_error_message(), "zzz.png") != NULL, "message: %s", st_error_message());
}

ST_TEST(name_list_reader) {
  const char *dir = st_test_tmpdir("names");
  char p[4096];
  snprintf(p, sizeof p, "%s/l.txt", dir);
  FILE *f = fopen(p, "w");
  fprintf(f, "  a.png \r\n\n# comment\nsub/b.jpg");
  fclose(f);
  char **n;
  size_t k;
  CHECK_OK(st_read_name_list(p, &n, &k));
  CHECK(k == 2);
  if (k == 2) CHECK(!strcmp(n[0], "a.png") && !strcmp(n[1], "sub/b.jpg"));
  st_free_name_list(n, k);
}
