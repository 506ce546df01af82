/* Reconstruction losses: value accumulated in double in index order
 * (deterministic), gradient of the mean written per value. */
#include "field/st_loss.h"

#include <math.h>

/* IEC 61966-2-1 sRGB encoding, kept private here so field/ does not depend
 * on colmap_ext/ (colmap_ext/st_image.h has the public copy).  Below 0 the
 * linear segment is extended, above 1 the power segment: the loss stays
 * smooth and never sees a NaN from pow() of a negative. */
static inline double srgb_encode(double x, double *dy_dx) {
  if (x <= 0.0031308) {
    if (dy_dx) *dy_dx = 12.92;
    return 12.92 * x;
  }
  double p = pow(x, 1.0 / 2.4);
  if (dy_dx) *dy_dx = 1.055 / 2.4 * p / x;
  return 1.055 * p - 0.055;
}

double st_loss_rawnerf(size_t n, const float *pred, const float *target, float eps, float clip, float *d_pred) {
  size_t m = 3 * n;
  if (m == 0) return 0.0;
  double inv = 1.0 / (double)m, sum = 0.0;
  for (size_t i = 0; i < m; i++) {
    double p = pred[i], y = target[i];
    int clipped = clip > 0.0f && p > (double)clip;
    double pc = clipped ? (double)clip : p;
    /* sg(pc) + eps; rendered colours are >= 0, the max only guards a
     * negative prediction from dividing by ~0 */
    double den = (pc > 0.0 ? pc : 0.0) + (double)eps;
    double e = (pc - y) / den;
    sum += e * e;
    if (d_pred) d_pred[i] = clipped ? 0.0f : (float)(2.0 * e / den * inv);
  }
  return sum * inv;
}

double st_loss_mse(size_t n, const float *pred, const float *target, float *d_pred) {
  size_t m = 3 * n;
  if (m == 0) return 0.0;
  double inv = 1.0 / (double)m, sum = 0.0;
  for (size_t i = 0; i < m; i++) {
    double e = (double)pred[i] - (double)target[i];
    sum += e * e;
    if (d_pred) d_pred[i] = (float)(2.0 * e * inv);
  }
  return sum * inv;
}

double st_loss_mse_srgb(size_t n, const float *pred, const float *target, float *d_pred) {
  size_t m = 3 * n;
  if (m == 0) return 0.0;
  double inv = 1.0 / (double)m, sum = 0.0;
  for (size_t i = 0; i < m; i++) {
    double dp;
    double e = srgb_encode(pred[i], &dp) - srgb_encode(target[i], NULL);
    sum += e * e;
    if (d_pred) d_pred[i] = (float)(2.0 * e * dp * inv);
  }
  return sum * inv;
}
