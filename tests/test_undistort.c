/* Undistortion to a pinhole camera: chosen camera, maps, and the resampled
 * image against a direct rendering through the pinhole camera. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "colmap_ext/st_camera.h"
#include "colmap_ext/st_undistort.h"
#include "core/st_error.h"
#include "tests/st_test.h"

static st_camera make_cam(int model, uint64_t w, uint64_t h, const double *p) {
  st_camera c;
  memset(&c, 0, sizeof c);
  c.camera_id = 3;
  c.model_id = model;
  c.width = w, c.height = h;
  memcpy(c.params, p, sizeof(double) * (size_t)st_camera_model_num_params(model));
  return c;
}

/* A smooth "checkerboard" on the plane z = 1 (sin x sin y with a 40 px
 * period at f = 250), different per channel; smooth so that bilinear
 * resampling is accurate and the comparison measures geometry. */
static float pattern(const double d[3], int ch) {
  const double x = d[0] / d[2], y = d[1] / d[2], w = 2 * M_PI / 0.16;
  return (float)(0.5 + 0.4 * sin(w * x + ch) * sin(w * y - 0.5 * ch));
}

/* Renders `cam` looking at the plane; -1 where the ray does not hit it. */
static float *render(const st_camera *cam, int channels) {
  const size_t w = cam->width, h = cam->height;
  float *img = malloc(sizeof(float) * w * h * (size_t)channels);
  for (size_t j = 0; j < h; j++)
    for (size_t i = 0; i < w; i++) {
      double d[3];
      int ok = st_camera_unproject(cam, (double[]){i + 0.5, j + 0.5}, d) == 0 && d[2] > 0.05;
      for (int c = 0; c < channels; c++) img[(j * w + i) * channels + c] = ok ? pattern(d, c) : -1.0f;
    }
  return img;
}

static void check_against_pinhole(const st_camera *dist, double max_tol, double mean_tol) {
  st_camera pin;
  CHECK_OK(st_undistort_camera(dist, NULL, &pin));
  CHECK(pin.model_id == ST_CAM_PINHOLE && pin.camera_id == dist->camera_id);
  const size_t w = pin.width, h = pin.height;
  float *mu = malloc(sizeof(float) * w * h), *mv = malloc(sizeof(float) * w * h);
  CHECK_OK(st_undistort_maps(dist, &pin, mu, mv));
  /* No blank borders: every target pixel finds a source position inside. */
  size_t outside = 0;
  for (size_t i = 0; i < w * h; i++)
    if (!(mu[i] >= 0 && mu[i] <= (float)dist->width && mv[i] >= 0 && mv[i] <= (float)dist->height)) outside++;
  CHECK_MSG(outside == 0, "%zu of %zu undistorted pixels have no source", outside, w * h);
  /* ... and the crop is tight: some border pixel sources lie within 2.5 px
   * of the source border (COLMAP's rule samples border pixel centres and
   * truncates the size, which costs up to ~1.5 px). */
  double minu = 1e9, maxu = -1e9, minv = 1e9, maxv = -1e9;
  for (size_t i = 0; i < w * h; i++)
    minu = fmin(minu, mu[i]), maxu = fmax(maxu, mu[i]), minv = fmin(minv, mv[i]), maxv = fmax(maxv, mv[i]);
  CHECK(minu < 2.5 || maxu > dist->width - 2.5);
  CHECK(minv < 2.5 || maxv > dist->height - 2.5);

  float *src = render(dist, 3), *ref = render(&pin, 3);
  float *out = malloc(sizeof(float) * w * h * 3);
  CHECK_OK(st_undistort_image(dist, &pin, src, 3, out));
  double worst = 0, sum = 0;
  size_t n = 0;
  for (size_t j = 1; j + 1 < h; j++) /* the outermost ring samples half outside */
    for (size_t i = 1; i + 1 < w; i++)
      for (int c = 0; c < 3; c++) {
        const double e = fabs(out[(j * w + i) * 3 + c] - ref[(j * w + i) * 3 + c]);
        worst = fmax(worst, e), sum += e, n++;
      }
  CHECK_MSG(worst < max_tol, "%s: max error %.4f", st_camera_model_name(dist->model_id), worst);
  CHECK_MSG(sum / n < mean_tol, "%s: mean error %.5f", st_camera_model_name(dist->model_id), sum / n);
  /* The distorted image itself differs from the pinhole rendering, so the
   * comparison above would catch a no-op (same size only when cropped). */
  free(src), free(ref), free(out), free(mu), free(mv);
}

ST_TEST(opencv_barrel_to_pinhole) {
  st_camera c = make_cam(ST_CAM_OPENCV, 320, 240, (double[]){250, 255, 161, 119, -0.2, 0.05, 0.001, -0.001});
  st_camera pin;
  CHECK_OK(st_undistort_camera(&c, NULL, &pin));
  CHECK_NEAR(pin.params[0], 250, 0);
  CHECK_NEAR(pin.params[1], 255, 0);
  /* Barrel distortion stretches outwards; the blank-free crop is smaller
   * than the full undistorted extent but keeps the principal point ratio. */
  CHECK_NEAR(pin.params[2] / pin.width, 161.0 / 320, 0.5 / 320);
  CHECK_NEAR(pin.params[3] / pin.height, 119.0 / 240, 0.5 / 240);
  check_against_pinhole(&c, 0.015, 0.0025);
}

ST_TEST(fisheye_and_radial_to_pinhole) {
  st_camera f = make_cam(ST_CAM_OPENCV_FISHEYE, 320, 240, (double[]){200, 200, 160, 120, 0.05, -0.01, 0, 0});
  check_against_pinhole(&f, 0.015, 0.0025);
  st_camera r = make_cam(ST_CAM_SIMPLE_RADIAL, 320, 240, (double[]){250, 160, 120, 0.15}); /* pincushion */
  st_camera pin;
  CHECK_OK(st_undistort_camera(&r, NULL, &pin));
  CHECK(pin.width < 320 && pin.height < 240);
  check_against_pinhole(&r, 0.015, 0.0025);
}

ST_TEST(blank_pixels_option) {
  st_camera c = make_cam(ST_CAM_RADIAL, 320, 240, (double[]){250, 160, 120, -0.2, 0.02});
  st_undistort_opts o;
  st_undistort_opts_default(&o);
  CHECK(o.blank_pixels == 0 && o.min_scale == 0.2 && o.max_scale == 2.0);
  st_camera tight, loose;
  CHECK_OK(st_undistort_camera(&c, &o, &tight));
  o.blank_pixels = 1;
  CHECK_OK(st_undistort_camera(&c, &o, &loose));
  CHECK(loose.width > tight.width && loose.height > tight.height);
  /* With blank_pixels = 1 every source border pixel centre lands inside
   * (to the half pixel that COLMAP's asymmetric rule leaves). */
  double excess = 0;
  for (int k = 0; k < 320; k += 4) {
    const double pts[4][2] = {{k + 0.5, 0.5}, {k + 0.5, 239.5}, {0.5, k * 0.75 + 0.5}, {319.5, k * 0.75 + 0.5}};
    for (int q = 0; q < 4; q++) {
      double d[3], uv[2];
      CHECK_OK(st_camera_unproject(&c, pts[q], d));
      CHECK_OK(st_camera_project(&loose, d, uv));
      excess = fmax(excess, fmax(fmax(-uv[0], uv[0] - loose.width), fmax(-uv[1], uv[1] - loose.height)));
    }
  }
  CHECK_MSG(excess < 0.05, "source border %.3f px outside the loose image", excess);
  o.max_scale = 1.0;
  CHECK_OK(st_undistort_camera(&c, &o, &loose));
  CHECK(loose.width == 320 && loose.height == 240);
  o.blank_pixels = 2;
  CHECK(st_undistort_camera(&c, &o, &loose) == ST_ERR_ARG);
}

ST_TEST(pinhole_is_identity) {
  st_camera c = make_cam(ST_CAM_PINHOLE, 64, 48, (double[]){60, 62, 31.5, 24.25});
  st_camera pin;
  CHECK_OK(st_undistort_camera(&c, NULL, &pin));
  CHECK(pin.width == 64 && pin.height == 48);
  for (int i = 0; i < 4; i++) CHECK_NEAR(pin.params[i], c.params[i], 1e-12);
  const size_t n = 64 * 48 * 5;
  float *img = malloc(sizeof(float) * n), *out = malloc(sizeof(float) * n);
  for (size_t i = 0; i < n; i++) img[i] = (float)((i * 2654435761u) % 1000) / 1000.0f;
  CHECK_OK(st_undistort_image(&c, &pin, img, 5, out)); /* 5 channels: the grouped path */
  double worst = 0;
  for (size_t i = 0; i < n; i++) worst = fmax(worst, fabs(out[i] - img[i]));
  CHECK_MSG(worst < 1e-4, "identity differs by %g", worst);
  st_camera sp = make_cam(ST_CAM_SIMPLE_PINHOLE, 64, 48, (double[]){60, 32, 24});
  CHECK_OK(st_undistort_camera(&sp, NULL, &pin));
  CHECK(pin.width == 64 && pin.height == 48 && pin.params[0] == 60 && pin.params[1] == 60);
  free(img), free(out);
}

ST_TEST(bad_input_rejected) {
  st_camera c = make_cam(ST_CAM_PINHOLE, 64, 48, (double[]){60, 62, 31.5, 24.25});
  st_camera pin;
  c.params[0] = -1;
  CHECK(st_undistort_camera(&c, NULL, &pin) == ST_ERR_RANGE);
  st_camera r = make_cam(ST_CAM_SIMPLE_RADIAL, 64, 48, (double[]){60, 100, 24, -0.1}); /* principal point outside */
  CHECK(st_undistort_camera(&r, NULL, &pin) == ST_ERR_RANGE);
  c.params[0] = 60;
  float px = 0;
  c.params[2] = 31.5;
  CHECK(st_undistort_image(&c, &c, &px, 0, &px) == ST_ERR_ARG);
}

/* ---- against the real colmap binary ------------------------------------ */

static const char *colmap_bin(void) {
  const char *b = getenv("COLMAP_BIN");
  return b && *b ? b : "colmap";
}

static int write_pgm(const char *path, int w, int h, const unsigned char *g) {
  FILE *f = fopen(path, "wb");
  if (!f) return -1;
  fprintf(f, "P5\n%d %d\n255\n", w, h);
  size_t n = fwrite(g, 1, (size_t)w * h, f);
  return fclose(f) == 0 && n == (size_t)w * h ? 0 : -1;
}

/* Reads a binary PGM/PPM (P5/P6, maxval 255) as grey (first channel). */
static unsigned char *read_pnm(const char *path, int *w, int *h) {
  FILE *f = fopen(path, "rb");
  if (!f) return NULL;
  char magic[3] = {0};
  int maxv = 0;
  if (fscanf(f, "%2s %d %d %d", magic, w, h, &maxv) != 4 || maxv != 255 || fgetc(f) == EOF ||
      (strcmp(magic, "P5") && strcmp(magic, "P6"))) {
    fclose(f);
    return NULL;
  }
  const int nc = magic[1] == '6' ? 3 : 1;
  unsigned char *raw = malloc((size_t)*w * *h * nc), *g = malloc((size_t)*w * *h);
  if (fread(raw, 1, (size_t)*w * *h * nc, f) != (size_t)*w * *h * nc) {
    free(raw), free(g), fclose(f);
    return NULL;
  }
  for (size_t i = 0; i < (size_t)*w * *h; i++) g[i] = raw[i * nc];
  free(raw);
  fclose(f);
  return g;
}

ST_TEST(agrees_with_colmap_image_undistorter) {
  const char *dir = st_test_tmpdir("colmap_undistort");
  char path[4200];
  enum { W = 200, H = 150, NCAM = 4 };
  st_camera cams[NCAM] = {
      make_cam(ST_CAM_OPENCV, W, H, (double[]){160, 163, 101, 74, -0.2, 0.05, 0.001, -0.001}),
      make_cam(ST_CAM_OPENCV_FISHEYE, W, H, (double[]){120, 121, 99.5, 75.5, 0.05, -0.01, 0.001, 0}),
      make_cam(ST_CAM_RADIAL, W, H, (double[]){150, 100, 75, 0.1, -0.02}),
      make_cam(ST_CAM_FULL_OPENCV, W, H, (double[]){160, 160, 100, 75, -0.1, 0.02, 0, 0, 0.001, 0.05, 0, 0}),
  };
  snprintf(path, sizeof path, "%s/images", dir);
  CHECK(st_test_system("mkdir -p '%s/images' '%s/sparse'", dir, dir) == 0);
  /* smooth grey pattern so that both resamplers agree to a grey level or so */
  unsigned char *g = malloc(W * H);
  for (int j = 0; j < H; j++)
    for (int i = 0; i < W; i++)
      g[j * W + i] = (unsigned char)lround(128 + 100 * sin(0.21 * (i + 0.5)) * cos(0.17 * (j + 0.5)));
  FILE *fc, *fi;
  snprintf(path, sizeof path, "%s/sparse/cameras.txt", dir);
  fc = fopen(path, "w");
  snprintf(path, sizeof path, "%s/sparse/images.txt", dir);
  fi = fopen(path, "w");
  CHECK(fc && fi);
  if (!fc || !fi) return;
  for (int k = 0; k < NCAM; k++) {
    cams[k].camera_id = (uint32_t)(k + 1);
    fprintf(fc, "%d %s %d %d", k + 1, st_camera_model_name(cams[k].model_id), W, H);
    for (int q = 0; q < st_camera_model_num_params(cams[k].model_id); q++) fprintf(fc, " %.17g", cams[k].params[q]);
    fprintf(fc, "\n");
    fprintf(fi, "%d 1 0 0 0 0 0 0 %d im%d.pgm\n\n", k + 1, k + 1, k);
    snprintf(path, sizeof path, "%s/images/im%d.pgm", dir, k);
    CHECK(write_pgm(path, W, H, g) == 0);
  }
  fclose(fc), fclose(fi);
  snprintf(path, sizeof path, "%s/sparse/points3D.txt", dir);
  fclose(fopen(path, "w"));
  int rc = st_test_system("cd '%s' && '%s' image_undistorter --image_path images --input_path sparse --output_path out "
                          "--output_type COLMAP > log.txt 2>&1",
                          dir, colmap_bin());
  CHECK_MSG(rc == 0, "colmap image_undistorter failed (%d), see %s/log.txt", rc, dir);
  /* cameras.bin: u64 count, then (i32 id, i32 model, u64 w, u64 h, 4 doubles) */
  snprintf(path, sizeof path, "%s/out/sparse/cameras.bin", dir);
  FILE *f = fopen(path, "rb");
  CHECK(f != NULL);
  uint64_t n = 0;
  CHECK(f && fread(&n, 8, 1, f) == 1 && n == NCAM);
  for (uint64_t r = 0; f && r < n; r++) {
    int32_t id = 0, model = -1;
    uint64_t cw = 0, ch = 0;
    double p[4];
    CHECK(fread(&id, 4, 1, f) == 1 && fread(&model, 4, 1, f) == 1 && fread(&cw, 8, 1, f) == 1 &&
          fread(&ch, 8, 1, f) == 1 && fread(p, 8, 4, f) == 4);
    CHECK(id >= 1 && id <= NCAM && model == ST_CAM_PINHOLE);
    if (id < 1 || id > NCAM) break;
    st_camera ours;
    CHECK_OK(st_undistort_camera(&cams[id - 1], NULL, &ours));
    CHECK_MSG(ours.width == cw && ours.height == ch, "%s: ours %llux%llu, colmap %llux%llu",
              st_camera_model_name(cams[id - 1].model_id), (unsigned long long)ours.width,
              (unsigned long long)ours.height, (unsigned long long)cw, (unsigned long long)ch);
    for (int q = 0; q < 4; q++) CHECK_NEAR(ours.params[q], p[q], 1e-9 * fabs(p[q]));
    /* the undistorted image, pixel by pixel away from the border */
    snprintf(path, sizeof path, "%s/out/images/im%d.pgm", dir, id - 1);
    int cwi = 0, chi = 0;
    unsigned char *cg = read_pnm(path, &cwi, &chi);
    CHECK_MSG(cg != NULL, "cannot read %s", path);
    if (!cg || (uint64_t)cwi != ours.width || (uint64_t)chi != ours.height) {
      free(cg);
      continue;
    }
    float *src = malloc(sizeof(float) * W * H), *out = malloc(sizeof(float) * cwi * chi);
    for (int i = 0; i < W * H; i++) src[i] = g[i];
    CHECK_OK(st_undistort_image(&cams[id - 1], &ours, src, 1, out));
    double worst = 0, sum = 0;
    size_t cnt = 0;
    for (int j = 2; j < chi - 2; j++)
      for (int i = 2; i < cwi - 2; i++) {
        const double e = fabs(out[j * cwi + i] - cg[j * cwi + i]);
        worst = fmax(worst, e), sum += e, cnt++;
      }
    CHECK_MSG(worst <= 3.0 && sum / cnt < 0.6, "%s: vs colmap image max %.2f mean %.3f grey levels",
              st_camera_model_name(cams[id - 1].model_id), worst, sum / cnt);
    free(src), free(out), free(cg);
  }
  if (f) fclose(f);
  free(g);
}
