/* Losses: values against the formulas evaluated in double here, gradients
 * against central differences of those formulas (with the RawNeRF
 * denominator held fixed, as its gradient is stopped), the sRGB curve at
 * known points. */
#include <math.h>
#include <stdlib.h>

#include "core/st_rng.h"
#include "field/st_loss.h"
#include "tests/st_test.h"

#define N 40

/* IEC 61966-2-1, written independently of st_loss.c */
static double srgb_ref(double x) { return x <= 0.0031308 ? 12.92 * x : 1.055 * pow(x, 1 / 2.4) - 0.055; }

static void fill(st_rng *rng, float *pred, float *target, double pmax) {
  for (int i = 0; i < 3 * N; i++) {
    pred[i] = (float)(pmax * st_rng_f64(rng));
    target[i] = (float)st_rng_f64(rng);
  }
}

/* (min(p,clip) - y) / (den + eps), squared, for one value */
static double raw_term(double p, double y, double den, double eps, double clip) {
  double pc = clip > 0 && p > clip ? clip : p;
  double e = (pc - y) / (den + eps);
  return e * e;
}

ST_TEST(rawnerf_value_and_gradient) {
  st_rng rng;
  st_rng_seed(&rng, 1, 1);
  const float clips[] = {1.0f, 0.0f};
  for (int ci = 0; ci < 2; ci++) {
    float clip = clips[ci], eps = 1e-3f;
    float pred[3 * N], target[3 * N], d[3 * N];
    fill(&rng, pred, target, 1.3);
    pred[0] = 0.0f;   /* smallest denominator: eps */
    pred[1] = 1e-4f;
    pred[2] = 1.25f;  /* clipped when clip = 1 */
    target[2] = 0.9f;
    for (int i = 0; i < 3 * N; i++)
      if (fabs(pred[i] - 1.0) < 1e-3) pred[i] = 0.99f; /* keep FD away from the clip kink */
    double L = st_loss_rawnerf(N, pred, target, eps, clip, d);
    double ref = 0.0;
    for (int i = 0; i < 3 * N; i++) {
      double p = pred[i], pc = clip > 0 && p > clip ? clip : p;
      ref += raw_term(p, target[i], pc, eps, clip);
    }
    ref /= 3 * N;
    CHECK_CLOSE(L, ref, 1e-14, 0);
    CHECK(st_loss_rawnerf(N, pred, target, eps, clip, NULL) == L);
    for (int i = 0; i < 3 * N; i++) {
      double p = pred[i], pc = clip > 0 && p > clip ? clip : p, h = 1e-7;
      /* sg: the denominator stays at the base point while p moves */
      double fd = (raw_term(p + h, target[i], pc, eps, clip) - raw_term(p - h, target[i], pc, eps, clip)) / (2 * h) /
                  (3 * N);
      CHECK_MSG(fabs(d[i] - fd) <= 1e-6 * fabs(fd) + 1e-9, "clip %g i %d p %g: d %.9g fd %.9g", clip, i, p, d[i], fd);
      if (clip > 0 && p > clip) CHECK(d[i] == 0.0f);
    }
    if (clip > 0) CHECK(d[2] == 0.0f);
    else CHECK(d[2] != 0.0f);
  }
  /* hand value: p = 0.5, y = 0.25, eps = 1e-3: ((0.25)/(0.501))^2 */
  float p[3] = {0.5f, 0.5f, 0.5f}, y[3] = {0.25f, 0.25f, 0.25f}, dd[3];
  CHECK_CLOSE(st_loss_rawnerf(1, p, y, 1e-3f, 1.0f, dd), pow(0.25 / (0.5 + (double)1e-3f), 2), 1e-12, 0);
  CHECK_CLOSE(dd[0], 2 * 0.25 / pow(0.5 + (double)1e-3f, 2) / 3, 1e-6, 0);
  CHECK(st_loss_rawnerf(0, p, y, 1e-3f, 1.0f, dd) == 0.0);
}

ST_TEST(mse_value_and_gradient) {
  st_rng rng;
  st_rng_seed(&rng, 2, 1);
  float pred[3 * N], target[3 * N], d[3 * N];
  fill(&rng, pred, target, 1.0);
  double L = st_loss_mse(N, pred, target, d);
  double ref = 0.0;
  for (int i = 0; i < 3 * N; i++) ref += ((double)pred[i] - target[i]) * ((double)pred[i] - target[i]);
  CHECK_CLOSE(L, ref / (3 * N), 1e-14, 0);
  for (int i = 0; i < 3 * N; i++) {
    double p = pred[i], y = target[i], h = 1e-6;
    double fd = ((p + h - y) * (p + h - y) - (p - h - y) * (p - h - y)) / (2 * h) / (3 * N);
    CHECK_CLOSE(d[i], fd, 1e-6, 1e-12);
  }
  CHECK(st_loss_mse(0, pred, target, d) == 0.0);
}

ST_TEST(srgb_curve_points) {
  /* loss of (x,x,x) against 0 is srgb(x)^2 */
  struct { double x, s; } pts[] = {
      {0.0, 0.0}, {1.0, 1.0}, {0.0031308, 0.0404499}, {0.001, 0.01292},
      {0.18, 0.4613561}, {0.2158605, 0.5019608}, {0.5, 0.7353570},
  };
  for (size_t i = 0; i < sizeof pts / sizeof pts[0]; i++) {
    float p[3] = {(float)pts[i].x, (float)pts[i].x, (float)pts[i].x}, y[3] = {0, 0, 0};
    double L = st_loss_mse_srgb(1, p, y, NULL);
    CHECK_NEAR(sqrt(L), pts[i].s, 2e-6);
  }
}

ST_TEST(mse_srgb_value_and_gradient) {
  st_rng rng;
  st_rng_seed(&rng, 3, 1);
  float pred[3 * N], target[3 * N], d[3 * N];
  fill(&rng, pred, target, 1.1);
  pred[0] = 0.001f; /* linear segment */
  pred[1] = 1e-6f;
  double L = st_loss_mse_srgb(N, pred, target, d);
  double ref = 0.0;
  for (int i = 0; i < 3 * N; i++) {
    double e = srgb_ref(pred[i]) - srgb_ref(target[i]);
    ref += e * e;
  }
  CHECK_CLOSE(L, ref / (3 * N), 1e-13, 0);
  for (int i = 0; i < 3 * N; i++) {
    double p = pred[i], y = srgb_ref(target[i]), h = 1e-9;
    if (fabs(p - 0.0031308) < 1e-6) continue;
    double ep = srgb_ref(p + h) - y, em = srgb_ref(p - h) - y;
    double fd = (ep * ep - em * em) / (2 * h) / (3 * N);
    CHECK_MSG(fabs(d[i] - fd) <= 1e-6 * fabs(fd) + 1e-10, "i %d p %g: d %.9g fd %.9g", i, p, d[i], fd);
  }
}
