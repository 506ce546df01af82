/* Undistortion to a pinhole camera: chosen camera, maps, and the resampled
 * image against a direct rendering through the pinhole camera. */
#include <math.h>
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
  /* ... and the crop is tight: some border pixel sources lie within 1.5 px
   * of the source border on each side. */
  double minu = 1e9, maxu = -1e9, minv = 1e9, maxv = -1e9;
  for (size_t i = 0; i < w * h; i++)
    minu = fmin(minu, mu[i]), maxu = fmax(maxu, mu[i]), minv = fmin(minv, mv[i]), maxv = fmax(maxv, mv[i]);
  CHECK(minu < 1.5 || maxu > dist->width - 1.5);
  CHECK(minv < 1.5 || maxv > dist->height - 1.5);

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
  /* With blank_pixels = 1 every source border pixel lands inside. */
  for (int k = 0; k <= 320; k += 8) {
    const double pts[4][2] = {{k, 0}, {k, 240}, {0, k * 0.75}, {320, k * 0.75}};
    for (int q = 0; q < 4; q++) {
      double d[3], uv[2];
      CHECK_OK(st_camera_unproject(&c, pts[q], d));
      CHECK_OK(st_camera_project(&loose, d, uv));
      CHECK(uv[0] >= -0.51 && uv[0] <= loose.width + 0.51 && uv[1] >= -0.51 && uv[1] <= loose.height + 0.51);
    }
  }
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
  c.params[0] = 60, c.params[2] = 100; /* principal point outside */
  CHECK(st_undistort_camera(&c, NULL, &pin) == ST_ERR_RANGE);
  float px = 0;
  c.params[2] = 31.5;
  CHECK(st_undistort_image(&c, &c, &px, 0, &px) == ST_ERR_ARG);
}
