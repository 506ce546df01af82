#include "sim/st_align.h"

#include <math.h>
#include <string.h>

#include "core/st_error.h"

/* Cyclic Jacobi eigen-decomposition of a symmetric 4x4 matrix: converges
 * quadratically and never fails, which matters more here than speed. */
static void jacobi4(double A[4][4], double V[4][4], double ev[4]) {
  for (int i = 0; i < 4; i++)
    for (int j = 0; j < 4; j++) V[i][j] = i == j;
  for (int sweep = 0; sweep < 60; sweep++) {
    double off = 0;
    for (int i = 0; i < 4; i++)
      for (int j = i + 1; j < 4; j++) off += A[i][j] * A[i][j];
    if (off < 1e-300) break;
    for (int p = 0; p < 4; p++)
      for (int q = p + 1; q < 4; q++) {
        if (fabs(A[p][q]) < 1e-300) continue;
        double theta = (A[q][q] - A[p][p]) / (2 * A[p][q]);
        double t = (theta >= 0 ? 1 : -1) / (fabs(theta) + sqrt(theta * theta + 1));
        double c = 1 / sqrt(t * t + 1), s = t * c;
        for (int k = 0; k < 4; k++) {
          double akp = A[k][p], akq = A[k][q];
          A[k][p] = c * akp - s * akq;
          A[k][q] = s * akp + c * akq;
        }
        for (int k = 0; k < 4; k++) {
          double apk = A[p][k], aqk = A[q][k];
          A[p][k] = c * apk - s * aqk;
          A[q][k] = s * apk + c * aqk;
        }
        for (int k = 0; k < 4; k++) {
          double vkp = V[k][p], vkq = V[k][q];
          V[k][p] = c * vkp - s * vkq;
          V[k][q] = s * vkp + c * vkq;
        }
      }
  }
  for (int i = 0; i < 4; i++) ev[i] = A[i][i];
}

int st_align_similarity(const double *src, const double *dst, const double *w, size_t n, st_similarity *out) {
  if (n < 3) return st_error_set(ST_ERR_RANGE, "align: need at least 3 point pairs, got %zu", n);
  double ws = 0, ms[3] = {0, 0, 0}, md[3] = {0, 0, 0};
  for (size_t i = 0; i < n; i++) {
    double wi = w ? w[i] : 1.0;
    if (!(wi >= 0) || !isfinite(wi)) return st_error_set(ST_ERR_ARG, "align: weight %zu is %g", i, wi);
    for (int k = 0; k < 3; k++) {
      if (!isfinite(src[3 * i + k]) || !isfinite(dst[3 * i + k]))
        return st_error_set(ST_ERR_NUMERIC, "align: point %zu is not finite", i);
      ms[k] += wi * src[3 * i + k];
      md[k] += wi * dst[3 * i + k];
    }
    ws += wi;
  }
  if (!(ws > 0)) return st_error_set(ST_ERR_RANGE, "align: all weights are zero");
  for (int k = 0; k < 3; k++) ms[k] /= ws, md[k] /= ws;
  /* Cross-covariance S = sum w (src-ms)(dst-md)^T and source spread. */
  double S[3][3] = {{0}}, var_s = 0;
  for (size_t i = 0; i < n; i++) {
    double wi = w ? w[i] : 1.0, a[3], b[3];
    for (int k = 0; k < 3; k++) a[k] = src[3 * i + k] - ms[k], b[k] = dst[3 * i + k] - md[k];
    for (int r = 0; r < 3; r++)
      for (int c = 0; c < 3; c++) S[r][c] += wi * a[r] * b[c];
    var_s += wi * (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
  }
  if (!(var_s > 1e-300)) return st_error_set(ST_ERR_RANGE, "align: source points coincide");
  /* Horn's symmetric 4x4 matrix: its top eigenvector is the unit quaternion
   * of the best rotation, always a proper rotation (no reflection fix-up). */
  double N[4][4] = {
      {S[0][0] + S[1][1] + S[2][2], S[1][2] - S[2][1], S[2][0] - S[0][2], S[0][1] - S[1][0]},
      {S[1][2] - S[2][1], S[0][0] - S[1][1] - S[2][2], S[0][1] + S[1][0], S[2][0] + S[0][2]},
      {S[2][0] - S[0][2], S[0][1] + S[1][0], -S[0][0] + S[1][1] - S[2][2], S[1][2] + S[2][1]},
      {S[0][1] - S[1][0], S[2][0] + S[0][2], S[1][2] + S[2][1], -S[0][0] - S[1][1] + S[2][2]}};
  double V[4][4], ev[4];
  jacobi4(N, V, ev);
  int best = 0;
  for (int i = 1; i < 4; i++)
    if (ev[i] > ev[best]) best = i;
  double sorted[4];
  memcpy(sorted, ev, sizeof ev);
  /* Collinear data leaves the top eigenvalue degenerate: rotation about the
   * line is undetermined. */
  int ndeg = 0;
  for (int i = 0; i < 4; i++)
    if (i != best && fabs(ev[i] - ev[best]) <= 1e-9 * (fabs(ev[best]) + var_s)) ndeg++;
  if (ndeg) return st_error_set(ST_ERR_RANGE, "align: points are collinear; rotation is undetermined");
  double q0 = V[0][best], qx = V[1][best], qy = V[2][best], qz = V[3][best];
  double qn = sqrt(q0 * q0 + qx * qx + qy * qy + qz * qz);
  q0 /= qn, qx /= qn, qy /= qn, qz /= qn;
  double *R = out->R;
  R[0] = 1 - 2 * (qy * qy + qz * qz), R[1] = 2 * (qx * qy - q0 * qz), R[2] = 2 * (qx * qz + q0 * qy);
  R[3] = 2 * (qx * qy + q0 * qz), R[4] = 1 - 2 * (qx * qx + qz * qz), R[5] = 2 * (qy * qz - q0 * qx);
  R[6] = 2 * (qx * qz - q0 * qy), R[7] = 2 * (qy * qz + q0 * qx), R[8] = 1 - 2 * (qx * qx + qy * qy);
  /* Umeyama's scale: sum w <dst_c, R src_c> / sum w |src_c|^2. */
  double num = 0;
  for (int r = 0; r < 3; r++)
    for (int c = 0; c < 3; c++) num += R[3 * c + r] * S[r][c];
  out->s = num / var_s;
  for (int k = 0; k < 3; k++)
    out->t[k] = md[k] - out->s * (R[3 * k] * ms[0] + R[3 * k + 1] * ms[1] + R[3 * k + 2] * ms[2]);
  double e2 = 0;
  for (size_t i = 0; i < n; i++) {
    double y[3], wi = w ? w[i] : 1.0;
    st_similarity_apply(out, &src[3 * i], y);
    for (int k = 0; k < 3; k++) e2 += wi * (y[k] - dst[3 * i + k]) * (y[k] - dst[3 * i + k]);
  }
  out->rms = sqrt(e2 / ws);
  return ST_OK;
}

void st_similarity_apply(const st_similarity *T, const double x[3], double y[3]) {
  for (int k = 0; k < 3; k++)
    y[k] = T->s * (T->R[3 * k] * x[0] + T->R[3 * k + 1] * x[1] + T->R[3 * k + 2] * x[2]) + T->t[k];
}
